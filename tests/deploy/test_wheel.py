"""The package as a user gets it: the wheel built from the checkout, installed apart from it, runs
``fml demo`` from a directory outside the checkout with the bundled shards it carries."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.docs_pages import run_page

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]


@pytest.fixture(scope="module")
def installed(repo: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel's contents installed into a directory of their own (no dependencies: this
    interpreter has them); returns that directory."""
    tmp = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    str(repo), "-w", str(tmp / "dist")], check=True, timeout=300,
                   capture_output=True)
    wheel = next((tmp / "dist").glob("fmlirl-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "fmlirl/data/fmlirl/Gridworld-v0/0_expert.npz" in names
    assert not any(n.startswith("fmlirl/data/paper/") or "/checkpoints/" in n for n in names)
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                    str(tmp / "site"), str(wheel)], check=True, timeout=300, capture_output=True)
    return tmp / "site"


def test_demo_runs_from_the_installed_wheel_outside_the_checkout(repo: Path, installed: Path,
                                                                 tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FMLIRL_")}
    env.update(PYTHONPATH=str(installed), OMP_NUM_THREADS="1")
    where = subprocess.run([sys.executable, "-c", "import fmlirl; print(fmlirl.__file__)"],
                           env=env, cwd=tmp_path, capture_output=True, text=True, check=True)
    assert Path(where.stdout.strip()).is_relative_to(installed), where.stdout  # not the checkout
    assert not tmp_path.is_relative_to(repo)
    run_dir = tmp_path / "demo"
    res = subprocess.run([sys.executable, "-m", "fmlirl.cli.main", "demo", "--env",
                          "fmlirl/Gridworld-v0", "--rounds", "3", "--local-steps", "2",
                          "--run-dir", str(run_dir), "--timeout-s", "240"],
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert "| 0 | 0_expert.npz |" in res.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds_completed"] == 3 and summary["preset"] == "cpu"
    assert all(r is not None for r in summary["true_return_per_client"])
    assert (run_dir / "convergence.png").is_file() and (run_dir / "demo.md").is_file()


def test_the_bundled_data_and_the_user_docs_work_from_the_installed_wheel(
        repo: Path, installed: Path, tmp_path: Path) -> None:
    """Issue 35's done-when: from the wheel, outside the checkout, ``fml data list`` finds the
    shards the wheel carries, and the pages "Use the learned reward" and "Bring your own
    demonstrations" run as written (train, load the reward, wrap an env, score it, import)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("FMLIRL_")}
    env.update(PYTHONPATH=str(installed), OMP_NUM_THREADS="1")
    listed = subprocess.run([sys.executable, "-m", "fmlirl.cli.main", "data", "list", "--env",
                             "Pendulum-v1"], env=env, cwd=tmp_path, capture_output=True, text=True,
                            timeout=120, check=True).stdout
    paths = [Path(line.split("|")[-2].strip()) for line in listed.splitlines()[2:]]
    assert len(paths) == 3 and all(p.is_relative_to(installed) and p.is_file() for p in paths)
    for page in ("reward.md", "data.md"):
        work = tmp_path / page.removesuffix(".md")
        work.mkdir()
        assert run_page(page, work, package=installed)
    table = (tmp_path / "reward" / "runs" / "pendulum" / "eval" / "reward_eval.md").read_text()
    assert "Spearman" in table and "fresh SAC trained 300 steps" in table
    assert (tmp_path / "reward" / "runs" / "pendulum" / "eval" / "reward_eval.png").stat().st_size > 0
    data = tmp_path / "data"
    assert (data / "mine.npz").is_file() and (data / "runs" / "mine" / "reward.safetensors").is_file()
    if importlib.util.find_spec("minari") is not None:
        assert (data / "from_minari.npz").is_file()
    if importlib.util.find_spec("datasets") is not None:
        assert (data / "from_imitation.npz").is_file()
