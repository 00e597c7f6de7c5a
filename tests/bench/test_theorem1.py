"""``fml bench theorem1``: the quantities it measures are exactly Theorem 1's (recomputed here a
second way, by hand, on the 3x3 gridworld), the rate in M is negative at sigma = 0.5, and the
command writes its report from resumable cells."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fmlirl.bench.theorem1.analysis import (
    Interval,
    a27,
    a28,
    interval,
    loglog_slope,
    m_grid,
    nonnegative_fit,
    running_mean,
    slopes,
    t_quantile,
    verdict,
)
from fmlirl.bench.theorem1.cells import demonstrations, run_cell
from fmlirl.bench.theorem1.cli import LAST_RUN, main
from fmlirl.bench.theorem1.plan import QUICK, Cell, all_cells, horizon
from fmlirl.common.shards import Shard
from fmlirl.irl.config import FiniteConfig
from fmlirl.irl.mdp import TINY_GRIDWORLD_ID, make_mdp

TINY = TINY_GRIDWORLD_ID


# --- Algorithm 1 and Theorem 1's quantities, by hand ----------------------------------------------
# Plain loops and fixed-point iterations; nothing from fmlirl.irl.soft or the learner.


def log_softmax(q: np.ndarray) -> np.ndarray:
    out = np.empty_like(q)
    for s in range(q.shape[0]):
        m = max(q[s])
        z = sum(np.exp(v - m) for v in q[s])
        out[s] = [v - m - np.log(z) for v in q[s]]
    return out


def soft_q_of(P: np.ndarray, r: np.ndarray, pi: np.ndarray, gamma: float) -> np.ndarray:
    """Q of pi under r by iterating Q <- r + gamma P V_pi(Q), V_pi = sum_a pi (Q - log pi)."""
    logpi = np.log(pi)
    q = np.zeros_like(r)
    for _ in range(3000):
        v = (pi * (q - logpi)).sum(axis=1)
        new = r + gamma * P @ v
        if np.max(np.abs(new - q)) < 1e-14:
            return new
        q = new
    raise AssertionError("policy evaluation by iteration did not converge")


def soft_optimal(P: np.ndarray, r: np.ndarray, gamma: float) -> np.ndarray:
    """Soft value iteration, Q <- r + gamma P log sum_a exp Q."""
    q = np.zeros_like(r)
    for _ in range(5000):
        m = q.max(axis=1)
        v = m + np.log(np.exp(q - m[:, None]).sum(axis=1))
        new = r + gamma * P @ v
        if np.max(np.abs(new - q)) < 1e-13:
            return new
        q = new
    raise AssertionError("soft value iteration did not converge")


def occupancy_features(P: np.ndarray, eta: np.ndarray, pi: np.ndarray, phi: np.ndarray,
                       gamma: float, horizon: int) -> np.ndarray:
    """sum_{t<H} gamma^t E[phi(s_t, a_t)] by pushing the state distribution one step at a time."""
    S, A, _ = P.shape
    mu = eta.copy()
    total = np.zeros(phi.shape[2])
    for t in range(horizon):
        nxt = np.zeros(S)
        for s in range(S):
            for a in range(A):
                w = mu[s] * pi[s, a]
                total += gamma**t * w * phi[s, a]
                nxt += w * P[s, a]
        mu = nxt
    return total


def expert_term(shard: Shard, phi: np.ndarray, gamma: float) -> np.ndarray:
    total = np.zeros(phi.shape[2])
    for states, actions, length in zip(shard.observations, shard.actions, shard.lengths,
                                       strict=True):
        for t in range(int(length)):
            total += gamma**t * phi[states[t], actions[t]]
    return total / len(shard.lengths)


def by_hand(shards: list[Shard], gamma: float, sigma: float, T: int, M: int
            ) -> dict[str, list[float]]:
    """Algorithm 1 with N clients, exact gradients, dual aggregation; per round the summands of
    (27) and (28)."""
    mdp = make_mdp(TINY)
    P, eta, phi = mdp.P, mdp.eta, mdp.features.astype(np.float64)
    H = shards[0].observations.shape[1]
    alpha0 = FiniteConfig().step_size
    experts = [expert_term(s, phi, gamma) for s in shards]
    N = len(shards)
    thetas = [np.zeros(phi.shape[2]) for _ in range(N)]
    qs = [np.zeros(P.shape[:2]) for _ in range(N)]
    gap, grad_norm = [], []
    for m in range(M):
        for i in range(N):
            for k in range(T):
                r = phi @ thetas[i]
                q = soft_q_of(P, r, np.exp(log_softmax(qs[i])), gamma)  # (7)-(8)
                pi = np.exp(log_softmax(q))  # (9)
                g = experts[i] - occupancy_features(P, eta, pi, phi, gamma, H)  # (10)
                thetas[i] = thetas[i] + alpha0 * (1 - gamma) / (m * T + k + 1) ** sigma * g
                qs[i] = q
        local = [log_softmax(soft_optimal(P, phi @ th, gamma)) for th in thetas]
        theta_bar, q_bar = sum(thetas) / N, sum(qs) / N  # (13), (15)
        thetas, qs = [theta_bar.copy() for _ in range(N)], [q_bar.copy() for _ in range(N)]
        log_pi_bar = log_softmax(q_bar)  # (14)
        gap.append(float(np.mean([np.max(np.abs(log_pi_bar - lo)) for lo in local])))
        pi_theta = np.exp(log_softmax(soft_optimal(P, phi @ theta_bar, gamma)))
        grad = sum(experts) / N - occupancy_features(P, eta, pi_theta, phi, gamma, H)
        grad_norm.append(float(np.sqrt(grad @ grad)))
    return {"gap": gap, "grad_norm": grad_norm}


def test_measured_quantities_are_theorem_1s_computed_by_hand() -> None:
    cell = Cell(TINY, 3, "dual", 0.5, 3, 0.9, 0)
    record = run_cell(cell, 6, trajectories=2)
    hand = by_hand(demonstrations(cell, 2), 0.9, 0.5, 3, 6)
    for name in ("gap", "grad_norm"):
        np.testing.assert_allclose(record["series"][name], hand[name], rtol=1e-7, atol=1e-9,
                                   err_msg=name)
    # the averages of (27) and (28)
    np.testing.assert_allclose(a27(record), np.cumsum(hand["gap"]) / np.arange(1, 7), rtol=1e-7)
    np.testing.assert_allclose(a28(record), np.cumsum(np.square(hand["grad_norm"]))
                               / np.arange(1, 7), rtol=1e-7)
    assert record["series"]["gap"][0] > 0 and record["series"]["grad_norm"][0] > 0


def test_without_aggregation_the_local_gap_is_each_learners_own_lag() -> None:
    """Centralized (no aggregation): pi_bar is the learner's own policy and theta^i its own
    reward, so (27)'s summand is its own log-policy distance."""
    record = run_cell(Cell(TINY, 3, "centralized", 0.5, 3, 0.9, 1), 5, trajectories=2)
    np.testing.assert_allclose(record["series"]["gap"], record["series"]["lag"], rtol=1e-12)
    assert record["series"]["gap"] == record["series"]["gap_max"]


def test_a_run_of_m_rounds_is_the_first_m_rounds_of_a_longer_one() -> None:
    cell = Cell(TINY, 3, "dual", 0.75, 2, 0.9, 2)
    short, long = run_cell(cell, 8, 2), run_cell(cell, 16, 2)
    for name, values in short["series"].items():
        assert values == long["series"][name][:8], name


def test_gradient_norm_falls_with_m_at_sigma_one_half() -> None:
    """The fitted log-log slope in M of A28 (and of A27) is negative in every data draw and in
    its whole 95% interval over three draws, at sigma = 0.5: 3 clients with 5 demonstrations
    each, T = 5, M from 10 to 200 (measured: -0.54, -0.48, -0.42)."""
    records = [run_cell(Cell(TINY, 3, "dual", 0.5, 5, 0.9, d), 200, 5) for d in range(3)]
    grid = m_grid(10, 200)
    assert all(loglog_slope(grid, a28(r)[grid - 1]) < -0.3 for r in records)
    s28, s27 = slopes(records, a28, 10, 200), slopes(records, a27, 10, 200)
    assert s28.hi < 0, s28
    assert s27.hi < 0, s27


# --- the statistics -------------------------------------------------------------------------------


@pytest.mark.parametrize(("df", "expected"), [(1, 12.706), (2, 4.303), (4, 2.776), (30, 2.042)])
def test_t_quantiles(df: int, expected: float) -> None:
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=1e-3)


def test_interval_and_slope() -> None:
    iv = interval([1.0, 2.0, 3.0])
    assert iv.mean == 2.0 and iv.n == 3
    assert iv.hi - iv.mean == pytest.approx(4.303 * 1.0 / np.sqrt(3), rel=1e-3)
    m = m_grid(10, 1000)
    assert m[0] == 10 and m[-1] == 1000 and len(m) == 25
    assert loglog_slope(m, 3.0 * m**-0.37) == pytest.approx(-0.37)
    np.testing.assert_allclose(running_mean([1.0, 3.0, 5.0]), [1.0, 2.0, 3.0])


def test_verdicts() -> None:
    assert verdict(Interval(-0.5, -0.52, -0.47, 5), -0.5) == "matches"
    assert verdict(Interval(-0.9, -0.95, -0.85, 5), -0.5) == "faster"
    assert verdict(Interval(-0.4, -0.42, -0.38, 5), -0.5) == "slower"


def test_nonnegative_fit_recovers_constants() -> None:
    m = np.repeat(np.geomspace(1, 100, 10), 3)
    t = np.tile([1.0, 5.0, 20.0], 10)
    cols = [1 / m, (m * t) ** -0.5, m**-1.5 * t**0.5]
    y = 2 * cols[0] + 3 * cols[2]
    coef, median, worst = nonnegative_fit(cols, y)
    assert median <= worst
    np.testing.assert_allclose(coef, [2, 0, 3], atol=1e-9)
    assert worst < 1e-9
    # a negative least-squares coefficient is not allowed: the best non-negative subset instead
    coef, *_ = nonnegative_fit(cols, 2 * cols[0] - 0.1 * cols[1] + 1e-6)
    assert np.all(coef >= 0)


# --- the command ----------------------------------------------------------------------------------


@pytest.mark.multiprocess
def test_command_writes_the_report_and_resumes(tmp_path: Path) -> None:
    cells_dir, docs = tmp_path / "cells", tmp_path / "docs"
    args = ["--plan", "quick", "--cells-dir", str(cells_dir), "--docs", str(docs), "--quiet"]
    assert main([*args, "--jobs", "2"]) == 0
    files = sorted(f for f in cells_dir.glob("*.json") if f.name != LAST_RUN)
    assert len(files) == len(all_cells(QUICK))
    last = json.loads((cells_dir / LAST_RUN).read_text())
    assert last["cells_run"] == len(files) and last["jobs"] == 2 and last["wall_seconds"] > 0
    page = (docs / "theorem1-quick.md").read_text()
    for section in ("## Rates in M", "## T at a fixed budget", "## The bound's constants",
                    "## The sweet spot in T"):
        assert section in page
    for png in ("rate", "T", "sweet-spot"):
        assert (docs / f"theorem1-quick-{png}.png").stat().st_size > 10_000
    record: dict[str, Any] = json.loads(files[0].read_text())
    assert record["spec"]["horizon"] == horizon(0.9) and len(record["commit"]) == 40
    # a rerun keeps every cell; --report-only rewrites the page from them
    mtimes = {f: f.stat().st_mtime_ns for f in [*files, cells_dir / LAST_RUN]}
    assert main([*args, "--jobs", "1"]) == 0
    assert main([*args, "--report-only"]) == 0
    assert {f: f.stat().st_mtime_ns for f in mtimes} == mtimes
    assert "the last run that ran cells, `fml bench theorem1 --plan quick" in (
        docs / "theorem1-quick.md").read_text()
    # a cell that was cut short is run again
    files[0].write_text(json.dumps({**record, "rounds": 1}))
    assert main([*args, "--jobs", "1"]) == 0
    assert json.loads(files[0].read_text())["rounds"] == record["rounds"]


def test_report_only_names_a_missing_cell(tmp_path: Path) -> None:
    from fmlirl.common.config import ConfigError

    with pytest.raises(ConfigError, match="not stored"):
        main(["--plan", "quick", "--cells-dir", str(tmp_path), "--docs", str(tmp_path),
              "--report-only", "--quiet"])
