"""Finite MDPs with a known transition model: the project's gridworld and gymnasium's toy-text.

An MDP here is plain arrays: ``P[s, a, s']``, the true expected reward ``R[s, a]`` (reporting
only), the initial distribution ``eta[s]`` and reward features ``phi[s, a, :]``. Terminal states
of episodic environments become absorbing states with zero reward, so every trajectory has the
same length and expert and agent are summed over the same horizon.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

GRIDWORLD_ID = "fmlirl/Gridworld-v0"
TINY_GRIDWORLD_ID = "fmlirl/TinyGridworld-v0"
GRIDWORLD_SIZES = {GRIDWORLD_ID: 8, TINY_GRIDWORLD_ID: 3}
"""The project's own gridworlds: the 8x8 one of the benchmarks and a 3x3 one (9 states, grass,
one mud and one lava cell between the start and the goal) small enough to check by hand."""

# Gridworld terrain: (name, true reward). Features are the one-hot terrain type of the cell.
TERRAIN = (("grass", 0.0), ("mud", -0.3), ("lava", -1.0), ("goal", 1.0))
# stay, up, down, left, right
MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))


@dataclass(frozen=True)
class FiniteMDP:
    env_id: str
    P: np.ndarray  # (S, A, S) transition probabilities
    R: np.ndarray  # (S, A) true expected reward, for reporting only
    eta: np.ndarray  # (S,) initial state distribution
    features: np.ndarray  # (S, A, F) features for a linear reward
    absorbing: np.ndarray  # (S,) bool, states that end an episode

    @property
    def n_states(self) -> int:
        return int(self.P.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.P.shape[1])

    def reward_features(self, kind: str) -> np.ndarray:
        """Feature matrix (S, A, d) of r(s, a; theta) = phi(s, a) . theta.

        ``tabular``: one parameter per (s, a); ``state``: one per state, r(s); ``linear``: the
        environment's own features.
        """
        S, A = self.n_states, self.n_actions
        if kind == "tabular":
            return np.eye(S * A).reshape(S, A, S * A)
        if kind == "state":
            return np.repeat(np.eye(S)[:, None, :], A, axis=1)
        if kind == "linear":
            return self.features.astype(np.float64)
        raise ValueError(f"unknown reward parameterisation {kind!r} (tabular, state, linear)")

    def sample_trajectories(
        self, policy: np.ndarray, n: int, length: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """n trajectories of ``length`` steps under ``policy[s, a]``: int64 states and actions."""
        S, A = self.n_states, self.n_actions
        states = np.empty((n, length), dtype=np.int64)
        actions = np.empty((n, length), dtype=np.int64)
        s = rng.choice(S, size=n, p=self.eta)
        cum_pi = np.cumsum(policy, axis=1)
        cum_P = np.cumsum(self.P, axis=2)
        for t in range(length):
            a = (rng.random(n)[:, None] > cum_pi[s]).sum(axis=1).clip(0, A - 1)
            states[:, t], actions[:, t] = s, a
            s = (rng.random(n)[:, None] > cum_P[s, a]).sum(axis=1).clip(0, S - 1)
        return states, actions


def gridworld(size: int = 8, slip: float = 0.2, seed: int = 0,
              env_id: str = GRIDWORLD_ID) -> FiniteMDP:
    """A size x size grid with terrain-typed cells and a linear true reward in those features.

    Five actions (stay, up, down, left, right); with probability ``slip`` the move goes in a
    uniformly random direction instead. Walls keep the agent in place. The layout is a fixed
    function of ``seed``: the goal in the bottom-right corner, about 15% lava and 20% mud
    elsewhere; episodes start uniformly in the top-left 2x2 block. The task is continuing: the
    goal pays each step the agent stays on it.
    """
    rng = np.random.default_rng(seed)
    S, A = size * size, len(MOVES)
    terrain = rng.choice(3, size=S, p=[0.65, 0.2, 0.15])
    starts = [r * size + c for r in range(2) for c in range(2)]
    terrain[starts] = 0
    terrain[S - 1] = 3
    P = np.zeros((S, A, S))
    for s in range(S):
        r, c = divmod(s, size)
        for a in range(A):
            for b, (dr, dc) in enumerate(MOVES):
                p = (1.0 - slip) * (a == b) + slip * (b > 0) / (len(MOVES) - 1)
                nr, nc = r + dr, c + dc
                if not (0 <= nr < size and 0 <= nc < size):
                    nr, nc = r, c
                P[s, a, nr * size + nc] += p
    onehot = np.eye(len(TERRAIN))[terrain]  # (S, F)
    w_true = np.array([w for _, w in TERRAIN])
    R = np.repeat((onehot @ w_true)[:, None], A, axis=1)
    eta = np.zeros(S)
    eta[starts] = 1.0 / len(starts)
    features = np.repeat(onehot[:, None, :], A, axis=1)
    return FiniteMDP(env_id, P, R, eta, features, np.zeros(S, dtype=bool))


def from_toy_text(env_id: str, **kwargs: Any) -> FiniteMDP:
    """The model of a gymnasium env with Discrete spaces that exposes ``unwrapped.P``.

    Terminal states become absorbing with zero reward. Features for ``linear`` are the one-hot
    state (the toy-text envs have no others).
    """
    env = gym.make(env_id, **kwargs)
    try:
        obs_space, act_space = env.observation_space, env.action_space
        model = getattr(env.unwrapped, "P", None)
        if not isinstance(obs_space, gym.spaces.Discrete) or not isinstance(
            act_space, gym.spaces.Discrete
        ) or not isinstance(model, dict):
            raise ValueError(f"{env_id} is not a finite MDP with a known model (Discrete spaces "
                             "and unwrapped.P)")
        S, A = int(obs_space.n), int(act_space.n)
        P, R = np.zeros((S, A, S)), np.zeros((S, A))
        absorbing = np.zeros(S, dtype=bool)
        for s in range(S):
            for a in range(A):
                for prob, s_next, reward, terminated in model[s][a]:
                    P[s, a, s_next] += prob
                    R[s, a] += prob * reward
                    if terminated:
                        absorbing[s_next] = True
        for s in map(int, np.flatnonzero(absorbing)):
            P[s] = 0.0
            P[s, :, s] = 1.0
            R[s] = 0.0
        eta = np.asarray(getattr(env.unwrapped, "initial_state_distrib", None), dtype=np.float64)
        if eta.shape != (S,):
            env.reset(seed=0)
            eta = np.zeros(S)
            eta[int(env.unwrapped.s)] = 1.0  # type: ignore[attr-defined]
        features = np.repeat(np.eye(S)[:, None, :], A, axis=1)
        return FiniteMDP(env_id, P, R, eta / eta.sum(), features, absorbing)
    finally:
        env.close()


def is_gridworld(env_id: str) -> bool:
    """Whether ``env_id`` is one of the project's gridworlds (linear terrain features)."""
    return env_id in GRIDWORLD_SIZES


def make_mdp(env_id: str) -> FiniteMDP:
    """The finite MDP for an id: one of the project's gridworlds or a gymnasium toy-text env."""
    if is_gridworld(env_id):
        return gridworld(size=GRIDWORLD_SIZES[env_id], env_id=env_id)
    return from_toy_text(env_id)


def is_finite_env(env_id: str) -> bool:
    """Whether ``env_id`` names a finite MDP (Discrete observations and actions)."""
    if is_gridworld(env_id):
        return True
    env = gym.make(env_id)
    try:
        return isinstance(env.observation_space, gym.spaces.Discrete) and isinstance(
            env.action_space, gym.spaces.Discrete
        )
    finally:
        env.close()
