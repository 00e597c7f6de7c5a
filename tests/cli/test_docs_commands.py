"""The user docs run as written: every ``bash`` and ``python`` block of docs/reward.md ("Use
the learned reward") and docs/data.md ("Bring your own demonstrations"), in order, in one fresh
directory per page, with this environment's ``fml`` first on PATH.

A block right after ``<!-- needs: MODULE -->`` runs only where MODULE imports (the optional
extras); one after ``<!-- not run ... -->`` never does (it needs a package that cannot be
installed beside this project)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[2] / "docs"
FENCE = re.compile(r"(?:<!--\s*(?P<note>[^>]*?)\s*-->\s*\n)?```(?P<lang>bash|python)\n(?P<body>.*?)\n```",
                   re.DOTALL)


def blocks(page: str) -> list[tuple[str, str, str]]:
    """(language, code, note) of every bash and python block of ``docs/<page>``."""
    text = (DOCS / page).read_text()
    return [(m["lang"], m["body"], m["note"] or "") for m in FENCE.finditer(text)]


def runnable(note: str) -> bool:
    if note.startswith("not run"):
        return False
    if note.startswith("needs:"):
        return all(importlib.util.find_spec(m.strip()) is not None
                   for m in note.removeprefix("needs:").split(","))
    return True


def run_page(page: str, cwd: Path) -> list[str]:
    """Run the page's blocks; the commands run, for the caller to check."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}  # small nets: one thread is fastest
    env.pop("MINARI_DATASETS_PATH", None)
    ran = []
    for i, (lang, code, note) in enumerate(blocks(page)):
        if not runnable(note):
            continue
        argv = ["bash", "-euo", "pipefail", "-c", code] if lang == "bash" else [sys.executable, "-c", code]
        proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, (f"docs/{page} block {i} ({lang}) failed:\n{code}\n"
                                      f"--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}")
        ran.append(code)
    return ran


def test_pages_have_their_blocks() -> None:
    reward = [code for lang, code, _ in blocks("reward.md") if lang == "bash"]
    assert any("fml reward eval" in c and "--transfer" in c for c in reward)
    data = " ".join(code for lang, code, _ in blocks("data.md") if lang == "bash")
    for command in ("fml import arrays", "fml import minari", "fml import imitation",
                    "fml export minari", "fml inspect"):
        assert command in data
    assert all(runnable(n) or n.startswith(("needs:", "not run")) for page in ("reward.md", "data.md")
               for _, _, n in blocks(page))


@pytest.mark.slow
def test_use_the_learned_reward_runs_as_written(tmp_path: Path) -> None:
    ran = run_page("reward.md", tmp_path)
    assert any("fml reward eval" in c for c in ran)
    table = (tmp_path / "runs" / "pendulum" / "eval" / "reward_eval.md").read_text()
    assert "Spearman" in table and "fresh SAC trained 300 steps" in table
    assert (tmp_path / "runs" / "pendulum" / "eval" / "reward_eval.png").stat().st_size > 0


@pytest.mark.slow
def test_bring_your_own_demonstrations_runs_as_written(tmp_path: Path) -> None:
    ran = run_page("data.md", tmp_path)
    assert any("fml import arrays" in c for c in ran)
    assert (tmp_path / "mine.npz").is_file() and (tmp_path / "runs" / "mine" / "reward.safetensors").is_file()
    if importlib.util.find_spec("minari") is not None:
        assert (tmp_path / "from_minari.npz").is_file()
    if importlib.util.find_spec("datasets") is not None:
        assert (tmp_path / "from_imitation.npz").is_file()
