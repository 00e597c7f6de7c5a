"""Run the user docs' shell and Python blocks as written (tests/cli/test_docs_commands.py, and
from an installed wheel in tests/deploy/test_wheel.py).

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

DOCS = Path(__file__).resolve().parents[1] / "docs"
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


def run_page(page: str, cwd: Path, package: Path | None = None) -> list[str]:
    """Run the page's blocks; the commands run, for the caller to check. With ``package`` (an
    installed wheel's directory) they use that copy of fmlirl, not the checkout's."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}  # small nets: one thread is fastest
    env.pop("MINARI_DATASETS_PATH", None)
    if package is not None:
        env = {k: v for k, v in env.items() if not k.startswith("FMLIRL_")}
        env["PYTHONPATH"] = str(package)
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
