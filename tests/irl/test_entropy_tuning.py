"""SAC's automatic entropy tuning (`SACConfig.target_entropy`): the temperature's step is Adam
on log alpha with the loss -log_alpha (logp + target); the fast, reference and batched updates
use the tuned temperature; and without a target alpha never moves."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from fmlirl.irl.sac import SAC, ReplayBuffer, SACConfig, TemperatureTuner
from fmlirl.irl.sac_batched import BatchedSAC


def _buffer(obs_dim: int, act_dim: int, seed: int) -> ReplayBuffer:
    buf, rng = ReplayBuffer(obs_dim, act_dim, 2000), np.random.default_rng(seed)
    for _ in range(500):
        buf.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), rng.normal(),
                rng.normal(size=obs_dim), bool(rng.random() < 0.05))
    return buf


def test_the_tuner_is_adam_on_log_alpha_with_sacs_temperature_loss() -> None:
    tuner = TemperatureTuner(0.2, target_entropy=-3.0, lr=3e-3)
    log_alpha = torch.tensor(math.log(0.2), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([log_alpha], lr=3e-3, betas=TemperatureTuner.BETAS, eps=TemperatureTuner.EPS)
    gen = torch.Generator().manual_seed(0)
    for _ in range(50):
        logp = torch.randn(100, generator=gen, dtype=torch.float64) - 1.0
        opt.zero_grad()
        (-log_alpha * (logp.mean() + tuner.target_entropy)).backward()
        opt.step()
        tuner.step(logp)
    assert tuner.log_alpha == pytest.approx(log_alpha.item(), rel=0, abs=1e-12)


def test_alpha_falls_while_the_policy_is_broader_than_the_target_and_rises_below_it() -> None:
    broad, narrow = TemperatureTuner(0.2, -3.0, 1e-2), TemperatureTuner(0.2, 5.0, 1e-2)
    logp = torch.full((10,), -1.0)  # entropy 1 nat
    for _ in range(20):
        broad.step(logp)
        narrow.step(logp)
    assert broad.alpha < 0.2 < narrow.alpha


def test_fixed_alpha_never_moves_and_auto_means_minus_the_action_dimension() -> None:
    fixed = SAC(5, 2, -np.ones(2), np.ones(2), SACConfig(hidden=(16, 16), batch_size=32), 0)
    tuned = SAC(5, 2, -np.ones(2), np.ones(2),
                SACConfig(hidden=(16, 16), batch_size=32, target_entropy="auto"), 0)
    assert fixed.tuner is None
    assert tuned.tuner is not None and tuned.tuner.target_entropy == -2.0
    buf = _buffer(5, 2, 0)
    for _ in range(20):
        fixed.update(buf.sample(32, fixed.generator))
        tuned.update(buf.sample(32, tuned.generator))
    assert fixed.alpha == 0.2 and "sac/alpha" not in fixed.metrics()
    assert tuned.alpha != 0.2 and tuned.metrics()["sac/alpha"] == tuned.alpha
    # the first updates are the same (alpha starts at 0.2), so the networks differ only after
    assert not torch.equal(fixed.actor_flat.data, tuned.actor_flat.data)


def test_tuning_needs_a_positive_starting_alpha() -> None:
    with pytest.raises(ValidationError, match="alpha > 0"):
        SACConfig(alpha=0.0, target_entropy=-1.0)


def test_the_fast_and_reference_updates_tune_alike() -> None:
    cfg = SACConfig(hidden=(32, 32), batch_size=64, target_entropy=-1.0, alpha_lr=1e-2)
    fast = SAC(6, 2, -np.ones(2), np.ones(2), cfg, 3)
    ref = SAC(6, 2, -np.ones(2), np.ones(2), cfg.model_copy(update={"impl": "reference"}), 3)
    buf = _buffer(6, 2, 1)
    for _ in range(40):
        fast.update(buf.sample(64, fast.generator))
        ref.update(buf.sample(64, ref.generator))
    assert fast.alpha == pytest.approx(ref.alpha, rel=1e-5)
    torch.testing.assert_close(fast.actor_flat.data, ref.actor_flat.data, rtol=1e-4, atol=1e-5)


def test_a_batch_of_tuned_agents_is_each_agents_own_update_bit_for_bit() -> None:
    cfg = SACConfig(hidden=(16, 16), batch_size=32, target_entropy="auto")
    batched = [SAC(4, 2, -np.ones(2), np.ones(2), cfg, s) for s in range(3)]
    alone = [copy.deepcopy(a) for a in batched]
    buffers = [_buffer(4, 2, s) for s in range(3)]
    engine = BatchedSAC()
    for _ in range(15):
        rows = torch.stack([b.sample_rows(32, a.generator) for b, a in zip(buffers, batched, strict=True)])
        noise = torch.stack([torch.randn((2, 32, 2), generator=a.generator) for a in batched])
        engine.update(batched, buffers[0].split(rows), noise)
        for b, a in zip(buffers, alone, strict=True):
            a.update(b.sample(32, a.generator))
    for x, y in zip(batched, alone, strict=True):
        assert x.alpha == y.alpha != 0.2
        assert torch.equal(x.actor_flat.data, y.actor_flat.data)
        assert torch.equal(x.critic_flat.data, y.critic_flat.data)
