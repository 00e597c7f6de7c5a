"""What ``fml bench theorem1`` runs: its experiments as data, and the cells they need.

A cell is one run of Algorithm 1 on a finite MDP with exact gradients (10): its clients, mode,
sigma, T, discount and data draw. Theorem 1's step size alpha_0 / (mT + k)^sigma does not depend
on M, so a run of M rounds is the first M rounds of any longer run: each cell runs once, for the
most rounds any experiment asks of it, and every M up to that is read off its first M rounds.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from fmlirl.irl.mdp import GRIDWORLD_ID, TINY_GRIDWORLD_ID

FROZEN_LAKE = "FrozenLake8x8-v1"
HORIZON_EPS = 0.002
"""Demonstrations last until gamma^L <= this (L = 59 steps at gamma 0.9), as the bundled
shards do: the likelihood (6) sums to infinity and the occupancy is summed over t < L."""

BUNDLED = -1
"""The ``draw`` of a cell on the bundled shards (the settings of ``fml bench finite``)."""

BENCH_ROUNDS = {GRIDWORLD_ID: 40, FROZEN_LAKE: 25}
"""M of ``fml bench finite`` and of the cpu preset (T = 5), per env."""


@dataclass(frozen=True, order=True)
class Cell:
    """One run: ``clients`` non-iid clients (client i holds demonstrations of expertise level
    i mod 3) under ``mode`` (dual aggregation, or one centralized learner on their pooled
    data), Theorem 1's step size with ``sigma``, T = ``local_steps``, discount ``gamma``;
    ``draw`` seeds the clients' demonstrations (``BUNDLED``: the bundled shards)."""

    env: str
    clients: int
    mode: str
    sigma: float
    local_steps: int
    gamma: float
    draw: int

    @property
    def name(self) -> str:
        data = "bundled" if self.draw == BUNDLED else f"draw{self.draw}"
        return (f"{self.env.replace('/', '_')}-N{self.clients}-{self.mode}-sigma{self.sigma:g}"
                f"-T{self.local_steps}-gamma{self.gamma:g}-{data}")


@dataclass(frozen=True)
class Plan:
    """The experiment grid of a tier (``full``: docs/theorem1.md; ``quick``: the test's)."""

    name: str
    env: str
    sigmas: tuple[float, ...]
    """The step-size exponents of the rate and T experiments."""
    ts: tuple[int, ...]
    """T of the T sweeps."""
    rate_t: int
    """T of the rate-in-M experiment."""
    rate_rounds: int
    """Its M, the largest; the slopes are fitted over M in [fit_from, rate_rounds]."""
    fit_from: int
    budget: int
    """M * T of the fixed-budget T sweep (M = budget / T)."""
    fixed_rounds: int
    """M of the fixed-rounds T sweep."""
    gammas: tuple[float, ...]
    """Discounts of the T sweeps at ``sigma_gamma`` (how the sweet spot moves with gamma)."""
    sigma_gamma: float
    gamma: float
    """The env's discount, of every other experiment."""
    clients: tuple[int, ...]
    """Client counts of the rate experiment (the T sweeps use the first)."""
    draws: int
    """Data draws per setting: the intervals are over them."""
    trajectories: int
    """Demonstrations per client."""
    frozen_rounds: int = 0
    """M of the FrozenLake8x8 arm (0: none): no finite maximiser there."""
    frozen_draws: int = 0
    bench_sigmas: tuple[float, ...] = field(default=())
    """sigma values compared at ``fml bench finite``'s settings on the bundled shards."""


FULL = Plan(
    name="full", env=GRIDWORLD_ID, sigmas=(0.25, 0.5, 0.75), ts=(1, 2, 5, 10, 20, 50), rate_t=5,
    rate_rounds=1000, fit_from=10, budget=1000, fixed_rounds=50, gammas=(0.8, 0.9, 0.95),
    sigma_gamma=0.5, gamma=0.9, clients=(3, 10), draws=5, trajectories=3, frozen_rounds=200,
    frozen_draws=3, bench_sigmas=(0.0, 0.25, 0.5, 0.75))
QUICK = Plan(
    name="quick", env=TINY_GRIDWORLD_ID, sigmas=(0.5,), ts=(1, 5), rate_t=5, rate_rounds=100,
    fit_from=5, budget=100, fixed_rounds=10, gammas=(0.9,), sigma_gamma=0.5, gamma=0.9,
    clients=(3,), draws=3, trajectories=3)
PLANS = {p.name: p for p in (FULL, QUICK)}


def horizon(gamma: float) -> int:
    """Demonstration length L for a discount: the least L with gamma^L <= HORIZON_EPS."""
    return math.ceil(math.log(HORIZON_EPS) / math.log(gamma))


def rate_cells(plan: Plan) -> dict[Cell, int]:
    """M over two decades at T = rate_t, every sigma, client count, federated and centralized."""
    return {Cell(plan.env, n, mode, s, plan.rate_t, plan.gamma, d): plan.rate_rounds
            for n in plan.clients for mode in ("dual", "centralized") for s in plan.sigmas
            for d in range(plan.draws)}


def sweep_settings(plan: Plan) -> list[tuple[float, float]]:
    """(sigma, gamma) of the T sweeps: every sigma at the env's gamma, and every gamma at
    ``sigma_gamma``."""
    pairs = [(s, plan.gamma) for s in plan.sigmas]
    pairs += [(plan.sigma_gamma, g) for g in plan.gammas if (plan.sigma_gamma, g) not in pairs]
    return pairs


def sweep_cells(plan: Plan) -> dict[Cell, int]:
    """T in ``ts`` at a fixed budget M * T and at a fixed M, dual, the first client count."""
    n = plan.clients[0]
    return {Cell(plan.env, n, "dual", s, t, g, d): max(plan.budget // t, plan.fixed_rounds)
            for s, g in sweep_settings(plan) for t in plan.ts for d in range(plan.draws)}


def frozen_cells(plan: Plan) -> dict[Cell, int]:
    """FrozenLake8x8 (per-state reward, no finite maximiser): the rate experiment at sigma 0.5."""
    if not plan.frozen_rounds:
        return {}
    return {Cell(FROZEN_LAKE, 3, mode, 0.5, plan.rate_t, 0.99, d): plan.frozen_rounds
            for mode in ("dual", "centralized") for d in range(plan.frozen_draws)}


def bench_cells(plan: Plan) -> dict[Cell, int]:
    """``fml bench finite``'s dual runs (bundled shards, T = 5, its M) at each sigma."""
    return {Cell(env, 3, "dual", s, 5, 0.9 if env == GRIDWORLD_ID else 0.99, BUNDLED): m
            for env, m in BENCH_ROUNDS.items() for s in plan.bench_sigmas}


def all_cells(plan: Plan) -> dict[Cell, int]:
    """Every cell of the plan with the most rounds any experiment needs of it."""
    cells: dict[Cell, int] = {}
    for part in (rate_cells(plan), sweep_cells(plan), frozen_cells(plan), bench_cells(plan)):
        merge(cells, part.items())
    return cells


def merge(into: dict[Cell, int], items: Iterable[tuple[Cell, int]]) -> None:
    for cell, rounds in items:
        into[cell] = max(into.get(cell, 0), rounds)
