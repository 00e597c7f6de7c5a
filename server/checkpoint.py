"""The server's durable state: one atomic checkpoint per completed round, and the run's outputs.

``state.json`` names the safetensors file of the global groups (``global-rNNNN.safetensors``,
written and fsynced first), so a crash between the two writes leaves the previous checkpoint
intact; older safetensors files are removed only after state.json points to the new one.
``metrics.jsonl`` is rewritten from the checkpoint's history each time (temporary file, fsync,
then ``os.replace``, before state.json), so a resumed run never duplicates or loses a line.
Temporary files that a killed server left behind are removed at the next checkpoint.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from fmlirl.common.aggregation import Groups
from fmlirl.common.tensors import load_tensors, save_tensors

STATE_FILE = "state.json"
_SEP = "/"


@dataclass
class ClientEntry:
    """A client of the run: its stable index (seed slot) and what it declared at join."""

    client_id: str
    index: int
    shard_size: int
    expert_return: float | None = None


@dataclass
class RunState:
    """Everything a restarted server needs to resume after the last completed round."""

    identity: dict[str, Any]
    round_done: int = 0
    finished: bool = False
    roster: dict[str, ClientEntry] = field(default_factory=dict)
    nonces: list[str] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    pending: dict[str, Any] | None = None
    spec: dict[str, list[list[Any]]] | None = None
    """group -> [[tensor, dtype, shape], ...], in order; None until the first valid update."""
    final: dict[str, dict[str, float]] = field(default_factory=dict)
    """client index (as str) -> final/* metrics (random return, env steps)."""
    elapsed_s: float = 0.0
    """Wall seconds of the run up to this checkpoint, over all server starts."""


def _fsync_file(path: Path) -> None:
    """Flush ``path``'s data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    """Flush the directory entry changes (renames, unlinks) of ``path`` to disk, where supported."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some filesystems do not fsync directories
        pass
    finally:
        os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, fsync and ``os.replace``.

    The data is on disk before the rename, and the rename is on disk when this returns, so after
    a crash ``path`` holds either the old text or the new text, never a prefix of it.
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def remove_stale_temps(run_dir: Path) -> None:
    """Delete temporary files that a server killed mid-write left behind (one writer per run dir)."""
    for name in (STATE_FILE, "metrics.jsonl", "summary.json"):
        for tmp in run_dir.glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)
    for tmp in run_dir.glob(".global-r*.safetensors.*.tmp"):
        tmp.unlink(missing_ok=True)
    for tmp in run_dir.glob(".reward.safetensors.*.tmp"):
        tmp.unlink(missing_ok=True)


def _flatten(groups: Groups) -> dict[str, torch.Tensor]:
    return {f"{g}{_SEP}{n}": t for g, ts in groups.items() for n, t in ts.items()}


def save_checkpoint(run_dir: Path, state: RunState, global_groups: Groups) -> None:
    """Persist ``state``, the global groups and metrics.jsonl.

    Order: the safetensors file (complete and fsynced), metrics.jsonl, state.json naming the
    safetensors file (atomic), and
    only then the older safetensors files are removed, so a crash at any point leaves a state.json
    whose file exists.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(run_dir)
    name = f"global-r{state.round_done:04d}.safetensors"
    save_tensors(run_dir / name, _flatten(global_groups))
    _fsync_file(run_dir / name)
    _fsync_dir(run_dir)
    # metrics.jsonl first: it is derived from the history, so a crash after it and before
    # state.json only means the resumed run rewrites it, while a crash after a final
    # (finished) state.json must not leave the last rows out.
    write_metrics(run_dir, state.history)
    doc = asdict(state)
    doc["global_file"] = name
    write_atomic(run_dir / STATE_FILE, json.dumps(doc) + "\n")
    for old in run_dir.glob("global-r*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)


def write_metrics(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """metrics.jsonl: one line per completed round, like ``fml simulate``'s."""
    write_atomic(run_dir / "metrics.jsonl", "".join(json.dumps(row) + "\n" for row in history))


def load_checkpoint(run_dir: Path) -> tuple[RunState, Groups] | None:
    """The last checkpoint under ``run_dir`` (state and global groups in spec order), or None."""
    path = run_dir / STATE_FILE
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    flat = load_tensors(run_dir / doc.pop("global_file"))
    doc["roster"] = {k: ClientEntry(**v) for k, v in doc["roster"].items()}
    state = RunState(**doc)
    groups: Groups = {}
    for g, tensors in (state.spec or {}).items():
        if any(f"{g}{_SEP}{n}" in flat for n, _, _ in tensors):
            groups[g] = {n: flat[f"{g}{_SEP}{n}"] for n, _, _ in tensors}
    return state, groups


def write_outputs(run_dir: Path, summary: dict[str, Any], reward: dict[str, torch.Tensor] | None,
                  metadata: dict[str, str]) -> None:
    """summary.json and, when the run aggregates the reward, reward.safetensors."""
    if reward is not None:
        save_tensors(run_dir / "reward.safetensors", reward, metadata)
        _fsync_file(run_dir / "reward.safetensors")
    write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
