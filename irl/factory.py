"""Which learner a task and a method get, and client i's learner in a federated run.

The in-process simulation (:mod:`fmlirl.irl.federation`), the client daemon and the benchmarks
all build their learners here, so client i is the same learner wherever it runs.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from fmlirl.common.shards import Shard, SpaceSpec
from fmlirl.irl.baselines import BCLearner, FIRLLearner, GAILLearner
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.continuous import ContinuousLearner
from fmlirl.irl.finite import FiniteLearner, finite_spec
from fmlirl.irl.learner import Learner
from fmlirl.irl.mdp import is_finite_env, make_mdp


def is_finite(env_id: str) -> bool:
    """Whether ``env_id`` is a finite MDP of :mod:`fmlirl.irl.mdp` (else a gymnasium task)."""
    return is_finite_env(env_id)


def space_spec(env_id: str) -> SpaceSpec:
    """The ids and spaces a shard for ``env_id`` must match."""
    if is_finite(env_id):
        return finite_spec(make_mdp(env_id))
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
        # starts at theta = 0, Q = 0
        return FiniteLearner(env_id, shards, config.finite, seed, dp=config.dp)
    init_seed = seed if init_seed is None else init_seed
    if method == "mlirl":
        return ContinuousLearner(env_id, shards, config, seed, init_seed=init_seed)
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
