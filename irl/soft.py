"""The paper's theory on a finite MDP, computed exactly: eq. (7)-(11) and Theorem 1's quantities.

Conventions: entropy weight 1 and Boltzmann temperature 1, as in eq. (3) and (9); arrays are
float64; ``P[s, a, s']``, rewards and Q-functions are (S, A), policies are (S, A) rows summing to
1, features are (S, A, d).
"""

from __future__ import annotations

import numpy as np


def logsumexp(x: np.ndarray, axis: int, keepdims: bool = False) -> np.ndarray:
    """Stable log sum exp along ``axis``."""
    m = np.max(x, axis=axis, keepdims=True)
    out = m + np.log(np.exp(x - m).sum(axis=axis, keepdims=True))
    return out if keepdims else np.squeeze(out, axis=axis)


def boltzmann_policy(Q: np.ndarray) -> np.ndarray:
    """pi(a|s) proportional to exp Q(s, a), eq. (9) and (14)."""
    return np.exp(log_boltzmann_policy(Q))


def log_boltzmann_policy(Q: np.ndarray) -> np.ndarray:
    """log pi(a|s) = Q(s, a) - log sum_b exp Q(s, b), eq. (30)."""
    return Q - logsumexp(Q, axis=1, keepdims=True)


def soft_policy_evaluation(
    P: np.ndarray, r: np.ndarray, policy: np.ndarray, gamma: float
) -> np.ndarray:
    """Exact soft Q-function of ``policy`` under reward ``r``, eq. (7)-(8).

    Solves Q = r + gamma P V with V(s) = sum_a pi(a|s) (Q(s, a) - log pi(a|s)), the fixed point
    of the soft Bellman equation (22), as one linear system in V.
    """
    S = P.shape[0]
    logpi = np.log(np.clip(policy, 1e-300, None))
    r_pi = (policy * (r - logpi)).sum(axis=1)  # expected reward plus entropy, per state
    P_pi = np.einsum("sa,sat->st", policy, P)
    V = np.linalg.solve(np.eye(S) - gamma * P_pi, r_pi)
    return r + gamma * P @ V


def soft_optimal_q(
    P: np.ndarray, r: np.ndarray, gamma: float, tol: float = 1e-10, max_iter: int = 1000,
    q0: np.ndarray | None = None,
) -> np.ndarray:
    """Soft-optimal Q*, the fixed point of Q = r + gamma P log sum_a exp Q (soft value iteration's).

    Computed by soft POLICY iteration, not value iteration: exact evaluation (8) of the
    Boltzmann policy (9) of the current Q, repeated; it reaches the same fixed point as value
    iteration's gamma-contraction in a handful of iterations instead of thousands. ``q0``
    warm-starts it.
    """
    Q = np.zeros_like(r) if q0 is None else q0
    for _ in range(max_iter):
        Q_new = soft_policy_evaluation(P, r, boltzmann_policy(Q), gamma)
        # Relative: learned rewards reach |Q| of thousands, where 1e-10 is below float64 noise.
        if np.max(np.abs(Q_new - Q)) <= tol * (1.0 + np.max(np.abs(Q_new))):
            return Q_new
        Q = Q_new
    raise RuntimeError(f"soft policy iteration did not converge in {max_iter} iterations")


def soft_bellman_residual(P: np.ndarray, r: np.ndarray, Q: np.ndarray, gamma: float) -> float:
    """max |Q - (r + gamma P log sum exp Q)|: zero exactly at the soft-optimal Q*."""
    return float(np.max(np.abs(Q - (r + gamma * P @ logsumexp(Q, axis=1)))))


def state_action_occupancy(
    P: np.ndarray, policy: np.ndarray, eta: np.ndarray, gamma: float, horizon: int | None = None
) -> np.ndarray:
    """Discounted occupancy d(s, a) = sum_t gamma^t Pr(s_t = s, a_t = a), s_0 ~ eta.

    ``horizon=None`` sums to infinity (a linear solve); otherwise over t < horizon, to match
    demonstrations of that length.
    """
    P_pi = np.einsum("sa,sat->st", policy, P)  # the state chain under the policy
    if horizon is None:
        d_s = np.linalg.solve(np.eye(P.shape[0]) - gamma * P_pi.T, eta)
    else:
        d_s = np.zeros(P.shape[0])
        mu = eta.astype(np.float64)
        for t in range(horizon):
            d_s += gamma**t * mu
            mu = mu @ P_pi
    return d_s[:, None] * policy


def discounted_feature_sums(
    features: np.ndarray, states: np.ndarray, actions: np.ndarray, lengths: np.ndarray,
    gamma: float,
) -> np.ndarray:
    """h(tau) = sum_t gamma^t grad_theta r(s_t, a_t) for each trajectory (K, d), eq. (11)."""
    L = states.shape[1]
    w = gamma ** np.arange(L)[None, :] * (np.arange(L)[None, :] < lengths[:, None])
    return np.einsum("kt,ktd->kd", w, features[states, actions])


def reward_gradient(
    features: np.ndarray, expert_features: np.ndarray, occupancy: np.ndarray
) -> np.ndarray:
    """Exact eq. (10): E_expert[sum gamma^t grad r] - E_pi[sum gamma^t grad r].

    ``expert_features`` is the expert term (d,), the mean of :func:`discounted_feature_sums` over
    the demonstrations; the agent term is the occupancy-weighted feature sum.
    """
    return expert_features - np.einsum("sa,sad->d", occupancy, features)


def expected_log_likelihood(log_policy: np.ndarray, expert_occupancy: np.ndarray) -> float:
    """l(theta) = E_expert[sum_t gamma^t log pi(a_t|s_t)], eq. (2)/(6), from the expert's occupancy."""
    return float((expert_occupancy * log_policy).sum())


def policy_return(
    P: np.ndarray, R: np.ndarray, policy: np.ndarray, eta: np.ndarray, gamma: float,
    horizon: int | None = None,
) -> float:
    """Expected discounted (non-soft) return of ``policy`` under reward ``R``."""
    return float((state_action_occupancy(P, policy, eta, gamma, horizon) * R).sum())
