"""Rows of ``metrics.jsonl`` and ``summary.json``: one definition for ``fml simulate`` and
``fml-server`` (which adds its network fields), so that both write the same keys.

A round's row: ``round``, ``local_steps_done``, ``clients`` (one entry per client index: the
mean of each training metric over the round's T local steps, see
:func:`fmlirl.irl.learner.run_local_steps`, and, after an evaluation, its ``eval/*``
metrics), the mean over clients of the reward-step metrics (``irl/reward_gap_mean``, ...) and,
once evaluated, ``true_return_mean``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fmlirl.common.logs import get_logger
from fmlirl.irl.config import RunSettings
from fmlirl.irl.dp import NEIGHBOURS, spent

DIAGNOSTIC_KEYS = ("irl/reward_expert_step", "irl/reward_agent_step", "irl/reward_falling_step",
                   "irl/agent_terminated", "irl/agent_length", "irl/reward_gap")
"""What the learned reward pays per step on the demonstrations, the agent's and a falling
policy's states, how the agent's trajectories end, and the reward gap
(:meth:`fmlirl.irl.continuous.ContinuousLearner.diagnostics`): each client's in every row, its
last in ``summary.json`` (``diagnostics_per_client``)."""
MEAN_KEYS = ("irl/reward_gap", "irl/reward_loss", "irl/grad_norm", *DIAGNOSTIC_KEYS[:-1])
"""Training metrics whose mean over clients a row carries as ``<key>_mean`` (where the method
reports them: BC has no reward step)."""


log = get_logger("fmlirl.records")


def _finite(v: object) -> bool:
    try:
        return math.isfinite(float(v))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


def client_entry(i: int, metrics: Mapping[str, float]) -> dict[str, Any]:
    """Client ``i``'s entry of a row: ``client`` (written here, never by a client) and its
    metrics, each in a client's namespace (``namespace/name``: no field of a row's entry has a
    ``/``, so no metric can stand for one, or file its numbers under another index) and finite;
    any other is dropped (logged)."""
    bad = sorted(k for k, v in metrics.items() if "/" not in k or not _finite(v))
    if bad:
        log.warning("client metrics not written", client=i, keys=bad[:10])
    return {"client": i, **{k: v for k, v in metrics.items() if k not in bad}}


def finite_mean(values: Sequence[float], key: str) -> float | None:
    """The mean of ``values``; where finite values overflow the sum, half the mean first (the
    sum of each over twice their count, which cannot overflow), then doubled within the values'
    range, where the mean lies. None (logged) when it is not finite (a value was not): such an
    aggregate is not written."""
    with np.errstate(over="ignore", invalid="ignore"):
        m = float(np.mean(values))
    if not math.isfinite(m) and all(math.isfinite(v) for v in values):
        half = math.fsum(v / (2 * len(values)) for v in values)
        m = min(max(2 * half if abs(half) <= sys.float_info.max / 2 else math.copysign(
            math.inf, half), min(values)), max(values))
    if not math.isfinite(m):
        log.warning("aggregate not finite: not written", key=key, values=len(values))
        return None
    return m


def round_row(round_: int, local_steps: int,
              training: Mapping[int, Mapping[str, float]]) -> dict[str, Any]:
    """The training part of round ``round_``'s row, from each client's mean training metrics
    (:func:`client_entry`); every mean over clients finite (:func:`finite_mean`)."""
    clients = [client_entry(i, training[i]) for i in sorted(training)]
    row: dict[str, Any] = {"round": round_, "local_steps_done": round_ * local_steps,
                           "clients": clients}
    for key in MEAN_KEYS:
        values = [c[key] for c in clients if key in c]
        mean = finite_mean(values, f"{key}_mean") if values else None
        if mean is not None:
            row[f"{key}_mean"] = mean
    return row


def add_evaluations(row: dict[str, Any], evals: Mapping[int, Mapping[str, float]]) -> dict[str, Any]:
    """Add each client's evaluation (``eval/*``) of the round's final state to its own entry of
    ``row`` (:func:`client_entry`), and ``true_return_mean`` over the clients that report one
    (finite, :func:`finite_mean`); returns ``row``."""
    by_index = {c["client"]: c for c in row["clients"]}
    for i, metrics in evals.items():
        by_index.setdefault(i, {"client": i}).update(client_entry(i, metrics))
    row["clients"] = [by_index[i] for i in sorted(by_index)]
    returns = [c["eval/true_return"] for c in row["clients"] if "eval/true_return" in c]
    mean = finite_mean(returns, "true_return_mean") if returns else None
    if mean is not None:
        row["true_return_mean"] = mean
    return row


def last_evaluated(history: Sequence[Mapping[str, Any]]) -> Mapping[str, Any] | None:
    """The last row with an evaluation, or None."""
    return next((r for r in reversed(history) if "true_return_mean" in r), None)


def privacy_ledger(settings: RunSettings, rounds_done: int,
                   steps: int | None = None) -> dict[str, Any]:
    """What differential privacy has spent after ``rounds_done`` rounds (empty without DP): each
    client's (epsilon, delta) for a unit of its demonstrations, replace-one neighbours, from
    dp-accounting over ``steps`` noisy reward steps (default: the ``rounds_done x local_steps``
    a client takes in rounds that are not retried; a caller that knows the steps actually taken,
    retried rounds included, passes their most over the clients), and everything that epsilon
    is computed from: noise multiplier, sample rate, clip (epsilon does not depend on it; the
    noise's std is noise multiplier x clip), unit, accountant and neighbour relation
    (:func:`fmlirl.irl.dp.spent` of these gives ``privacy_epsilon`` back)."""
    dp = settings.dp
    if not dp.enabled:
        return {}
    p = settings.privacy
    steps = rounds_done * settings.local_steps if steps is None else steps
    return {"privacy_epsilon": spent(dp, steps, p.dp_delta, p.dp_accountant),
            "privacy_delta": p.dp_delta, "privacy_steps": steps,
            "privacy_noise_multiplier": dp.noise_multiplier,
            "privacy_sample_rate": dp.sample_rate, "privacy_clip": dp.clip,
            "privacy_unit": dp.unit, "privacy_accountant": p.dp_accountant,
            "privacy_neighbours": NEIGHBOURS}


def run_summary(settings: RunSettings, *, clients: int, learners: Sequence[int],
                history: Sequence[Mapping[str, Any]], expert_returns: Sequence[float | None],
                random_return: float | None, env_steps: int, wall_seconds: float) -> dict[str, Any]:
    """``summary.json``: the run's settings, ``clients`` (how many took part), the final
    evaluation of each of ``learners`` (client indices, in order; a centralized run has one
    learner for all clients), the experts' and a random policy's returns, the learning env
    steps (over all learners) and the wall time."""
    last = last_evaluated(history)
    per = {c["client"]: c.get("eval/true_return") for c in last["clients"]} if last else {}
    final = history[-1]["clients"] if history else []
    diagnostics = [{k: c[k] for k in DIAGNOSTIC_KEYS if k in c} for c in final]
    return {
        "env": settings.env,
        "preset": settings.preset,
        "aggregate": settings.aggregate.value,
        "weighting": settings.weighting.value,
        "method": settings.irl.method,
        "robust": settings.robust.model_dump(mode="json"),
        "rounds": settings.rounds,
        "local_steps": settings.local_steps,
        "seed": settings.seed,
        "clients": clients,
        "true_return_mean": last["true_return_mean"] if last else None,
        "true_return_per_client": [per.get(i) for i in learners],
        # the demonstrations' mean return is a statistic of them: not released under DP
        "expert_return_per_client": [None] * len(expert_returns) if settings.dp.enabled
        else list(expert_returns),
        "random_return": random_return,
        "env_steps": int(env_steps),
        "wall_seconds": wall_seconds,
        **({"diagnostics_per_client": diagnostics} if any(diagnostics) else {}),
        **_last_ledger(settings, history),
    }


def _last_ledger(settings: RunSettings, history: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The ledger of the last row that has one (what the rows counted, retried rounds
    included), else the ledger after the rounds in ``history``."""
    last = next((r for r in reversed(history) if "privacy_epsilon" in r), None)
    if last is not None and settings.dp.enabled:
        return {k: v for k, v in last.items() if k.startswith("privacy_")}
    return privacy_ledger(settings, max((int(r["round"]) for r in history), default=0))
