"""The server's durable state: one atomic checkpoint per completed round, and the run's outputs.

``state.json`` names the safetensors file of the global groups (``global-rNNNN.safetensors``,
written and fsynced first), so a crash between the two writes leaves the previous checkpoint
intact; older safetensors files are removed only after state.json points to the new one.
Every JSON file is strict (:func:`~fmlirl.common.files.finite_json`: a non-finite number is
dropped and logged, never written as NaN or Infinity). ``metrics.jsonl`` is rewritten from the
checkpoint's history each time (temporary file, fsync,
then ``os.replace``, before state.json), so a resumed run never duplicates or loses a line.
Temporary files that a killed server left behind are removed at the next checkpoint.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from fmlirl.common.aggregation import Groups
from fmlirl.common.files import finite_json, temp_pattern, write_atomic
from fmlirl.common.shards import SpaceSpec
from fmlirl.common.tensors import load_tensors, save_tensors
from fmlirl.irl.config import RunSettings
from fmlirl.irl.reward_file import save_reward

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
    global_file: str = ""
    """The safetensors file of the global groups at this checkpoint (in the run directory)."""
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    """The run's id, made at its first start and kept over resumes: the provenance of its reward
    file and its summary."""
    dp_steps: dict[str, int] = field(default_factory=dict)
    """Under DP: client index (as str) -> the noisy reward steps of every round it was handed,
    retried rounds included (what the ledger counts)."""
    privacy: dict[str, Any] = field(default_factory=dict)
    """Differential privacy's ledger at this checkpoint (irl.records.privacy_ledger; empty
    without DP): a resumed run goes on from it."""


def remove_stale_temps(run_dir: Path) -> None:
    """Delete temporary files that a server killed mid-write left behind (one writer per run dir)."""
    for name in (STATE_FILE, "metrics.jsonl", "summary.json", "global-r*.safetensors",
                 "reward.safetensors"):
        for tmp in run_dir.glob(temp_pattern(name)):
            tmp.unlink(missing_ok=True)


def _flatten(groups: Groups) -> dict[str, torch.Tensor]:
    return {f"{g}{_SEP}{n}": t for g, ts in groups.items() for n, t in ts.items()}


OPT_PREFIX = "~server_opt" + _SEP
"""Where the server optimiser's state (:mod:`fmlirl.common.server_opt`) sits in the global
model's safetensors file: beside the groups, so that one atomic file holds both."""


def save_checkpoint(run_dir: Path, state: RunState, global_groups: Groups,
                    server_opt: Mapping[str, torch.Tensor] | None = None) -> None:
    """Persist ``state``, the global groups (and the server optimiser's state, if any) and
    metrics.jsonl.

    Order: the safetensors file (complete and fsynced), metrics.jsonl, state.json naming the
    safetensors file (atomic), and
    only then the older safetensors files are removed, so a crash at any point leaves a state.json
    whose file exists.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(run_dir)
    name = f"global-r{state.round_done:04d}.safetensors"
    flat = _flatten(global_groups)
    flat.update({OPT_PREFIX + k: t for k, t in (server_opt or {}).items()})
    save_tensors(run_dir / name, flat)  # durable, as every atomic write
    # metrics.jsonl first: it is derived from the history, so a crash after it and before
    # state.json only means the resumed run rewrites it, while a crash after a final
    # (finished) state.json must not leave the last rows out.
    write_metrics(run_dir, state.history)
    state.global_file = name
    write_atomic(run_dir / STATE_FILE, finite_json(asdict(state), STATE_FILE) + "\n")
    for old in run_dir.glob("global-r*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)


def write_metrics(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """metrics.jsonl: one line per completed round, like ``fml simulate``'s."""
    write_atomic(run_dir / "metrics.jsonl", "".join(
        finite_json(row, f"metrics.jsonl round {row.get('round')}") + "\n" for row in history))


def read_state(run_dir: str | Path) -> RunState | None:
    """The run state of the last checkpoint under ``run_dir`` (``state.json``, which is only ever
    replaced whole), or None before the first one: what a resuming server, ``fml demo`` and the
    tests read."""
    path = Path(run_dir) / STATE_FILE
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    doc["roster"] = {k: ClientEntry(**v) for k, v in doc["roster"].items()}
    return RunState(**doc)


def load_checkpoint(run_dir: Path
                    ) -> tuple[RunState, Groups, dict[str, torch.Tensor]] | None:
    """The last checkpoint under ``run_dir`` (state, global groups in spec order and the
    server optimiser's state, empty without one), or None."""
    state = read_state(run_dir)
    if state is None:
        return None
    flat = load_tensors(run_dir / state.global_file)
    groups: Groups = {}
    for g, tensors in (state.spec or {}).items():
        if any(f"{g}{_SEP}{n}" in flat for n, _, _ in tensors):
            groups[g] = {n: flat[f"{g}{_SEP}{n}"] for n, _, _ in tensors}
    opt = {k.removeprefix(OPT_PREFIX): t for k, t in flat.items() if k.startswith(OPT_PREFIX)}
    return state, groups, opt


def write_outputs(run_dir: Path, summary: dict[str, Any], reward: dict[str, torch.Tensor] | None,
                  settings: RunSettings, round_: int, space: SpaceSpec | None = None,
                  run_id: str | None = None) -> None:
    """summary.json and, when the run aggregates the reward, reward.safetensors: the global
    reward after round ``round_``, self-describing (:func:`fmlirl.irl.reward_file.save_reward`,
    the writer ``fml simulate`` uses too)."""
    if reward is not None:
        save_reward(run_dir / "reward.safetensors", reward, settings, round_=round_,
                    model="global", space=space, run_id=run_id)
    write_atomic(run_dir / "summary.json", finite_json(summary, "summary.json", indent=2) + "\n")
