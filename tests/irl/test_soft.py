"""The finite-MDP maths against hand computation: eq. (7)-(10) on tiny MDPs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmlirl.irl import soft


def one_state(r: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """One state, len(r) actions, every action loops back."""
    return np.ones((1, len(r), 1)), np.array([r], dtype=np.float64)


def random_mdp(S: int, A: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    P = rng.random((S, A, S)) ** 3
    P /= P.sum(axis=2, keepdims=True)
    phi = rng.normal(size=(S, A, d))
    eta = rng.random(S)
    return P, phi, eta / eta.sum()


def test_soft_bellman_fixed_point_by_hand() -> None:
    # Q(a) = r(a) + g V, V = log sum exp Q  =>  V = log(e^1 + e^0) / (1 - g)
    g = 0.5
    P, r = one_state([1.0, 0.0])
    Q = soft.soft_optimal_q(P, r, g)
    V = math.log(math.e + 1.0) / (1 - g)
    np.testing.assert_allclose(Q, [[1.0 + g * V, g * V]], atol=1e-9)
    assert soft.soft_bellman_residual(P, r, Q, g) < 1e-9


def test_boltzmann_policy_by_hand() -> None:
    pi = soft.boltzmann_policy(np.array([[1.0, 0.0], [2.0, 2.0]]))
    np.testing.assert_allclose(pi, [[math.e / (math.e + 1), 1 / (math.e + 1)], [0.5, 0.5]])
    # Invariant to a per-state shift, and stable for large Q.
    np.testing.assert_allclose(soft.boltzmann_policy(np.array([[1001.0, 1000.0]])), pi[:1])


def test_soft_policy_evaluation_by_hand() -> None:
    # One state, uniform policy over 2 actions: V = (mean r + log 2) / (1 - g).
    g = 0.9
    P, r = one_state([1.0, -1.0])
    Q = soft.soft_policy_evaluation(P, r, np.array([[0.5, 0.5]]), g)
    V = (0.0 + math.log(2)) / (1 - g)
    np.testing.assert_allclose(Q, r + g * V, atol=1e-9)


def test_soft_policy_evaluation_satisfies_eq8() -> None:
    P, phi, _ = random_mdp(5, 3, 2, seed=0)
    r = phi @ np.array([0.7, -0.4])
    pi = soft.boltzmann_policy(np.random.default_rng(1).normal(size=(5, 3)))
    Q = soft.soft_policy_evaluation(P, r, pi, 0.8)
    V = (pi * (Q - np.log(pi))).sum(axis=1)
    np.testing.assert_allclose(Q, r + 0.8 * P @ V, atol=1e-10)


def test_policy_iteration_reaches_the_soft_optimum() -> None:
    P, phi, _ = random_mdp(6, 3, 2, seed=2)
    r = phi @ np.array([1.0, 0.5])
    Q = soft.soft_optimal_q(P, r, 0.9)
    assert soft.soft_bellman_residual(P, r, Q, 0.9) < 1e-8
    # Repeated evaluation + improvement (the local steps with theta fixed) converges to it too.
    Qk = np.zeros_like(r)
    for _ in range(50):
        Qk = soft.soft_policy_evaluation(P, r, soft.boltzmann_policy(Qk), 0.9)
    np.testing.assert_allclose(Qk, Q, atol=1e-8)


def test_occupancy_finite_horizon_tends_to_infinite() -> None:
    P, _, eta = random_mdp(4, 2, 1, seed=3)
    pi = np.full((4, 2), 0.5)
    d_inf = soft.state_action_occupancy(P, pi, eta, 0.7)
    d_long = soft.state_action_occupancy(P, pi, eta, 0.7, horizon=200)
    np.testing.assert_allclose(d_long, d_inf, atol=1e-12)
    assert d_inf.sum() == pytest.approx(1 / (1 - 0.7))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_gradient_matches_finite_differences(seed: int) -> None:
    """Eq. (10) equals the derivative of l(theta) = E_expert[sum_t g^t log pi_theta(a_t|s_t)]."""
    gamma = 0.8
    P, phi, eta = random_mdp(4, 3, 3, seed)
    expert = soft.boltzmann_policy(np.random.default_rng(seed + 10).normal(size=(4, 3)) * 2)
    d_expert = soft.state_action_occupancy(P, expert, eta, gamma)
    expert_features = np.einsum("sa,sad->d", d_expert, phi)

    def loglik(theta: np.ndarray) -> float:
        Q = soft.soft_optimal_q(P, phi @ theta, gamma, tol=1e-13)
        return soft.expected_log_likelihood(soft.log_boltzmann_policy(Q), d_expert)

    theta = np.random.default_rng(seed + 20).normal(size=3)
    pi_theta = soft.boltzmann_policy(soft.soft_optimal_q(P, phi @ theta, gamma, tol=1e-13))
    grad = soft.reward_gradient(phi, expert_features,
                                soft.state_action_occupancy(P, pi_theta, eta, gamma))
    eps = 1e-5
    fd = np.array([(loglik(theta + eps * e) - loglik(theta - eps * e)) / (2 * eps)
                   for e in np.eye(3)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_sampled_feature_sums_match_hand_computation() -> None:
    phi = np.arange(12, dtype=np.float64).reshape(3, 2, 2)
    states = np.array([[0, 1, 2]])
    actions = np.array([[1, 0, 1]])
    h = soft.discounted_feature_sums(phi, states, actions, np.array([2]), 0.5)
    np.testing.assert_allclose(h, [phi[0, 1] + 0.5 * phi[1, 0]])  # step 2 is padding
