"""The operators' view of the coordinator (the status page, /status.json, Prometheus: served by
:mod:`fmlirl.server.ops`): one consistent snapshot of the run, the round, each site's state and
the learning curve, built from plain state (the coordinator takes it under its lock).

Small: per round only a few numbers, per site one line, never a model or a client's metrics.
"""

from __future__ import annotations

from typing import Any

from fmlirl.common.files import finite_only
from fmlirl.server.checkpoint import RunState
from fmlirl.server.registry import ClientRegistry
from fmlirl.server.rounds import OpenRound
from fmlirl.server.settings import ServerSettings

HISTORY_KEYS = ("round", "round_seconds", "true_return_mean", "updates", "bytes_in", "bytes_out",
                "wire_bytes_in", "wire_bytes_out")
"""What the snapshot keeps of each round's row."""


def site_rows(registry: ClientRegistry, rnd: OpenRound | None, now: float,
              liveness_timeout_s: float) -> list[dict[str, Any]]:
    """One line per roster client, by index: its state (``offline``: no session in this
    process; ``left``; ``silent``: not heard from within the liveness timeout; ``pushed``;
    ``training``: it fetched the open round's model, or sent progress since; ``waiting``), when it
    was last seen and its local step."""
    by_index = registry.newest_by_index()
    sites = []
    for entry in sorted(registry.roster.values(), key=lambda e: e.index):
        sess = by_index.get(entry.index)
        # Its fetch of the open round and its heartbeats since report its local steps.
        training = (sess is not None and rnd is not None and sess.round == rnd.number
                    and sess.local_steps > 0)
        if sess is None:
            state, seen = "offline", None
        else:
            seen = now - sess.last_seen
            if sess.left:
                state = "left"
            elif seen > liveness_timeout_s:
                state = "silent"
            elif rnd is not None and entry.index in rnd.arrived:
                state = "pushed"
            elif training and rnd is not None and entry.index in rnd.selected:
                state = "training"
            else:
                state = "waiting"
        sites.append({
            "client_id": entry.client_id, "index": entry.index, "state": state,
            "last_seen_s": None if seen is None else round(seen, 3),
            "local_step": sess.local_step if training and sess else None,
            "local_steps": sess.local_steps if training and sess else None,
            "selected": rnd is not None and entry.index in rnd.selected,
            "expert_return": entry.expert_return})
    return sites


def ops_snapshot(settings: ServerSettings, state: RunState, registry: ClientRegistry,
                 rnd: OpenRound | None, names: tuple[str, ...], training_done: bool,
                 updates_accepted: int, now: float) -> dict[str, Any]:
    """The snapshot :meth:`fmlirl.server.coordinator.Coordinator.ops_view` returns: every
    number in it finite (:func:`~fmlirl.common.files.finite_only`), so that /status.json is
    strict JSON and neither /metrics nor the status page shows inf or NaN."""
    rows = [*state.history, *([state.pending] if state.pending else [])]
    history = [{k: r[k] for k in HISTORY_KEYS if k in r} for r in rows]
    s = settings
    return finite_only({
        "run": {"env": s.env, "rounds": s.rounds, "local_steps": s.local_steps,
                "aggregate": s.aggregate.value, "min_clients": s.min_clients,
                "groups": list(names), "compression": s.compression.model_dump(),
                "secure_aggregation": s.privacy.secure_aggregation,
                "privacy": state.privacy},
        "round": None if rnd is None else {
            "number": rnd.number, "selected": list(rnd.selected),
            "arrived": sorted(rnd.arrived), "open_s": round(now - rnd.opened, 3),
            "deadline_in_s": round(rnd.deadline - now, 3)},
        "rounds_done": state.round_done,
        "finished": state.finished,
        "training_done": training_done,
        "updates_accepted": updates_accepted,
        "sites": site_rows(registry, rnd, now, s.liveness_timeout_s),
        "history": history,
    }, "the operators' view")
