"""Which code made a benchmark result: the git commit, and whether the working tree had changes."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path
from typing import Any


def _checkout() -> Path | None:
    """The git checkout this code was imported from (``src/fmlirl/*`` link to its top-level
    packages), or None for an installed copy."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / ".git").exists() else None


def git_state(where: Path | None = None) -> dict[str, Any]:
    """The commit (git rev-parse HEAD) and whether tracked files had changes, apart from those
    under ``docs/results/`` and ``results/`` (benchmark outputs: a concurrent run's report
    rewrite is no change to the code that made a cell).

    Asked of ``where``, by default of the checkout the code was imported from, so a benchmark
    started from another directory (or a worktree's code on ``PYTHONPATH``) names the code that
    ran; an installed copy asks the current directory."""
    cwd = where if where is not None else _checkout()

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True,
                              cwd=cwd).stdout

    try:
        return {"sha": git("rev-parse", "HEAD").strip(),
                "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--",
                                      ":(top)", ":(top,exclude)docs/results",
                                      ":(top,exclude)results").strip())}
    except (OSError, subprocess.CalledProcessError):
        return {"sha": "unknown", "dirty": None}


@functools.cache
def code_state() -> dict[str, Any]:
    """:func:`git_state` as it was when this process first asked (a long run asks before its
    first result): the code a long run executes is the code it imported, whatever is committed
    while it runs."""
    return git_state()


def short_commit() -> str:
    """The commit of :func:`code_state`, abbreviated, with ``+dirty`` for a changed tree."""
    state = code_state()
    return state["sha"][:7] + ("+dirty" if state["dirty"] else "")
