"""Algorithm 1 in one process: N learners, T local steps, then aggregation, for M rounds.

The same learners (:func:`fmlirl.irl.learner.federated_learner`), local steps
(:func:`fmlirl.irl.learner.run_local_steps`), aggregation (:func:`fmlirl.common.aggregation.aggregate`)
and metric rows (:mod:`fmlirl.irl.records`) as the networked server and client; only the
transport differs. ``centralized`` runs a single learner on all shards pooled (the paper's
upper bound). An experiment may pass a :class:`Tamper` that changes chosen clients' updates
before aggregation (the poisoning experiments of :mod:`fmlirl.bench.attacks`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
from tqdm import tqdm

from fmlirl.common.aggregation import (
    AggregateMode,
    Groups,
    aggregate,
    aggregation_weights,
    client_weights,
    groups_for_mode,
)
from fmlirl.common.config import ConfigError
from fmlirl.common.shards import Shard
from fmlirl.common.tensors import save_tensors
from fmlirl.irl.config import RunSettings
from fmlirl.irl.finite import FiniteLearner
from fmlirl.irl.learner import Learner, federated_learner, run_local_steps
from fmlirl.irl.records import add_evaluations, round_row, run_summary


class Tamper(Protocol):
    """Changes chosen clients' updates before aggregation: an experiment option (the networked
    server has none)."""

    @property
    def clients(self) -> Collection[int]:
        """The clients whose updates it changes."""
        ...

    def __call__(self, client: int, round_: int, update: Groups, start: Groups) -> Groups:
        """Client ``client``'s update in round ``round_``, from its honest ``update`` and the
        model ``start`` it began the round from."""
        ...

    def describe(self) -> dict[str, Any]:
        """What it does, for ``summary.json`` (key ``tamper``)."""
        ...


class RunResult(NamedTuple):
    summary: dict[str, Any]
    """What ``summary.json`` holds."""
    history: list[dict[str, Any]]
    """One row per round, what ``metrics.jsonl`` holds."""


def build_learners(settings: RunSettings, shards: Sequence[Shard]) -> list[Learner]:
    """One learner per shard (all pooled for ``centralized``), each with its own seed and the
    run's common initialisation."""
    learner = settings.learner()
    if settings.aggregate is AggregateMode.CENTRALIZED:
        return [federated_learner(settings.env, list(shards), learner, settings.seed, 0)]
    return [federated_learner(settings.env, [s], learner, settings.seed, i)
            for i, s in enumerate(shards)]


def run_round(learners: Sequence[Learner], settings: RunSettings, reference: Groups | None = None,
              round_: int = 1, tamper: Tamper | None = None) -> list[dict[str, float]]:
    """T local steps on every client, then the mode's aggregation; per-client mean metrics.

    ``reference`` is the previous round's global model (None in round 1), against which robust
    aggregation clips updates. ``tamper`` changes its clients' updates before aggregation.
    """
    names = groups_for_mode(settings.aggregate, learners[0].group_names)
    federated = bool(names) and len(learners) > 1
    tampered = sorted(i for i in tamper.clients if federated) if tamper is not None else []
    start = {i: learners[i].get_groups(names) for i in tampered}
    means = [run_local_steps(learner, settings.local_steps) for learner in learners]
    if federated:
        weights = aggregation_weights(settings.weighting, [lr.num_demos for lr in learners])
        updates = [lr.get_groups(names) for lr in learners]
        for i in tampered:
            assert tamper is not None
            updates[i] = tamper(i, round_, updates[i], start[i])
        merged = aggregate(updates, weights, names, settings.robust, reference)
        for learner in learners:
            learner.set_groups(merged)
    return means


class _FiniteDiagnostics:
    """Theorem 1's quantities: ||grad L(theta)||, L the weighted mean of every client's
    likelihood (privileged: the harness sees all shards, also for a centralized learner), and the
    log-policy distance to the soft-optimal policy of theta."""

    def __init__(self, settings: RunSettings, shards: Sequence[Shard]) -> None:
        self.judges = [FiniteLearner(settings.env, [s], settings.finite, 0) for s in shards]
        self.weights = client_weights(settings.weighting, [j.num_demos for j in self.judges])

    def __call__(self, learners: Sequence[Learner]) -> dict[str, float]:
        fl = [lr for lr in learners if isinstance(lr, FiniteLearner)]
        w, judges = self.weights, self.judges
        norms = []
        for lr in fl:
            pi_theta = lr.soft_optimal_policy()
            grad = np.sum([wi * j.likelihood_gradient(lr.theta, pi_theta)
                           for wi, j in zip(w, judges, strict=True)], axis=0)
            norms.append(float(np.linalg.norm(grad)))
        return {"fed/grad_L_norm": float(np.mean(norms)),
                "fed/log_policy_distance": float(np.mean([lr.log_policy_distance()
                                                          for lr in fl]))}


def _check_tamper(tamper: Tamper, settings: RunSettings, learners: Sequence[Learner]) -> None:
    if not groups_for_mode(settings.aggregate, learners[0].group_names) or len(learners) < 2:
        raise ConfigError(f"tampering changes aggregated updates; aggregate="
                          f"{settings.aggregate.value} with {len(learners)} learner(s) aggregates none")
    bad = [i for i in tamper.clients if not 0 <= i < len(learners)]
    if bad:
        raise ConfigError(f"tampered clients {sorted(tamper.clients)}: the run has clients "
                          f"0..{len(learners) - 1}")


def simulate(settings: RunSettings, shards: Sequence[Shard], out: Path | None = None,
             progress: bool = True, on_round: Callable[[dict[str, Any]], None] | None = None,
             tamper: Tamper | None = None) -> RunResult:
    """Run the federation; with ``out``, write metrics.jsonl (a line per round, as it ends),
    summary.json and the learned reward(s) there. Returns the summary and the rows."""
    t0 = time.perf_counter()
    learners = build_learners(settings, shards)
    if tamper is not None:
        _check_tamper(tamper, settings, learners)
    random_return = learners[0].random_return()
    diagnostics = (_FiniteDiagnostics(settings, shards) if isinstance(learners[0], FiniteLearner)
                   else None)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.jsonl").write_text("")
    history: list[dict[str, Any]] = []
    bar = tqdm(range(settings.rounds), desc=f"{settings.aggregate.value} {settings.env}",
               disable=not progress, unit="round")
    names = groups_for_mode(settings.aggregate, learners[0].group_names)
    reference: Groups | None = None
    for m in bar:
        r = m + 1
        training = run_round(learners, settings, reference, r, tamper)
        if names and len(learners) > 1:
            reference = learners[0].get_groups(names)  # the global model every client now holds
        row = round_row(r, settings.local_steps, dict(enumerate(training)))
        if r % settings.eval_every == 0 or r == settings.rounds:
            add_evaluations(row, {i: lr.evaluate() for i, lr in enumerate(learners)})
            if diagnostics is not None:
                row.update(diagnostics(learners))
        row["wall_seconds"] = time.perf_counter() - t0
        history.append(row)
        if out is not None:
            with (out / "metrics.jsonl").open("a") as f:
                f.write(json.dumps(row) + "\n")
        if on_round is not None:
            on_round(row)
        if "true_return_mean" in row:
            bar.set_postfix(true_return=f"{row['true_return_mean']:.4g}")
    summary = run_summary(settings, clients=len(shards), learners=range(len(learners)),
                          history=history,
                          expert_returns=[s.meta.get("mean_return") for s in shards],
                          random_return=random_return,
                          env_steps=sum(lr.env_steps for lr in learners),
                          wall_seconds=time.perf_counter() - t0)
    if tamper is not None:
        summary["tamper"] = tamper.describe()
    if out is not None:
        save_tensors(out / "reward.safetensors", learners[0].reward_state(),
                     {"env_id": settings.env, "aggregate": settings.aggregate.value})
        for i, learner in enumerate(learners[1:], start=1):
            if settings.aggregate not in (AggregateMode.DUAL, AggregateMode.REWARD_ONLY):
                save_tensors(out / f"reward_client{i}.safetensors", learner.reward_state())
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return RunResult(summary, history)
