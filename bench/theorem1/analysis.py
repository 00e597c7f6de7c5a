"""Theorem 1's quantities from the cells: round averages, fitted slopes with intervals over data
draws, the bound's constants, and the sweet spot in T.

For a run, (27)'s quantity after M rounds is A27(M) = (1/M) sum_{m=1..M} gap(m), gap(m) the
mean over clients of ||log pi_bar(m) - log pi_theta^i(m)||_inf; (28)'s is
A28(M) = (1/M) sum_m ||grad L(theta_bar(m))||^2 (:class:`fmlirl.irl.federation.FiniteDiagnostics`
computes the summands). Their fitted log-log slope in M is compared with the theorem's.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmlirl.bench.theorem1.plan import (
    BUNDLED,
    FROZEN_LAKE,
    Cell,
    Plan,
    bench_cells,
    sweep_settings,
)

Records = Mapping[Cell, Mapping[str, Any]]
TOLERANCE = 0.05
"""How far a fitted slope may sit from the theorem's and still count as matching it."""


# --- statistics -------------------------------------------------------------------------------


def t_quantile(p: float, df: int) -> float:
    """The p-quantile of Student's t with ``df`` degrees of freedom (p > 0.5): bisection on its
    CDF, integrated by Simpson's rule (accurate to about 1e-6 here)."""
    if not 0.5 < p < 1 or df < 1:
        raise ValueError(f"t_quantile needs 0.5 < p < 1 and df >= 1, got {p}, {df}")
    c = math.gamma((df + 1) / 2) / (math.sqrt(df * math.pi) * math.gamma(df / 2))

    def cdf(x: float, n: int = 4000) -> float:
        xs = np.linspace(0.0, x, n + 1)
        f = c * (1 + xs**2 / df) ** (-(df + 1) / 2)
        return 0.5 + float((x / n / 3) * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum()))

    lo, hi = 0.0, 1.0
    while cdf(hi) < p:
        lo, hi = hi, 2 * hi
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return (lo + hi) / 2


@dataclass(frozen=True)
class Interval:
    """A mean over data draws with its two-sided 95% t-interval (lo = hi = mean for one draw)."""

    mean: float
    lo: float
    hi: float
    n: int

    def fmt(self, digits: int = 2) -> str:
        if self.n < 2:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"

    def fmt_g(self) -> str:
        return f"{self.mean:.3g}" if self.n < 2 else f"{self.mean:.3g} [{self.lo:.3g}, {self.hi:.3g}]"


def spread(values: Sequence[float]) -> Interval:
    """A positive magnitude over data draws: its mean with the smallest and largest draw."""
    v = np.asarray(values, dtype=np.float64)
    return Interval(float(v.mean()), float(v.min()), float(v.max()), len(v))


def interval(values: Sequence[float], level: float = 0.95) -> Interval:
    v = np.asarray(values, dtype=np.float64)
    mean = float(v.mean())
    if len(v) < 2:
        return Interval(mean, mean, mean, len(v))
    half = t_quantile(0.5 + level / 2, len(v) - 1) * float(v.std(ddof=1)) / math.sqrt(len(v))
    return Interval(mean, mean - half, mean + half, len(v))


def running_mean(x: ArrayLike) -> np.ndarray:
    """A(M) = (1/M) sum_{m <= M} x(m) for every M (index M - 1)."""
    a = np.asarray(x, dtype=np.float64)
    return np.cumsum(a) / np.arange(1, len(a) + 1)


def m_grid(lo: int, hi: int, points: int = 25) -> np.ndarray:
    """About ``points`` integers from lo to hi, evenly spaced in log M (a fit on them weighs
    every decade alike)."""
    return np.unique(np.round(np.geomspace(lo, hi, points)).astype(int))


def loglog_slope(x: ArrayLike, y: ArrayLike) -> float:
    """Least-squares slope of log y against log x."""
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def window_slope(exponent: float, lo: int, hi: int) -> float:
    """What a rate M^-exponent looks like through the fit window: the fitted slope of the round
    average of a summand that falls exactly as m^-exponent. It is not -exponent at finite M:
    sum_{m<=M} m^-p = M^(1-p) / (1-p) + zeta(p) + ..., and zeta(p) < 0 for 0 < p < 1 flattens
    the average (p = 0.75 over M in [10, 1000]: -0.65)."""
    grid = m_grid(lo, hi)
    return loglog_slope(grid, running_mean(np.arange(1, hi + 1, dtype=np.float64) ** -exponent)[grid - 1])


def verdict(slope: Interval, predicted: float) -> str:
    """``matches`` when the interval comes within TOLERANCE of the prediction, ``faster`` when
    it lies wholly below it (the O(.) bound holds and is not tight), ``slower`` when wholly above
    (the bound fails over the measured range)."""
    if slope.lo > predicted + TOLERANCE:
        return "slower"
    if slope.hi < predicted - TOLERANCE:
        return "faster"
    return "matches"


def nonnegative_fit(columns: Sequence[np.ndarray], y: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Constants c >= 0 minimising the relative error sum ((X c - y) / y)^2, by trying every
    subset of the columns (there are at most four); the constants and the median and largest
    relative error of the fit."""
    X = np.stack(columns, axis=1) / y[:, None]
    ones = np.ones_like(y)
    best: tuple[float, np.ndarray] | None = None
    k = X.shape[1]
    for size in range(1, k + 1):
        for subset in itertools.combinations(range(k), size):
            coef, *_ = np.linalg.lstsq(X[:, subset], ones, rcond=None)
            if np.any(coef < 0):
                continue
            full = np.zeros(k)
            full[list(subset)] = coef
            res = float(np.sum((X @ full - ones) ** 2))
            if best is None or res < best[0]:
                best = (res, full)
    assert best is not None  # a single column always has a nonnegative fit of positive data
    rel = np.abs(X @ best[1] - ones)
    return best[1], float(np.median(rel)), float(np.max(rel))


# --- the quantities of one cell ------------------------------------------------------------------


def gap(record: Mapping[str, Any]) -> np.ndarray:
    """(27)'s summand per round."""
    return np.asarray(record["series"]["gap"], dtype=np.float64)


def grad_sq(record: Mapping[str, Any]) -> np.ndarray:
    """(28)'s summand per round, ||grad L(theta_bar)||^2."""
    return np.square(np.asarray(record["series"]["grad_norm"], dtype=np.float64))


def a27(record: Mapping[str, Any]) -> np.ndarray:
    return running_mean(gap(record))


def a28(record: Mapping[str, Any]) -> np.ndarray:
    return running_mean(grad_sq(record))


def normalised_return(record: Mapping[str, Any], m: int) -> float:
    """The true return of the aggregated policy after round m, 0 = random, 1 = the best
    client's expert."""
    rand, best = record["random_return"], record["best_expert_return"]
    return (record["series"]["true_return"][m - 1] - rand) / (best - rand)


def draws(records: Records, **fixed: Any) -> list[Mapping[str, Any]]:
    """The records of one setting (every field of Cell but ``draw`` given) over its data draws
    (not the bundled shards' cell of the same setting)."""
    return [r for c, r in sorted(records.items())
            if c.draw != BUNDLED and all(getattr(c, k) == v for k, v in fixed.items())]


# --- the experiments ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RateRow:
    clients: int
    mode: str
    sigma: float
    slope27: Interval
    slope28: Interval
    last27: Interval
    """Slopes of the per-round quantities (the last iterate), beside the round averages."""
    last28: Interval
    end27: Interval
    end28: Interval
    """A27 and A28 at the largest M (mean, smallest and largest draw)."""
    predicted: float
    """The theorem's rate M^-sigma of (27) and (28) through the fit window
    (:func:`window_slope`)."""
    predicted28_decaying: float
    """(28) with the decaying step kept in eq. (66)'s second term, M^-min(sigma, 1-sigma),
    through the fit window."""


def slopes(records: Sequence[Mapping[str, Any]], series: Callable[[Mapping[str, Any]], np.ndarray],
           lo: int, hi: int) -> Interval:
    grid = m_grid(lo, hi)
    return interval([loglog_slope(grid, series(r)[grid - 1]) for r in records])


def rate_rows(records: Records, plan: Plan, env: str | None = None, rounds: int | None = None,
              clients: Sequence[int] | None = None, sigmas: Sequence[float] | None = None,
              gamma: float | None = None) -> list[RateRow]:
    """Slopes in M over [fit_from, rounds] at T = rate_t, per client count, mode and sigma."""
    env = env or plan.env
    hi = rounds or plan.rate_rounds
    rows = []
    for n in clients or plan.clients:
        for mode in ("dual", "centralized"):
            for s in sigmas or plan.sigmas:
                rs = draws(records, env=env, clients=n, mode=mode, sigma=s,
                           local_steps=plan.rate_t, gamma=gamma or plan.gamma)
                rs = [r for r in rs if r["rounds"] >= hi]
                if not rs:
                    continue
                rows.append(RateRow(
                    n, mode, s,
                    slopes(rs, a27, plan.fit_from, hi), slopes(rs, a28, plan.fit_from, hi),
                    slopes(rs, gap, plan.fit_from, hi), slopes(rs, grad_sq, plan.fit_from, hi),
                    spread([a27(r)[hi - 1] for r in rs]), spread([a28(r)[hi - 1] for r in rs]),
                    window_slope(s, plan.fit_from, hi),
                    window_slope(min(s, 1 - s), plan.fit_from, hi)))
    return rows


@dataclass(frozen=True)
class SweepPoint:
    """One T of a T sweep at fixed M (``rounds``) or fixed M * T: the round averages, and the
    return and squared gradient norm of the model after the last round (each its mean over
    draws with the smallest and largest draw)."""

    t: int
    m: int
    a27: Interval
    a28: Interval
    ret: Interval
    grad_sq: Interval


def sweep(records: Records, plan: Plan, sigma: float, gamma: float, fixed: str) -> list[SweepPoint]:
    """T sweep at ``fixed`` = "budget" (M = budget / T) or "rounds" (M = fixed_rounds)."""
    points = []
    for t in plan.ts:
        m = plan.budget // t if fixed == "budget" else plan.fixed_rounds
        rs = draws(records, env=plan.env, clients=plan.clients[0], mode="dual", sigma=sigma,
                   local_steps=t, gamma=gamma)
        points.append(SweepPoint(
            t, m, spread([a27(r)[m - 1] for r in rs]), spread([a28(r)[m - 1] for r in rs]),
            spread([normalised_return(r, m) for r in rs]),
            spread([r["series"]["grad_norm"][m - 1] ** 2 for r in rs])))
    return points


def bound27(sigma: float, gamma: float) -> list[Callable[[np.ndarray, np.ndarray], np.ndarray]]:
    """The terms of (27)'s bound, as functions of (M, T): M^-1 gamma^(T-1), M^-sigma T^(1-sigma)."""
    return [lambda m, t: gamma ** (t - 1) / m, lambda m, t: m**-sigma * t ** (1 - sigma)]


def bound28(sigma: float, decaying: bool = False) -> list[Callable[[np.ndarray, np.ndarray], np.ndarray]]:
    """The terms of (28)'s bound: M^-1, M^-sigma T^-sigma, M^(-1-sigma) T^(1-sigma); with
    ``decaying``, also M^-(1-sigma) T^-(1-sigma), what eq. (66)'s second term becomes when the
    step decays (dividing by alpha_M (T - 1) M)."""
    terms: list[Callable[[np.ndarray, np.ndarray], np.ndarray]] = [
        lambda m, t: 1.0 / m + 0 * t, lambda m, t: (m * t) ** -sigma,
        lambda m, t: m ** (-1 - sigma) * t ** (1 - sigma)]
    if decaying:
        terms.append(lambda m, t: (m * t) ** -(1 - sigma))
    return terms


@dataclass(frozen=True)
class BoundFit:
    """The bound's constants fitted to the measured round averages (mean over draws) at every
    (M, T) of a sweep setting, and how well the bound's shape describes them."""

    quantity: str
    terms: tuple[str, ...]
    constants: tuple[float, ...]
    median_error: float
    max_error: float
    points: int

    def predict(self, funcs: Sequence[Callable[[np.ndarray, np.ndarray], np.ndarray]],
                m: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.sum([c * f(m, t) for c, f in zip(self.constants, funcs, strict=True)], axis=0)


TERMS27 = ("M^-1 γ^(T-1)", "M^-σ T^(1-σ)")
TERMS28 = ("M^-1", "M^-σ T^-σ", "M^(-1-σ) T^(1-σ)")
TERMS28_DECAYING = (*TERMS28, "M^-(1-σ) T^-(1-σ)")


def fit_points(records: Records, plan: Plan, sigma: float, gamma: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(M, T, mean A27, mean A28) at every T of the sweep, M on a log grid from 1 to the cell's
    rounds (and the budget's M = budget / T)."""
    ms, ts, y27, y28 = [], [], [], []
    for t in plan.ts:
        rs = draws(records, env=plan.env, clients=plan.clients[0], mode="dual", sigma=sigma,
                   local_steps=t, gamma=gamma)
        rounds = min(r["rounds"] for r in rs)
        grid = np.union1d(m_grid(1, rounds, 15), [plan.budget // t, plan.fixed_rounds])
        grid = grid[grid <= rounds]
        mean27 = np.mean([a27(r)[: rounds] for r in rs], axis=0)
        mean28 = np.mean([a28(r)[: rounds] for r in rs], axis=0)
        ms += list(grid)
        ts += [t] * len(grid)
        y27 += list(mean27[grid - 1])
        y28 += list(mean28[grid - 1])
    return (np.asarray(ms, float), np.asarray(ts, float), np.asarray(y27), np.asarray(y28))


def bound_fits(records: Records, plan: Plan, sigma: float, gamma: float) -> dict[str, BoundFit]:
    m, t, y27, y28 = fit_points(records, plan, sigma, gamma)
    fits = {}
    for name, terms, funcs, y in (
            ("27", TERMS27, bound27(sigma, gamma), y27),
            ("28", TERMS28, bound28(sigma), y28),
            ("28d", TERMS28_DECAYING, bound28(sigma, decaying=True), y28)):
        coef, med, worst = nonnegative_fit([f(m, t) for f in funcs], y)
        fits[name] = BoundFit(name, terms, tuple(float(c) for c in coef), med, worst, len(y))
    return fits


Term = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""One term of a bound, as a function of (M, T)."""


def bound_funcs(name: str, sigma: float, gamma: float) -> list[Term]:
    return {"27": bound27(sigma, gamma), "28": bound28(sigma),
            "28d": bound28(sigma, decaying=True)}[name]


RETURN_TIE = 0.005
"""Normalised returns this close to the best count as equally good."""
MAGNITUDE_TIE = 0.02
"""Magnitudes (round averages, squared gradient norms) within this fraction of the best count
as equally good."""


def best_ts(points: Sequence[SweepPoint], key: Callable[[SweepPoint], float], highest: bool
            ) -> tuple[int, ...]:
    """The T whose value is the best or ties with it (returns: within RETURN_TIE; magnitudes,
    lowest best: within MAGNITUDE_TIE of it)."""
    values = np.array([key(p) for p in points])
    keep = (values >= values.max() - RETURN_TIE if highest
            else values <= values.min() * (1 + MAGNITUDE_TIE))
    return tuple(p.t for p, k in zip(points, keep, strict=True) if k)


@dataclass(frozen=True)
class SweetSpot:
    sigma: float
    gamma: float
    fixed: str
    best_return: tuple[int, ...]
    best_grad: tuple[int, ...]
    best_a27: tuple[int, ...]
    best_a28: tuple[int, ...]
    predicted27: float | None
    """The T in [1, max T] minimising the fitted (27) bound at that M (fixed rounds only)."""
    predicted28: float | None
    """The same for the fitted (28) bound with the decaying-step term."""


def sweet_spots(records: Records, plan: Plan,
                fits: Mapping[tuple[float, float], Mapping[str, BoundFit]]) -> list[SweetSpot]:
    out = []
    for sigma, gamma in sweep_settings(plan):
        for fixed in ("rounds", "budget"):
            pts = sweep(records, plan, sigma, gamma, fixed)
            predicted: dict[str, float | None] = {"27": None, "28d": None}
            if fixed == "rounds" and (sigma, gamma) in fits:
                grid = np.linspace(1, max(plan.ts), 2000)
                m = np.full_like(grid, plan.fixed_rounds)
                for name in predicted:
                    values = fits[(sigma, gamma)][name].predict(bound_funcs(name, sigma, gamma), m, grid)
                    predicted[name] = float(grid[int(np.argmin(values))])
            out.append(SweetSpot(
                sigma, gamma, fixed, best_ts(pts, lambda p: p.ret.mean, True),
                best_ts(pts, lambda p: p.grad_sq.mean, False),
                best_ts(pts, lambda p: p.a27.mean, False), best_ts(pts, lambda p: p.a28.mean, False),
                predicted["27"], predicted["28d"]))
    return out


@dataclass(frozen=True)
class BenchRow:
    env: str
    sigma: float
    rounds: int
    ret: float
    grad_norm: float


def bench_rows(records: Records, plan: Plan) -> list[BenchRow]:
    rows = []
    for cell, rounds in sorted(bench_cells(plan).items()):
        r = records[cell]
        rows.append(BenchRow(cell.env, cell.sigma, rounds, normalised_return(r, rounds),
                             r["series"]["grad_norm"][rounds - 1]))
    return rows


@dataclass(frozen=True)
class FloorRow:
    """Whether ||grad L|| goes to 0 or to a floor: its value at a few rounds and the slope of
    ||grad L||^2 over the last half of the run, beside the round average's slope."""

    env: str
    mode: str
    norms: tuple[tuple[int, Interval], ...]
    slope_a28: Interval
    last_half: Interval


def floor_rows(records: Records, plan: Plan) -> list[FloorRow]:
    """FrozenLake8x8 beside the gridworld at sigma = 0.5, T = rate_t, 3 clients, over the
    FrozenLake run's rounds."""
    if not plan.frozen_rounds:
        return []
    m = plan.frozen_rounds
    at = sorted({1, 10, m // 4, m // 2, m})
    rows = []
    for env, gamma in ((plan.env, plan.gamma), (FROZEN_LAKE, 0.99)):
        for mode in ("dual", "centralized"):
            rs = draws(records, env=env, clients=3, mode=mode, sigma=0.5, local_steps=plan.rate_t,
                       gamma=gamma)[: plan.frozen_draws]
            half = np.arange(m // 2, m + 1)
            rows.append(FloorRow(
                env, mode, tuple((k, spread([r["series"]["grad_norm"][k - 1] for r in rs])) for k in at),
                slopes(rs, a28, plan.fit_from, m),
                interval([loglog_slope(half, grad_sq(r)[half - 1]) for r in rs])))
    return rows
