"""Which code made a benchmark result: the git commit, and whether the working tree had changes."""

from __future__ import annotations

import functools
import subprocess
from typing import Any


def git_state() -> dict[str, Any]:
    """The commit (git rev-parse HEAD) and whether tracked files had changes, apart from those
    under ``docs/results/`` (benchmark outputs: a concurrent run's report rewrite is no change to
    the code that made a cell)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True).stdout

    try:
        return {"sha": git("rev-parse", "HEAD").strip(),
                "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--",
                                      ":(top)", ":(top,exclude)docs/results").strip())}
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
