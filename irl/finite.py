"""F-ML-IRL's local bi-level loop on a finite MDP with a known model (eq. 7-12).

One local step: exact soft policy evaluation of the current policy under the current reward
(7)-(8), Boltzmann improvement (9), the likelihood gradient (10) or its trajectory estimate (11),
and a gradient-ascent step on theta (12). Groups on the wire: ``reward`` = {theta} and
``critic`` = {q}; the policy is always the Boltzmann policy of q, so setting an averaged q is
exactly the policy synchronisation of eq. (14).
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import Shard, SpaceSpec
from fmlirl.irl import soft
from fmlirl.irl.config import FiniteConfig
from fmlirl.irl.dp import DPConfig, noise_generator, poisson_sample, release
from fmlirl.irl.mdp import (
    GRIDWORLD_ID,
    TINY_GRIDWORLD_ID,
    FiniteMDP,
    is_gridworld,
    make_mdp,
)


def default_gamma(env_id: str) -> float:
    return 0.9 if is_gridworld(env_id) else 0.99


def default_reward(env_id: str) -> str:
    return "linear" if is_gridworld(env_id) else "state"


def finite_spec(mdp: FiniteMDP) -> SpaceSpec:
    return SpaceSpec(mdp.env_id, "finite", mdp.n_states, mdp.n_actions)


PUBLIC_HORIZONS = {GRIDWORLD_ID: 60, TINY_GRIDWORLD_ID: 60, "FrozenLake8x8-v1": 600}
"""The horizon of each of the project's finite tasks under DP: the length of the demonstrations
``fml experts`` writes for it (irl/experts.py's ``FINITE_LENGTH``, which a test checks)."""


def public_horizon(env_id: str) -> int:
    """The trajectory horizon of a finite task that no demonstration decides: the project's
    (:data:`PUBLIC_HORIZONS`), else gymnasium's time limit of the env."""
    if env_id in PUBLIC_HORIZONS:
        return PUBLIC_HORIZONS[env_id]
    limit = gym.spec(env_id).max_episode_steps
    if not limit:
        raise ValueError(f"{env_id} has no time limit: under differential privacy the finite "
                         "learner needs a public horizon, and the demonstrations' length is not one")
    return int(limit)


class FiniteLearner:
    """One client's F-ML-IRL state on a finite MDP: theta, the soft Q-function, its policy."""

    group_names: tuple[str, ...] = ("reward", "critic")

    def __init__(self, env_id: str, shards: Sequence[Shard], config: FiniteConfig,
                 seed: int, dp: DPConfig | None = None) -> None:
        self.mdp = make_mdp(env_id)
        self.config = config
        self.gamma = config.gamma if config.gamma is not None else default_gamma(env_id)
        kind = default_reward(env_id) if config.reward == "auto" else config.reward
        self.phi = self.mdp.reward_features(kind)  # (S, A, d)
        self.rng = np.random.default_rng(seed)
        self.dp = dp or DPConfig()
        self.states, self.actions, self.lengths = _pool(shards)
        self.horizon = int(self.states.shape[1])
        if self.dp.enabled:
            # Under DP nothing may come from the demonstrations but the release: the horizon is
            # public (not the padded width, i.e. the longest demonstration), and each
            # trajectory is cut or padded to it.
            self.horizon = public_horizon(env_id)
            self.states, self.actions, self.lengths = _fit(
                self.states, self.actions, self.lengths, self.horizon)
        # h(tau) per demonstration; their mean is the expert term of eq. (10).
        self.expert_h = soft.discounted_feature_sums(
            self.phi, self.states, self.actions, self.lengths, self.gamma)
        self.expert_features = self.expert_h.mean(axis=0)
        self.num_demos = int(self.lengths.shape[0])
        if self.dp.enabled:  # irl/dp.py: the expert term is released by the Gaussian mechanism
            self.dp_generator = noise_generator()
            self.dp_units = torch.from_numpy(
                self.expert_h if self.dp.unit == "trajectory" else self._transition_terms())
        self.theta = np.zeros(self.phi.shape[2])
        self.q = np.zeros((self.mdp.n_states, self.mdp.n_actions))
        self.steps = 0  # local steps taken so far, the mT + k of the step-size schedule
        self.env_steps = 0  # the model is known: learning takes no environment steps

    def _transition_terms(self) -> np.ndarray:
        """Each real transition's term of h(tau): gamma^t phi(s_t, a_t), (n * H, d) (padding
        rows zero)."""
        n, H = self.states.shape
        t = np.arange(H)
        real = (t[None, :] < self.lengths[:, None]).astype(np.float64)
        terms = self.phi[self.states, self.actions] * (self.gamma ** t * real)[:, :, None]
        return terms.reshape(n * H, -1)

    def expert_term(self) -> np.ndarray:
        """DP's release of the expert term of eq. (10)-(11) (irl/dp.py)."""
        idx = poisson_sample(self.dp_units.shape[0], self.dp, self.dp_generator)
        return release(self.dp_units[idx], self.num_demos, self.dp, self.dp_generator).numpy()

    @property
    def policy(self) -> np.ndarray:
        return soft.boltzmann_policy(self.q)

    def reward(self, theta: np.ndarray | None = None) -> np.ndarray:
        return self.phi @ (self.theta if theta is None else theta)

    def local_step(self) -> dict[str, float]:
        """One local bi-level step (lines 8-13 of Algorithm 1)."""
        r = self.reward()
        q = soft.soft_policy_evaluation(self.mdp.P, r, self.policy, self.gamma)  # (7)-(8)
        policy = soft.boltzmann_policy(q)  # (9)
        if self.config.gradient == "exact":  # (10)
            d = soft.state_action_occupancy(
                self.mdp.P, policy, self.mdp.eta, self.gamma, self.horizon)
            expert = self.expert_term() if self.dp.enabled else self.expert_features
            g = soft.reward_gradient(self.phi, expert, d)
        else:  # (11), averaged over a batch of expert and agent trajectories
            n = self.config.trajectories
            idx = self.rng.integers(0, self.num_demos, size=n)
            s, a = self.mdp.sample_trajectories(policy, n, self.horizon, self.rng)
            agent_h = soft.discounted_feature_sums(
                self.phi, s, a, np.full(n, self.horizon), self.gamma)
            expert = self.expert_term() if self.dp.enabled else self.expert_h[idx].mean(axis=0)
            g = expert - agent_h.mean(axis=0)
        g = g - self.config.l2 * self.theta
        alpha = (self.config.step_size * (1 - self.gamma)
                 / (self.steps + 1) ** self.config.step_decay)
        gap = float(self.theta @ g)  # expert minus agent discounted reward, under theta
        self.theta = self.theta + alpha * g  # (12)
        self.q = q
        self.steps += 1
        return {"irl/grad_norm": float(np.linalg.norm(g)), "irl/reward_gap": gap,
                "irl/step_size": alpha, "irl/reward_loss": -gap}

    def train_policy(self, steps: int) -> None:
        """``steps`` sweeps of soft policy iteration under the current reward, eq. (7)-(9)
        (evaluate the Boltzmann policy of q, take its Q), with no reward step."""
        r = self.reward()
        for _ in range(steps):
            self.q = soft.soft_policy_evaluation(self.mdp.P, r, self.policy, self.gamma)

    def get_groups(self, names: Sequence[str] | None = None) -> Groups:
        groups = {"reward": {"theta": torch.from_numpy(self.theta.copy())},
                  "critic": {"q": torch.from_numpy(self.q.copy())}}
        return {n: groups[n] for n in (names or self.group_names)}

    def set_groups(self, groups: Groups) -> None:
        if "reward" in groups:
            self.theta = _checked(groups["reward"], "theta", self.theta)
        if "critic" in groups:
            self.q = _checked(groups["critic"], "q", self.q)

    def soft_optimal_policy(self, theta: np.ndarray | None = None) -> np.ndarray:
        """pi_theta: the Boltzmann policy of the soft-optimal Q* under r(theta)."""
        return np.exp(self.log_soft_optimal_policy(theta))

    def log_soft_optimal_policy(self, theta: np.ndarray | None = None) -> np.ndarray:
        """log pi_theta (default: this learner's theta), from Q* warm-started at its Q."""
        return soft.log_boltzmann_policy(
            soft.soft_optimal_q(self.mdp.P, self.reward(theta), self.gamma, q0=self.q))

    def likelihood_gradient(self, theta: np.ndarray,
                            policy: np.ndarray | None = None) -> np.ndarray:
        """Exact grad l_i(theta), eq. (10), at pi_theta (Theorem 1 (ii)); ``policy`` may pass a
        precomputed pi_theta."""
        if policy is None:
            policy = self.soft_optimal_policy(theta)
        d = soft.state_action_occupancy(self.mdp.P, policy, self.mdp.eta, self.gamma,
                                        self.horizon)
        return soft.reward_gradient(self.phi, self.expert_features, d) - self.config.l2 * theta

    def log_policy_distance(self) -> float:
        """||log pi - log pi_theta||_inf against the soft-optimal policy of theta (Theorem 1 (i))."""
        return float(np.max(np.abs(soft.log_boltzmann_policy(self.q)
                                   - self.log_soft_optimal_policy())))

    def true_return(self) -> float:
        """Exact discounted true-reward return of the current (Boltzmann) policy."""
        return soft.policy_return(self.mdp.P, self.mdp.R, self.policy, self.mdp.eta, self.gamma)

    def random_return(self) -> float:
        uniform = np.full_like(self.q, 1.0 / self.mdp.n_actions)
        return soft.policy_return(self.mdp.P, self.mdp.R, uniform, self.mdp.eta, self.gamma)

    def evaluate(self) -> dict[str, float]:
        return {"eval/true_return": self.true_return(),
                "eval/log_policy_distance": self.log_policy_distance()}

    def reward_state(self) -> dict[str, torch.Tensor]:
        return self.get_groups(["reward"])["reward"]


def _checked(group: dict[str, torch.Tensor], name: str, like: np.ndarray) -> np.ndarray:
    if set(group) != {name}:
        raise ValueError(f"expected exactly tensor {name!r}, got {sorted(group)}")
    value = group[name].detach().to(torch.float64).numpy()
    if value.shape != like.shape:
        raise ValueError(f"tensor {name!r} has shape {value.shape}, expected {like.shape}")
    return value.copy()


def _pool(shards: Sequence[Shard]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate shards' trajectories, padding to the longest (padding is masked by lengths)."""
    if not shards:
        raise ValueError("a learner needs at least one shard")
    L = max(s.observations.shape[1] for s in shards)
    states, actions = [], []
    for s in shards:
        pad = ((0, 0), (0, L - s.observations.shape[1]))
        states.append(np.pad(s.observations, pad))
        actions.append(np.pad(s.actions, pad))
    lengths = np.concatenate([s.lengths for s in shards])
    return np.concatenate(states), np.concatenate(actions), lengths


def _fit(states: np.ndarray, actions: np.ndarray, lengths: np.ndarray,
         horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The trajectories cut or padded to exactly ``horizon`` steps, lengths capped at it."""
    pad = ((0, 0), (0, max(horizon - states.shape[1], 0)))
    return (np.pad(states, pad)[:, :horizon], np.pad(actions, pad)[:, :horizon],
            np.minimum(lengths, horizon))
