"""The one learner interface that the simulation, the client daemon and the benchmarks drive.

What a synchronisation does (``set_groups``), in one place:

- ``reward``: the reward parameters are replaced by the aggregate (eq. 15). The reward
  optimiser's moments (continuous backend: Adam) stay local.
- ``critic``: the online soft Q-function is replaced by the aggregate (eq. 13). In the continuous
  backend the target critic is reset to the same averaged Q (a fresh start of its Polyak
  average); the critic's Adam moments stay local. On a finite MDP the Q-table is the critic.
- ``actor``: the policy is re-synchronised with the averaged Q (eq. 14). On a finite MDP this is
  exact and implicit: the policy is always the Boltzmann policy of the Q-table, so there is no
  actor group. In the continuous backend the SAC actor is the parametric stand-in for that
  Boltzmann policy; it is averaged together with the critic, and its Adam moments stay local.
- The replay buffer, the environment and its RNG state, and the demonstrations never leave the
  client and are never touched by a sync.
- Baselines (:mod:`fmlirl.irl.baselines`, run with ``aggregate=none`` as in the paper): GAIL's
  ``reward`` group is its discriminator (SAC's reward is 0.2 (-log(1 - D(s))) by default);
  f-IRL's discriminator is local and not a group; BC has only the ``actor`` group and an empty
  ``reward_state``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import torch

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import Shard, SpaceSpec
from fmlirl.irl.config import LearnerConfig


class Learner(Protocol):
    group_names: tuple[str, ...]
    """The parameter groups this learner has (a subset of reward, critic, actor)."""
    num_demos: int
    """Demonstrations it holds (the ``demos`` weighting)."""
    steps: int
    """Local steps done."""
    env_steps: int
    """Learning environment steps spent so far (evaluation episodes are not counted; 0 on a
    finite MDP, whose model is known)."""

    def local_step(self) -> dict[str, float]:
        """Run one local bi-level step; return its metrics (keys prefixed ``irl/``, ``sac/``)."""
        ...

    def train_policy(self, steps: int) -> None:
        """``steps`` steps of the lower level alone, under the current reward (no reward step):
        SAC environment steps, each with its updates (continuous); soft policy iteration sweeps,
        eq. (7)-(9) (finite MDP); gradient steps (BC, which has no reward)."""
        ...

    def get_groups(self, names: Sequence[str] | None = None) -> Groups:
        """Named parameter groups as plain name -> tensor maps (copies)."""
        ...

    def set_groups(self, groups: Groups) -> None:
        """Load aggregated groups; see the module docstring for what this does to the rest."""
        ...

    def evaluate(self) -> dict[str, float]:
        """True-reward evaluation of the current policy (``eval/true_return``, ...)."""
        ...

    def random_return(self) -> float:
        """True return of a uniformly random policy, the zero of normalised scores."""
        ...

    def reward_state(self) -> dict[str, torch.Tensor]:
        """The reward parameters, for saving."""
        ...


def is_finite(env_id: str) -> bool:
    from fmlirl.irl.mdp import is_finite_env

    return is_finite_env(env_id)


def space_spec(env_id: str) -> SpaceSpec:
    """The ids and spaces a shard for ``env_id`` must match."""
    if is_finite(env_id):
        from fmlirl.irl.finite import finite_spec
        from fmlirl.irl.mdp import make_mdp

        return finite_spec(make_mdp(env_id))
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        obs, act = env.observation_space, env.action_space
        if not isinstance(obs, gym.spaces.Box) or not isinstance(act, gym.spaces.Box):
            raise ValueError(f"{env_id}: continuous learning needs Box observations and actions")
        return SpaceSpec(env_id, "continuous", int(np.prod(obs.shape)), int(np.prod(act.shape)),
                         tuple(float(x) for x in act.low), tuple(float(x) for x in act.high))
    finally:
        env.close()


def make_learner(env_id: str, shards: Sequence[Shard], config: LearnerConfig,
                 seed: int, init_seed: int | None = None) -> Learner:
    """A learner for ``env_id`` on ``shards`` (several shards = their pooled demonstrations).

    ``seed`` drives the client's environments and sampling; ``init_seed`` (default: ``seed``)
    its initial parameters. A federation gives every client the same ``init_seed``: averaging
    networks only makes sense from a common initialisation (as in FedAvg), while every client
    keeps its own environment seed.

    ``config.irl.method`` picks the continuous upper level: ``mlirl`` (F-ML-IRL's) or a
    baseline of :mod:`fmlirl.irl.baselines` (``gail``; ``fkl``, ``rkl``, ``js`` for f-IRL;
    ``bc``). Finite MDPs have no baselines.
    """
    method = config.irl.method
    if is_finite(env_id):
        if method != "mlirl":
            raise ValueError(f"irl.method {method!r} needs a continuous task; {env_id} is a "
                             "finite MDP (only mlirl)")
        from fmlirl.irl.finite import FiniteLearner

        # starts at theta = 0, Q = 0
        return FiniteLearner(env_id, shards, config.finite, seed, dp=config.dp)
    init_seed = seed if init_seed is None else init_seed
    if method == "mlirl":
        from fmlirl.irl.continuous import ContinuousLearner

        return ContinuousLearner(env_id, shards, config, seed, init_seed=init_seed)
    from fmlirl.irl.baselines import BCLearner, FIRLLearner, GAILLearner

    if method == "gail":
        return GAILLearner(env_id, shards, config, seed, init_seed=init_seed)
    if method == "bc":
        return BCLearner(env_id, shards, config, seed, init_seed=init_seed)
    return FIRLLearner(env_id, shards, config, seed, init_seed=init_seed)


def client_seed(seed: int, client: int) -> int:
    """Every client gets its own seed (environment, sampling, network init)."""
    return seed * 1000 + client


def federated_learner(env_id: str, shards: Sequence[Shard], config: LearnerConfig, run_seed: int,
                      index: int) -> Learner:
    """Client ``index``'s learner in a run seeded ``run_seed``: its own seed for environments
    and sampling, the run's common initialisation. The in-process simulation and the client
    daemon both build their learners here, so client i is the same learner in either."""
    return make_learner(env_id, shards, config, client_seed(run_seed, index), init_seed=run_seed)


def run_local_steps(learner: Learner, steps: int,
                    after_step: Callable[[int], None] | None = None) -> dict[str, float]:
    """T local steps (Algorithm 1, lines 6-14 of a round); returns the mean of each metric over
    them, what a client reports for the round. ``after_step(k)`` runs after step k = 1..T."""
    sums: dict[str, float] = {}
    for k in range(steps):
        for key, v in learner.local_step().items():
            sums[key] = sums.get(key, 0.0) + v / steps
        if after_step is not None:
            after_step(k + 1)
    return sums


def run_clients_local_steps(learners: Sequence[Learner], steps: int) -> list[dict[str, float]]:
    """`run_local_steps` of every learner of a simulation: continuous learners with the same
    `lockstep_key` run together as one batch (:func:`fmlirl.irl.continuous.lockstep_local_steps`,
    the same bits per learner as alone) where their nets are at most `LOCKSTEP_MAX_WIDTH` wide,
    the others one after another."""
    from fmlirl.irl.continuous import LOCKSTEP_MAX_WIDTH, ContinuousLearner, lockstep_local_steps

    groups: dict[tuple[str, ...], dict[int, ContinuousLearner]] = {}
    out: dict[int, dict[str, float]] = {}
    for i, learner in enumerate(learners):
        if isinstance(learner, ContinuousLearner):
            wide = max(learner.config.sac.hidden) > LOCKSTEP_MAX_WIDTH  # faster one by one
            key = (*learner.lockstep_key(), str(i)) if wide else learner.lockstep_key()
            groups.setdefault(key, {})[i] = learner
        else:
            out[i] = run_local_steps(learner, steps)
    for batch in groups.values():
        out.update(zip(batch, lockstep_local_steps(list(batch.values()), steps), strict=True))
    return [out[i] for i in range(len(learners))]
