"""Algorithm 1 in one process: N learners, T local steps, then aggregation, for M rounds.

The same learner and aggregation code as the networked server and client; only the transport
differs. ``centralized`` runs a single learner on all shards pooled (the paper's upper bound).
``robust`` selects robust aggregation rules per group; ``attack`` poisons chosen clients' updates
(an experiment option, :mod:`fmlirl.irl.attacks`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from fmlirl.common.aggregation import (
    AggregateMode,
    Groups,
    RobustConfig,
    Weighting,
    aggregate,
    aggregation_weights,
    client_weights,
    groups_for_mode,
)
from fmlirl.common.config import ConfigError
from fmlirl.common.shards import Shard
from fmlirl.common.tensors import save_tensors
from fmlirl.irl.attacks import AttackConfig, poison
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.finite import FiniteLearner
from fmlirl.irl.learner import Learner, make_learner


@dataclass(frozen=True)
class RunSpec:
    env_id: str
    shards: Sequence[Shard]
    rounds: int
    local_steps: int
    aggregate: AggregateMode = AggregateMode.DUAL
    weighting: Weighting = Weighting.UNIFORM
    seed: int = 0
    eval_every: int = 1
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    attack: AttackConfig = field(default_factory=AttackConfig)


def client_seed(seed: int, client: int) -> int:
    """Every client gets its own seed (environment, sampling, network init)."""
    return seed * 1000 + client


def build_learners(spec: RunSpec) -> list[Learner]:
    """One learner per shard (all pooled for ``centralized``), each with its own seed and the
    run's common initialisation."""
    if spec.aggregate is AggregateMode.CENTRALIZED:
        return [make_learner(spec.env_id, list(spec.shards), spec.learner,
                             client_seed(spec.seed, 0), init_seed=spec.seed)]
    return [make_learner(spec.env_id, [s], spec.learner, client_seed(spec.seed, i),
                         init_seed=spec.seed)
            for i, s in enumerate(spec.shards)]


def run_round(learners: Sequence[Learner], spec: RunSpec, reference: Groups | None = None,
              round_: int = 1) -> list[dict[str, float]]:
    """T local steps on every client, then the mode's aggregation; per-client mean metrics.

    ``reference`` is the previous round's global model (None in round 1), against which robust
    aggregation clips updates. Clients in ``spec.attack.clients`` send poisoned groups, built
    from their honest update relative to the model they started the round from.
    """
    names = groups_for_mode(spec.aggregate, learners[0].group_names)
    federated = bool(names) and len(learners) > 1
    attacked = [i for i in range(len(learners)) if federated and spec.attack.active()
                and i in spec.attack.clients]
    start = {i: learners[i].get_groups(names) for i in attacked}
    sums: list[dict[str, float]] = [{} for _ in learners]
    for _ in range(spec.local_steps):
        for i, learner in enumerate(learners):
            for k, v in learner.local_step().items():
                sums[i][k] = sums[i].get(k, 0.0) + v / spec.local_steps
    if federated:
        weights = aggregation_weights(spec.weighting, [lr.num_demos for lr in learners])
        updates = [lr.get_groups(names) for lr in learners]
        for i in attacked:
            gen = torch.Generator().manual_seed(client_seed(spec.seed, i) * 100_003 + round_)
            updates[i] = poison(updates[i], start[i], spec.attack, gen)
        merged = aggregate(updates, weights, names, spec.robust, reference)
        for learner in learners:
            learner.set_groups(merged)
    return sums


class _FiniteDiagnostics:
    """Theorem 1's quantities: ||grad L(theta)||, L the weighted mean of every client's
    likelihood (privileged: the harness sees all shards, also for a centralized learner), and the
    log-policy distance to the soft-optimal policy of theta."""

    def __init__(self, spec: RunSpec) -> None:
        self.judges = [FiniteLearner(spec.env_id, [s], spec.learner.finite, 0)
                       for s in spec.shards]
        self.weights = client_weights(spec.weighting, [j.num_demos for j in self.judges])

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


def simulate(spec: RunSpec, out: Path | None = None, progress: bool = True,
             on_round: Callable[[dict[str, Any]], None] | None = None,
             plot: bool = True) -> dict[str, Any]:
    """Run the federation; write metrics.jsonl, summary.json, reward and (``plot``) the
    convergence plot under ``out``."""
    t0 = time.perf_counter()
    learners = build_learners(spec)
    if spec.attack.active():
        if not groups_for_mode(spec.aggregate, learners[0].group_names) or len(learners) < 2:
            raise ConfigError(f"an attack poisons aggregated updates; aggregate={spec.aggregate.value} "
                             f"with {len(learners)} learner(s) aggregates none")
        if max(spec.attack.clients) >= len(learners) or min(spec.attack.clients) < 0:
            raise ConfigError(f"attack.clients {list(spec.attack.clients)}: the run has clients "
                             f"0..{len(learners) - 1}")
    random_return = learners[0].random_return()
    diagnostics = _FiniteDiagnostics(spec) if isinstance(learners[0], FiniteLearner) else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.jsonl").write_text("")
    history: list[dict[str, Any]] = []
    last_eval: list[float] = []
    bar = tqdm(range(spec.rounds), desc=f"{spec.aggregate.value} {spec.env_id}",
               disable=not progress, unit="round")
    names = groups_for_mode(spec.aggregate, learners[0].group_names)
    reference: Groups | None = None
    for m in bar:
        train = run_round(learners, spec, reference, m + 1)
        if names and len(learners) > 1:
            reference = learners[0].get_groups(names)  # the global model every client now holds
        row: dict[str, Any] = {"round": m + 1, "local_steps_done": (m + 1) * spec.local_steps}
        evaluate = (m + 1) % spec.eval_every == 0 or m + 1 == spec.rounds
        clients = []
        for i, (learner, tm) in enumerate(zip(learners, train, strict=True)):
            entry: dict[str, Any] = {"client": i, **tm}
            if evaluate:
                entry.update(learner.evaluate())
            clients.append(entry)
        row["clients"] = clients
        for key in ("irl/reward_gap", "irl/reward_loss", "irl/grad_norm"):
            values = [c[key] for c in clients if key in c]
            if values:  # a baseline may not have the quantity (BC has no reward)
                row[f"{key}_mean"] = float(np.mean(values))
        if evaluate:
            last_eval = [c["eval/true_return"] for c in clients]
            row["true_return_mean"] = float(np.mean(last_eval))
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
    summary: dict[str, Any] = {
        "env": spec.env_id,
        "aggregate": spec.aggregate.value,
        "weighting": spec.weighting.value,
        "method": spec.learner.irl.method,
        "robust": spec.robust.model_dump(mode="json"),
        "rounds": spec.rounds,
        "local_steps": spec.local_steps,
        "seed": spec.seed,
        "clients": len(spec.shards),
        "true_return_mean": float(np.mean(last_eval)),
        "true_return_per_client": last_eval,
        "expert_return_per_client": [s.meta.get("mean_return") for s in spec.shards],
        "random_return": random_return,
        "env_steps": int(sum(getattr(lr, "env_steps", 0) for lr in learners)),
        "wall_seconds": time.perf_counter() - t0,
    }
    if spec.attack.active():  # an experiment only (the server has no attacks)
        summary["attack"] = spec.attack.model_dump(mode="json")
    if out is not None:
        save_tensors(out / "reward.safetensors", learners[0].reward_state(),
                     {"env_id": spec.env_id, "aggregate": spec.aggregate.value})
        for i, learner in enumerate(learners[1:], start=1):
            if spec.aggregate not in (AggregateMode.DUAL, AggregateMode.REWARD_ONLY):
                save_tensors(out / f"reward_client{i}.safetensors", learner.reward_state())
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        if plot:
            from fmlirl.irl.plots import convergence_plot

            convergence_plot(history, summary, out / "convergence.png")
    return summary
