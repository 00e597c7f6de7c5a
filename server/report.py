"""Rows of metrics.jsonl and summary.json: ``fml simulate``'s (:mod:`fmlirl.irl.records`) plus
what the network adds (who was selected and missing, bytes per group, round wall time)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from fmlirl.irl.records import add_evaluations, run_summary
from fmlirl.irl.records import round_row as training_row
from fmlirl.server.checkpoint import RunState
from fmlirl.server.settings import ServerSettings


def wire_by_group(total: int, encoded: Mapping[str, int]) -> dict[str, int]:
    """``total`` message bytes shared among the groups in proportion to their encoded bytes: each
    group carries its share of the envelope (chunk headers, request fields, framing)."""
    size = sum(encoded.values())
    if not size:
        return {g: 0 for g in encoded}
    return {g: round(total * b / size) for g, b in encoded.items()}


def round_row(round_: int, local_steps: int, arrived: Mapping[int, Mapping[str, float]],
              selected: Sequence[int], missing: Sequence[int], bytes_in: Mapping[str, int],
              bytes_out: Mapping[str, int], received: Mapping[str, Sequence[str]],
              metric_keys: Sequence[str], round_seconds: float,
              wire: tuple[int, int, int, Mapping[str, int]] | None = None) -> dict[str, Any]:
    """The training part of a round's row (its evaluations are added by :func:`finalize_row`).

    ``wire`` is (request bytes of the counted updates, reply bytes of the round's model sent,
    model fetches, raw parameter bytes of each group): the row then has each group's bytes on
    the wire in and out and their ratio to its raw parameter bytes (one copy per update or
    fetch), ``wire_ratio_in`` / ``wire_ratio_out``.
    """
    row = training_row(round_, local_steps, arrived)
    row.update({"selected": list(selected), "missing": list(missing), "updates": len(arrived),
                "bytes_in": dict(bytes_in), "bytes_out": dict(bytes_out),
                "received": {"groups": {g: list(ts) for g, ts in received.items()},
                             "metric_keys": list(metric_keys)},
                "round_seconds": round_seconds})
    if wire is not None:
        wire_in, wire_out, fetches, raw = wire
        win, wout = wire_by_group(wire_in, bytes_in), wire_by_group(wire_out, bytes_out)
        row.update({
            "raw_bytes": dict(raw), "wire_bytes_in": win, "wire_bytes_out": wout,
            "wire_ratio_in": {g: round(win[g] / (raw[g] * len(arrived)), 6)
                              for g in win if arrived and raw.get(g)},
            "wire_ratio_out": {g: round(wout[g] / (raw[g] * fetches), 6)
                               for g in wout if fetches and raw.get(g)}})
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
                          env_steps=sum(max(0, int(m.get("final/env_steps", 0.0)))  # exact:
                                        for m in finals.values()),  # ints do not overflow
                          wall_seconds=state.elapsed_s)
    return {**summary, "run_id": state.run_id,
            "missing_updates": int(sum(len(r.get("missing", [])) for r in state.history)),
            "rounds_completed": state.round_done}
