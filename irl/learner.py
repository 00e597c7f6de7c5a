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
  ``reward`` group is its discriminator (SAC's reward is 0.2 log D(s)); f-IRL's discriminator
  is local and not a group; BC has only the ``actor`` group and an empty ``reward_state``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import Shard, SpaceSpec
from fmlirl.irl.config import LearnerConfig

if TYPE_CHECKING:
    from fmlirl.common.wire import GroupsSpec


class Learner(Protocol):
    group_names: tuple[str, ...]
    num_demos: int
    steps: int

    def local_step(self) -> dict[str, float]:
        """Run one local bi-level step; return its metrics (keys prefixed ``irl/``, ``sac/``)."""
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

        return FiniteLearner(env_id, shards, config.finite, seed)  # starts at theta = 0, Q = 0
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


def learner_spec(env_id: str, config: LearnerConfig) -> GroupsSpec:
    """What every client's groups look like for ``env_id`` and ``config``: group -> tensor name ->
    (dtype, shape), from a learner built on a one-trajectory placeholder shard (shapes depend on
    the spaces and the settings, never on the demonstrations). The server checks every update
    against it, so no client, the first one included, can impose other shapes on a run."""
    from fmlirl.common.wire import group_spec

    space = space_spec(env_id)
    if space.kind == "finite":
        obs = np.zeros((1, 2), dtype=np.int64)
        act = np.zeros((1, 2), dtype=np.int64)
    else:
        obs = np.zeros((1, 2, space.obs_dim), dtype=np.float32)
        act = np.zeros((1, 2, space.act_dim), dtype=np.float32)
    placeholder = Shard(obs, act, np.array([2], dtype=np.int64), {"env_id": env_id},
                        path="<placeholder>")
    learner = make_learner(env_id, [placeholder], config, seed=0)
    return group_spec(learner.get_groups(getattr(learner, "group_names", None)))
