"""Rows of metrics.jsonl and summary.json, with the keys ``fml simulate`` writes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fmlirl.server.checkpoint import RunState
from fmlirl.server.settings import ServerSettings

_MEANS = ("irl/reward_gap", "irl/reward_loss", "irl/grad_norm")


def round_row(round_: int, local_steps: int, arrived: Mapping[int, Mapping[str, float]],
              selected: Sequence[int], missing: Sequence[int], bytes_in: Mapping[str, int],
              bytes_out: Mapping[str, int], received: Mapping[str, Sequence[str]],
              metric_keys: Sequence[str], round_seconds: float) -> dict[str, Any]:
    """The training part of a round's row (its evaluations are added by :func:`finalize_row`)."""
    clients = [{"client": i, **arrived[i]} for i in sorted(arrived)]
    row: dict[str, Any] = {"round": round_, "local_steps_done": round_ * local_steps,
                           "clients": clients}
    for key in _MEANS:
        vals = [c[key] for c in clients if key in c]
        if vals:
            row[f"{key}_mean"] = float(np.mean(vals))
    row.update({"selected": list(selected), "missing": list(missing), "updates": len(arrived),
                "bytes_in": dict(bytes_in), "bytes_out": dict(bytes_out),
                "received": {"groups": {g: list(ts) for g, ts in received.items()},
                             "metric_keys": list(metric_keys)},
                "round_seconds": round_seconds})
    return row


def finalize_row(row: dict[str, Any], evals: Mapping[int, Mapping[str, float]]) -> dict[str, Any]:
    """Add each client's evaluation of the round's global state (sent after it loaded it)."""
    by_index = {c["client"]: c for c in row["clients"]}
    for i, metrics in evals.items():
        by_index.setdefault(i, {"client": i}).update(metrics)
    row["clients"] = [by_index[i] for i in sorted(by_index)]
    returns = [c["eval/true_return"] for c in row["clients"] if "eval/true_return" in c]
    if returns:
        row["true_return_mean"] = float(np.mean(returns))
    row["eval_reports"] = sorted(evals)
    return row


def summary_of(settings: ServerSettings, state: RunState) -> dict[str, Any]:
    """summary.json: simulate's keys; per-client lists are ordered by client index."""
    roster = sorted(state.roster.values(), key=lambda e: e.index)
    last = next((r for r in reversed(state.history) if "true_return_mean" in r), None)
    per = {c["client"]: c.get("eval/true_return") for c in last["clients"]} if last else {}
    finals = {int(i): m for i, m in state.final.items()}
    rr = [finals[i]["final/random_return"] for i in sorted(finals) if "final/random_return" in finals[i]]
    return {
        "env": settings.env,
        "aggregate": settings.aggregate.value,
        "weighting": settings.weighting.value,
        "method": settings.irl.method,
        "robust": settings.robust.model_dump(mode="json"),
        "rounds": settings.rounds,
        "local_steps": settings.local_steps,
        "seed": settings.seed,
        "clients": len(roster),
        "true_return_mean": last["true_return_mean"] if last else None,
        "true_return_per_client": [per.get(e.index) for e in roster],
        "expert_return_per_client": [e.expert_return for e in roster],
        "random_return": rr[0] if rr else None,
        "env_steps": int(sum(m.get("final/env_steps", 0.0) for m in finals.values())),
        "missing_updates": int(sum(len(r.get("missing", [])) for r in state.history)),
        "rounds_completed": state.round_done,
        "wall_seconds": state.elapsed_s,
    }
