"""Differential privacy of the demonstrations (irl/dp.py): the accountant against dp-accounting
and the analytic Gaussian mechanism, calibration and its refusals, the release's clipping and
noise, that the learners read their demonstrations only through the release, and the ledger of a
run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.irl.config import RunSettings
from fmlirl.irl.dp import DPConfig, calibrate, noise_generator, release, spent
from fmlirl.irl.factory import make_learner, space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID

PENDULUM = "Pendulum-v1"
TINY = {"irl": {"env_steps": 150, "agent_trajectories": 2, "eval_episodes": 1},
        "sac": {"hidden": (16, 16), "start_steps": 100, "batch_size": 32}}


def gaussian_delta(eps: float, mu: float) -> float:
    """delta(eps) of the Gaussian mechanism with mu = sensitivity / std (Balle & Wang 2018)."""
    phi = lambda x: 0.5 * math.erfc(-x / math.sqrt(2))  # noqa: E731
    return phi(-eps / mu + mu / 2) - math.exp(eps) * phi(-eps / mu - mu / 2)


def test_the_accountant_is_dp_accountings_and_the_gaussian_mechanisms() -> None:
    """Replace-one neighbours (irl/dp.py): PLD is dp-accounting's PLD for REPLACE_ONE; RDP is
    exactly the sensitivity-2C Gaussian without sampling, and with sampling the group-privacy
    bound, never below PLD's (its tighter estimate of the same mechanism)."""
    import dp_accounting
    from dp_accounting import pld, rdp

    for sigma, q, steps in ((1.1, 0.05, 500), (4.0, 0.3, 80), (20.0, 1.0, 200)):
        dp = DPConfig(noise_multiplier=sigma, sample_rate=q)
        step = dp_accounting.GaussianDpEvent(sigma)
        if q < 1:
            step = dp_accounting.PoissonSampledDpEvent(q, step)
        acc = pld.PLDAccountant(dp_accounting.NeighboringRelation.REPLACE_ONE)
        acc.compose(dp_accounting.SelfComposedDpEvent(step, steps))
        eps_pld = spent(dp, steps, 1e-5, "pld")
        assert eps_pld == pytest.approx(acc.get_epsilon(1e-5), rel=1e-9)
        assert spent(dp, steps, 1e-5, "rdp") >= eps_pld
        if q == 1:
            half = rdp.RdpAccountant()
            half.compose(dp_accounting.SelfComposedDpEvent(
                dp_accounting.GaussianDpEvent(sigma / 2), steps))
            assert spent(dp, steps, 1e-5, "rdp") == pytest.approx(half.get_epsilon(1e-5), rel=1e-9)
    # Without sampling, T Gaussian steps of noise sigma are one Gaussian mechanism, and a
    # replacement moves it by 2C: mu = 2 sqrt(T) / sigma; PLD's epsilon is that mechanism's exact
    # one (to its discretisation).
    sigma, steps, delta = 20.0, 200, 1e-5
    eps_pld = spent(DPConfig(noise_multiplier=sigma), steps, delta, "pld")
    mu = 2 * math.sqrt(steps) / sigma
    assert gaussian_delta(eps_pld, mu) == pytest.approx(delta, rel=0.05)
    assert spent(DPConfig(noise_multiplier=sigma), 0, delta) == 0.0
    assert spent(DPConfig(), 10, delta) == math.inf


def test_calibration_meets_the_target_and_refuses_what_cannot_be_met() -> None:
    for eps, q, steps in ((1.0, 0.1, 200), (3.0, 1.0, 200), (10.0, 0.02, 1000)):
        sigma = calibrate(eps, 1e-5, q, steps)
        dp = DPConfig(noise_multiplier=sigma, sample_rate=q)
        assert spent(dp, steps, 1e-5) <= eps
        assert spent(DPConfig(noise_multiplier=sigma * 0.99, sample_rate=q), steps, 1e-5) > eps
    s = RunSettings.model_validate({"privacy": {"dp_epsilon": 3.0}})
    assert s.dp.enabled and spent(s.dp, s.rounds * s.local_steps, 1e-5) <= 3.0
    with pytest.raises(ValidationError, match=r"needs a noise multiplier|no noise multiplier"):
        RunSettings.model_validate({"privacy": {"dp_epsilon": 1e-4}, "rounds": 400})
    with pytest.raises(ValidationError, match=r"beyond privacy.dp_epsilon = 1"):
        RunSettings.model_validate({"privacy": {"dp_epsilon": 1.0}, "dp": {"noise_multiplier": 0.5}})
    with pytest.raises(ValidationError, match=r"irl\.method = gail"):
        RunSettings.model_validate({"env": PENDULUM, "privacy": {"dp_epsilon": 3.0},
                                    "irl": {"method": "gail"}})


def test_release_clips_each_unit_and_adds_the_calibrated_noise() -> None:
    dp = DPConfig(noise_multiplier=1e-9, clip=2.0)
    rows = torch.tensor([[300.0, 400.0], [0.3, 0.4], [0.0, 0.0]], dtype=torch.float64)
    out = release(rows, 3, dp, noise_generator())
    # [300, 400] is scaled to norm 2, the others pass: ([1.2, 1.6] + [0.3, 0.4]) / 3
    assert out.numpy() == pytest.approx([0.5, 2.0 / 3.0], abs=1e-6)
    dp = DPConfig(noise_multiplier=3.0, clip=0.5, sample_rate=0.25)
    zeros = torch.zeros((0, 20000), dtype=torch.float64)
    noise = release(zeros, 8, dp, noise_generator())
    assert float(noise.std()) == pytest.approx(3.0 * 0.5 / (0.25 * 8), rel=0.03)
    # Poisson sampling at q: about q of the units, a fresh draw every call
    from fmlirl.irl.dp import poisson_sample

    g = noise_generator()
    sizes = [len(poisson_sample(1000, dp, g)) for _ in range(50)]
    assert np.mean(sizes) == pytest.approx(250, rel=0.05) and len(set(sizes)) > 5


def test_two_generators_draw_different_noise() -> None:
    """The noise is seeded from the OS, not from the run seed the server knows."""
    a = torch.normal(0.0, 1.0, (8,), generator=noise_generator())
    b = torch.normal(0.0, 1.0, (8,), generator=noise_generator())
    assert not torch.equal(a, b)


@pytest.mark.parametrize("unit", ["trajectory", "transition"])
def test_finite_learner_reads_its_demonstrations_only_through_the_release(unit: str) -> None:
    """After construction, the demonstrations a finite learner holds are poisoned (NaN): a
    local step, in both gradient modes, still gives finite groups and metrics once the release
    is the only function that could read them (replaced by zeros here)."""
    shards = [load_shard(bundled_shards(GRIDWORLD_ID)[0], space_spec(GRIDWORLD_ID))]
    for gradient in ("exact", "sampled"):
        s = RunSettings.model_validate({"env": GRIDWORLD_ID, "finite": {"gradient": gradient},
                                        "dp": {"noise_multiplier": 1.0, "unit": unit}})
        lr = make_learner(GRIDWORLD_ID, shards, s.learner(), 0)
        terms = lr.dp_units.numpy()  # type: ignore[attr-defined]
        if unit == "transition":  # the transitions' terms sum to each trajectory's h(tau)
            n, H = lr.states.shape  # type: ignore[attr-defined]
            assert np.allclose(terms.reshape(n, H, -1).sum(1), lr.expert_h)  # type: ignore[attr-defined]
        d = terms.shape[1]
        lr.expert_h[:] = np.nan  # type: ignore[attr-defined]
        lr.expert_features[:] = np.nan  # type: ignore[attr-defined]
        lr.dp_units[:] = math.nan  # type: ignore[attr-defined]
        lr.expert_term = lambda d=d: np.zeros(d)  # type: ignore[attr-defined,misc]
        metrics = lr.local_step()
        assert all(math.isfinite(v) for v in metrics.values())
        assert all(torch.isfinite(t).all() for g in lr.get_groups().values() for t in g.values())


@pytest.mark.parametrize("unit", ["trajectory", "transition"])
def test_continuous_learner_reads_its_demonstrations_only_through_the_release(unit: str) -> None:
    """The same for SAC + the reward net: with the demonstrations poisoned after construction
    and the release replaced, a local step (SAC steps, agent trajectories, the reward step) and
    an evaluation stay finite, and the metrics carry no expert reward or reward gap."""
    shards = [load_shard(bundled_shards(PENDULUM)[0], space_spec(PENDULUM))]
    s = RunSettings.model_validate({"env": PENDULUM, **TINY,
                                    "dp": {"noise_multiplier": 1.0, "unit": unit,
                                           "sample_rate": 0.5}})
    lr = make_learner(PENDULUM, shards, s.learner(), 0)
    assert lr.horizon == 200  # type: ignore[attr-defined]  # the env's time limit, not the shard's
    real = lr.expert_gradient()  # type: ignore[attr-defined]
    params = list(lr.reward_net.parameters())  # type: ignore[attr-defined]
    assert [g.shape for g in real] == [p.shape for p in params]
    for t in (lr.expert_obs, lr.expert_act, lr.expert_mask):  # type: ignore[attr-defined]
        t[:] = math.nan
    lr.expert_gradient = lambda: [torch.zeros_like(p) for p in params]  # type: ignore[attr-defined]
    metrics = lr.local_step()
    assert all(math.isfinite(v) for v in metrics.values())
    assert not {"irl/reward_gap", "irl/reward_loss", "irl/reward_expert_step"} & set(metrics)
    assert {"irl/reward_agent_step", "irl/reward_falling_step", "irl/agent_terminated"} <= set(metrics)
    assert all(torch.isfinite(t).all() for g in lr.get_groups().values() for t in g.values())
    assert math.isfinite(lr.evaluate()["eval/true_return"])


def test_simulate_keeps_a_ledger_within_its_target(tmp_path: Path) -> None:
    """``fml simulate --privacy.dp-epsilon 3 --privacy.dp-delta 1e-5`` on the gridworld: every
    row has the epsilon spent so far, growing, and the summary ends at most at the target."""
    from fmlirl.cli.main import main

    out = tmp_path / "run"
    assert main(["simulate", "--env", GRIDWORLD_ID, "--rounds", "6", "--local-steps", "2",
                 "--privacy.dp-epsilon", "3", "--privacy.dp-delta", "1e-5", "--out",
                 str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert 0 < summary["privacy_epsilon"] <= 3.0 and summary["privacy_delta"] == 1e-5
    assert summary["privacy_steps"] == 12 and summary["privacy_unit"] == "trajectory"
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    eps = [r["privacy_epsilon"] for r in rows]
    assert eps == sorted(eps) and eps[-1] == summary["privacy_epsilon"] and eps[0] < eps[-1]
    assert not any(k.startswith("fed/") for r in rows for k in r)  # no clear-text diagnostics
