"""The one learner interface that the simulation, the client daemon and the benchmarks drive.

The implementations are :class:`fmlirl.irl.finite.FiniteLearner`,
:class:`fmlirl.irl.continuous.ContinuousLearner` and the baselines of :mod:`fmlirl.irl.baselines`;
:mod:`fmlirl.irl.factory` builds them, :mod:`fmlirl.irl.federation` runs them together.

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

import torch

from fmlirl.common.aggregation import Groups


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
