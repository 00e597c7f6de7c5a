"""Rows of ``metrics.jsonl`` and ``summary.json``: one definition for ``fml simulate`` and
``fml-server`` (which adds its network fields), so that both write the same keys.

A round's row: ``round``, ``local_steps_done``, ``clients`` (one entry per client index: the
mean of each training metric over the round's T local steps, see
:func:`fmlirl.irl.learner.run_local_steps`, and, after an evaluation, its ``eval/*``
metrics), the mean over clients of the reward-step metrics (``irl/reward_gap_mean``, ...) and,
once evaluated, ``true_return_mean``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fmlirl.irl.config import RunSettings
from fmlirl.irl.dp import spent

DIAGNOSTIC_KEYS = ("irl/reward_expert_step", "irl/reward_agent_step", "irl/reward_falling_step",
                   "irl/agent_terminated", "irl/agent_length", "irl/reward_gap")
"""What the learned reward pays per step on the demonstrations, the agent's and a falling
policy's states, how the agent's trajectories end, and the reward gap
(:meth:`fmlirl.irl.continuous.ContinuousLearner.diagnostics`): each client's in every row, its
last in ``summary.json`` (``diagnostics_per_client``)."""
MEAN_KEYS = ("irl/reward_gap", "irl/reward_loss", "irl/grad_norm", *DIAGNOSTIC_KEYS[:-1])
"""Training metrics whose mean over clients a row carries as ``<key>_mean`` (where the method
reports them: BC has no reward step)."""


def round_row(round_: int, local_steps: int,
              training: Mapping[int, Mapping[str, float]]) -> dict[str, Any]:
    """The training part of round ``round_``'s row, from each client's mean training metrics."""
    clients = [{"client": i, **training[i]} for i in sorted(training)]
    row: dict[str, Any] = {"round": round_, "local_steps_done": round_ * local_steps,
                           "clients": clients}
    for key in MEAN_KEYS:
        values = [c[key] for c in clients if key in c]
        if values:
            row[f"{key}_mean"] = float(np.mean(values))
    return row


def add_evaluations(row: dict[str, Any], evals: Mapping[int, Mapping[str, float]]) -> dict[str, Any]:
    """Add each client's evaluation (``eval/*``) of the round's final state to ``row``, and
    ``true_return_mean`` over the clients that report one; returns ``row``."""
    by_index = {c["client"]: c for c in row["clients"]}
    for i, metrics in evals.items():
        by_index.setdefault(i, {"client": i}).update(metrics)
    row["clients"] = [by_index[i] for i in sorted(by_index)]
    returns = [c["eval/true_return"] for c in row["clients"] if "eval/true_return" in c]
    if returns:
        row["true_return_mean"] = float(np.mean(returns))
    return row


def last_evaluated(history: Sequence[Mapping[str, Any]]) -> Mapping[str, Any] | None:
    """The last row with an evaluation, or None."""
    return next((r for r in reversed(history) if "true_return_mean" in r), None)


def privacy_ledger(settings: RunSettings, rounds_done: int) -> dict[str, Any]:
    """What differential privacy has spent after ``rounds_done`` rounds (empty without DP): each
    client's (epsilon, delta) for a unit of its demonstrations, from dp-accounting over the
    ``rounds_done x local_steps`` reward steps a client takes at most (one selected in every
    round; a client left out of some spends less), and the mechanism."""
    dp = settings.dp
    if not dp.enabled:
        return {}
    p = settings.privacy
    steps = rounds_done * settings.local_steps
    return {"privacy_epsilon": spent(dp, steps, p.dp_delta, p.dp_accountant),
            "privacy_delta": p.dp_delta, "privacy_steps": steps,
            "privacy_noise_multiplier": dp.noise_multiplier, "privacy_unit": dp.unit}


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
        "expert_return_per_client": list(expert_returns),
        "random_return": random_return,
        "env_steps": int(env_steps),
        "wall_seconds": wall_seconds,
        **({"diagnostics_per_client": diagnostics} if any(diagnostics) else {}),
        **privacy_ledger(settings, max((int(r["round"]) for r in history), default=0)),
    }
