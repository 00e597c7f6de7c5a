"""Rows of metrics.jsonl and summary.json: ``fml simulate``'s (:mod:`fmlirl.irl.records`) plus
what the network adds (who was selected and missing, bytes per group, round wall time)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from fmlirl.irl.records import add_evaluations, run_summary
from fmlirl.irl.records import round_row as training_row
from fmlirl.server.checkpoint import RunState
from fmlirl.server.settings import ServerSettings


def round_row(round_: int, local_steps: int, arrived: Mapping[int, Mapping[str, float]],
              selected: Sequence[int], missing: Sequence[int], bytes_in: Mapping[str, int],
              bytes_out: Mapping[str, int], received: Mapping[str, Sequence[str]],
              metric_keys: Sequence[str], round_seconds: float) -> dict[str, Any]:
    """The training part of a round's row (its evaluations are added by :func:`finalize_row`)."""
    row = training_row(round_, local_steps, arrived)
    row.update({"selected": list(selected), "missing": list(missing), "updates": len(arrived),
                "bytes_in": dict(bytes_in), "bytes_out": dict(bytes_out),
                "received": {"groups": {g: list(ts) for g, ts in received.items()},
                             "metric_keys": list(metric_keys)},
                "round_seconds": round_seconds})
    return row


def finalize_row(row: dict[str, Any], evals: Mapping[int, Mapping[str, float]]) -> dict[str, Any]:
    """Add each client's evaluation of the round's global state (sent after it loaded it)."""
    add_evaluations(row, evals)
    row["eval_reports"] = sorted(evals)
    return row


def summary_of(settings: ServerSettings, state: RunState) -> dict[str, Any]:
    """summary.json: simulate's keys (per-client lists ordered by client index), plus the
    updates that never arrived and the rounds completed."""
    roster = sorted(state.roster.values(), key=lambda e: e.index)
    finals = {int(i): m for i, m in state.final.items()}
    rr = [finals[i]["final/random_return"] for i in sorted(finals) if "final/random_return" in finals[i]]
    summary = run_summary(settings, clients=len(roster), learners=[e.index for e in roster],
                          history=state.history,
                          expert_returns=[e.expert_return for e in roster],
                          random_return=rr[0] if rr else None,
                          env_steps=int(sum(m.get("final/env_steps", 0.0) for m in finals.values())),
                          wall_seconds=state.elapsed_s)
    return {**summary,
            "missing_updates": int(sum(len(r.get("missing", [])) for r in state.history)),
            "rounds_completed": state.round_done}
