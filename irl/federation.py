"""Algorithm 1 in one process: N learners, T local steps, then aggregation, for M rounds.

The same learners (:func:`fmlirl.irl.factory.federated_learner`), local steps
(:func:`fmlirl.irl.learner.run_local_steps`; continuous clients in lockstep,
:mod:`fmlirl.irl.lockstep`, the same bits), aggregation (:func:`fmlirl.common.aggregation.aggregate`)
and metric rows (:mod:`fmlirl.irl.records`) as the networked server and client; only the
transport differs. ``centralized`` runs a single learner on all shards pooled (the paper's
upper bound). A caller may pass :class:`UpdateTransform` s that change chosen clients' updates
before aggregation (the core knows no experiment; a benchmark's attack is one).
"""

from __future__ import annotations

import time
import uuid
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
    non_finite,
)
from fmlirl.common.compression import roundtrip_groups
from fmlirl.common.config import ConfigError
from fmlirl.common.files import finite_json
from fmlirl.common.logs import get_logger
from fmlirl.common.secagg import secure_mean
from fmlirl.common.server_opt import ServerOptimizer
from fmlirl.common.shards import Shard
from fmlirl.irl import soft
from fmlirl.irl.config import RunSettings
from fmlirl.irl.continuous import ContinuousLearner
from fmlirl.irl.factory import federated_learner
from fmlirl.irl.finite import FiniteLearner
from fmlirl.irl.learner import Learner, run_local_steps
from fmlirl.irl.lockstep import LOCKSTEP_MAX_WIDTH, lockstep_local_steps
from fmlirl.irl.records import add_evaluations, privacy_ledger, round_row, run_summary
from fmlirl.irl.reward_file import model_of, save_reward

log = get_logger("fmlirl.federation")


class UpdateTransform(Protocol):
    """Changes chosen clients' updates between their local steps and the aggregation: a hook of
    the in-process simulation (the networked server has none)."""

    @property
    def clients(self) -> Collection[int]:
        """The clients whose updates it changes."""
        ...

    def __call__(self, client: int, round_: int, update: Groups, start: Groups) -> Groups:
        """Client ``client``'s update in round ``round_``, from its honest ``update`` and the
        model ``start`` it began the round from."""
        ...

    def describe(self) -> dict[str, Any]:
        """What it does, for ``summary.json`` (key ``update_transforms``, one entry each)."""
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


def run_clients_local_steps(learners: Sequence[Learner], steps: int) -> list[dict[str, float]]:
    """`run_local_steps` of every learner of a simulation: continuous learners with the same
    `lockstep_key` run together as one batch (:func:`fmlirl.irl.lockstep.lockstep_local_steps`,
    the same bits per learner as alone) where their nets are at most `LOCKSTEP_MAX_WIDTH` wide,
    the others one after another."""
    groups: dict[tuple[str, ...], dict[int, ContinuousLearner]] = {}
    out: dict[int, dict[str, float]] = {}
    for i, learner in enumerate(learners):
        if isinstance(learner, ContinuousLearner) and max(learner.config.sac.hidden) <= LOCKSTEP_MAX_WIDTH:
            groups.setdefault(learner.lockstep_key(), {})[i] = learner
        else:  # wider nets are faster one by one
            out[i] = run_local_steps(learner, steps)
    for batch in groups.values():
        out.update(zip(batch, lockstep_local_steps(list(batch.values()), steps), strict=True))
    return [out[i] for i in range(len(learners))]


def run_round(learners: Sequence[Learner], settings: RunSettings, reference: Groups | None = None,
              round_: int = 1, transforms: Sequence[UpdateTransform] = (),
              before_aggregation: Callable[[Sequence[Learner]], None] | None = None,
              server_opt: ServerOptimizer | None = None) -> list[dict[str, float]]:
    """T local steps on every client, then the mode's aggregation; per-client mean metrics.

    ``reference`` is the previous round's global model (None in round 1), against which robust
    aggregation clips updates. ``transforms`` change their clients' updates before aggregation,
    in order.
    ``before_aggregation`` sees the learners after their local steps and before any
    synchronisation (every mode, also when nothing is aggregated). ``server_opt`` steps the
    global model from ``reference`` by the aggregate (FedAvgM / FedAdam; None: the aggregate).
    """
    names = groups_for_mode(settings.aggregate, learners[0].group_names)
    federated = bool(names) and len(learners) > 1
    changed = sorted({i for t in transforms for i in t.clients}) if federated else []
    start = {i: learners[i].get_groups(names) for i in changed}
    means = run_clients_local_steps(learners, settings.local_steps)
    if before_aggregation is not None:
        before_aggregation(learners)
    if federated:
        weights = aggregation_weights(settings.weighting, [lr.num_demos for lr in learners])
        updates = [lr.get_groups(names) for lr in learners]
        for transform in transforms if federated else ():
            for i in sorted(transform.clients):
                updates[i] = transform(i, round_, updates[i], start[i])
        if settings.compression.active():  # what the server decodes of each coded update
            updates = [roundtrip_groups(u, settings.compression, reference) for u in updates]
        if settings.privacy.secure_aggregation:
            merged = secure_mean(updates, weights, names, reference, settings.privacy,
                                 f"simulate|seed={settings.seed}|round={round_}".encode(),
                                 settings.robust.clip_norm)
        else:
            merged = aggregate(updates, weights, names, settings.robust, reference)
        if server_opt is not None:
            merged = server_opt.step(merged, reference)
        bad = non_finite(merged)
        synced: Groups | None = merged
        if bad:  # a mean of finite updates can overflow: as the server, the model stays
            log.warning("aggregate not finite: the global model stays", round=round_, tensors=bad[:4])
            synced = reference  # None in round 1: every client keeps its own
        if synced is not None:
            for learner in learners:
                learner.set_groups(synced)
    return means


class FiniteDiagnostics:
    """Theorem 1's quantities on a finite MDP, exactly, from the harness's privileged view (it
    holds every client's shard; no client could compute them):

    - ``fed/local_policy_gap``: the summand of eq. (27), ||log pi_bar - log pi_theta^i||_inf
      with pi_bar the Boltzmann policy of the round's aggregated Q (14), theta^i client i's
      reward parameters after its T local steps and before the aggregation (15), and pi_theta
      the soft-optimal policy of r(theta); the mean over clients (``..._max``: the largest).
      Without aggregation (``none``, ``centralized``) pi_bar is each learner's own policy.
    - ``fed/grad_L_norm``: ||grad L(theta)|| of the global likelihood L = sum_i w_i l_i (the
      run's client weights, over every client's shard, also for a centralized learner), at
      pi_theta (Theorem 1 (ii)); its square is the summand of eq. (28). The mean over learners
      (one theta_bar after a dual aggregation).
    - ``fed/log_policy_distance``: ||log pi - log pi_theta||_inf of each learner's own policy
      and reward after the round (the lag of the synchronised policy behind its reward); mean.

    Call :meth:`before_aggregation` in the round (``run_round``'s hook), then the object.
    """

    def __init__(self, settings: RunSettings, shards: Sequence[Shard]) -> None:
        judges = [FiniteLearner(settings.env, [s], settings.finite, 0) for s in shards]
        weights = client_weights(settings.weighting, [j.num_demos for j in judges])
        # grad L is linear in the clients' expert terms: one occupancy per horizon, not per client.
        self._expert: dict[int, tuple[float, np.ndarray]] = {}
        for w, j in zip(weights, judges, strict=True):
            total, features = self._expert.get(j.horizon, (0.0, np.zeros_like(j.theta)))
            self._expert[j.horizon] = (total + w, features + w * j.expert_features)
        self._judge = judges[0]
        self._local: list[np.ndarray] = []

    def before_aggregation(self, learners: Sequence[Learner]) -> None:
        """Record log pi_theta^i of every client's local reward parameters."""
        self._local = [lr.log_soft_optimal_policy() for lr in _finite(learners)]

    def likelihood_gradient(self, theta: np.ndarray, policy: np.ndarray) -> np.ndarray:
        """grad L(theta) = sum_i w_i grad l_i(theta), eq. (10), with ``policy`` = pi_theta."""
        j = self._judge
        grad = -j.config.l2 * theta
        for horizon, (w, expert) in self._expert.items():
            d = soft.state_action_occupancy(j.mdp.P, policy, j.mdp.eta, j.gamma, horizon)
            grad = grad + soft.reward_gradient(j.phi, expert, w * d)
        return grad

    def __call__(self, learners: Sequence[Learner]) -> dict[str, float]:
        fl = _finite(learners)
        seen: dict[bytes, tuple[np.ndarray, float, float]] = {}
        logs, norms, lags = [], [], []
        for lr in fl:
            key = lr.theta.tobytes() + lr.q.tobytes()
            if key not in seen:  # after a dual aggregation every learner holds the same model
                log_pi = soft.log_boltzmann_policy(lr.q)
                log_star = lr.log_soft_optimal_policy()
                grad = self.likelihood_gradient(lr.theta, np.exp(log_star))
                seen[key] = (log_pi, float(np.linalg.norm(grad)),
                             float(np.max(np.abs(log_pi - log_star))))
            log_pi, norm, lag = seen[key]
            logs.append(log_pi)
            norms.append(norm)
            lags.append(lag)
        row = {"fed/grad_L_norm": float(np.mean(norms)),
               "fed/log_policy_distance": float(np.mean(lags))}
        if len(self._local) == len(fl):
            # pi_bar of client i is the policy it holds after the round (the aggregate's, or
            # its own without aggregation)
            gaps = [float(np.max(np.abs(log_pi - local)))
                    for log_pi, local in zip(logs, self._local, strict=True)]
            row["fed/local_policy_gap"] = float(np.mean(gaps))
            row["fed/local_policy_gap_max"] = float(np.max(gaps))
        self._local = []
        return row


def _finite(learners: Sequence[Learner]) -> list[FiniteLearner]:
    return [lr for lr in learners if isinstance(lr, FiniteLearner)]


def _check_transform(transform: UpdateTransform, settings: RunSettings,
                     learners: Sequence[Learner]) -> None:
    if not groups_for_mode(settings.aggregate, learners[0].group_names) or len(learners) < 2:
        raise ConfigError(f"an update transform changes aggregated updates; aggregate="
                          f"{settings.aggregate.value} with {len(learners)} learner(s) aggregates none")
    bad = [i for i in transform.clients if not 0 <= i < len(learners)]
    if bad:
        raise ConfigError(f"transformed clients {sorted(transform.clients)}: the run has clients "
                          f"0..{len(learners) - 1}")


def simulate(settings: RunSettings, shards: Sequence[Shard], out: Path | None = None,
             progress: bool = True, on_round: Callable[[dict[str, Any]], None] | None = None,
             transforms: Sequence[UpdateTransform] = ()) -> RunResult:
    """Run the federation; with ``out``, write metrics.jsonl (a line per round, as it ends),
    summary.json and the learned reward(s) there. Returns the summary and the rows."""
    t0 = time.perf_counter()
    run_id = uuid.uuid4().hex  # provenance of the reward file and the summary
    learners = build_learners(settings, shards)
    for transform in transforms:
        _check_transform(transform, settings, learners)
    random_return = learners[0].random_return()
    # Theorem 1's diagnostics read every shard in the clear: not in a run that is private.
    diagnostics = (FiniteDiagnostics(settings, shards) if isinstance(learners[0], FiniteLearner)
                   and not settings.dp.enabled else None)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.jsonl").write_text("")
    history: list[dict[str, Any]] = []
    bar = tqdm(range(settings.rounds), desc=f"{settings.aggregate.value} {settings.env}",
               disable=not progress, unit="round")
    names = groups_for_mode(settings.aggregate, learners[0].group_names)
    reference: Groups | None = None
    server_opt = ServerOptimizer(settings.server_opt)
    for m in bar:
        r = m + 1
        evaluated = r % settings.eval_every == 0 or r == settings.rounds
        hook = diagnostics.before_aggregation if diagnostics is not None and evaluated else None
        training = run_round(learners, settings, reference, r, transforms, hook, server_opt)
        if names and len(learners) > 1:
            reference = learners[0].get_groups(names)  # the global model every client now holds
        row = round_row(r, settings.local_steps, dict(enumerate(training)))
        # under DP every local step of ML-IRL is one noisy reward step: count those taken
        row.update(privacy_ledger(settings, r, steps=max(lr.steps for lr in learners)))
        if evaluated:
            add_evaluations(row, {i: lr.evaluate() for i, lr in enumerate(learners)})
            if diagnostics is not None:
                row.update(diagnostics(learners))
        row["wall_seconds"] = time.perf_counter() - t0
        history.append(row)
        if out is not None:
            with (out / "metrics.jsonl").open("a") as f:
                f.write(finite_json(row, "metrics.jsonl") + "\n")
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
    if transforms:
        summary["update_transforms"] = [t.describe() for t in transforms]
    summary["run_id"] = run_id
    if out is not None:
        save_reward(out / "reward.safetensors", learners[0].reward_state(), settings,
                    round_=settings.rounds, model=model_of(settings, len(learners)), run_id=run_id)
        for i, learner in enumerate(learners[1:], start=1):
            if settings.aggregate not in (AggregateMode.DUAL, AggregateMode.REWARD_ONLY):
                save_reward(out / f"reward_client{i}.safetensors", learner.reward_state(),
                            settings, round_=settings.rounds, model=f"client {i}", run_id=run_id)
        (out / "summary.json").write_text(finite_json(summary, "summary.json", indent=2) + "\n")
    return RunResult(summary, history)
