"""The Section V baselines (GAIL, f-IRL, BC): their losses by hand, dispatch and config, ML-IRL
unchanged, and short runs on Pendulum-v1 with the bundled shards."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from pydantic import ValidationError

from fmlirl.common.aggregation import AggregateMode, aggregate, groups_for_mode
from fmlirl.common.shards import Shard, bundled_shards, load_shard
from fmlirl.irl.baselines import (
    BCLearner,
    Discriminator,
    Divergence,
    FIRLLearner,
    GAILLearner,
    discriminator_loss,
    firl_h,
    firl_surrogate,
    tanh_gaussian_log_prob,
)
from fmlirl.irl.config import ContinuousConfig, LearnerConfig, RunSettings
from fmlirl.irl.continuous import ContinuousLearner
from fmlirl.irl.factory import make_learner
from fmlirl.irl.federation import build_learners, run_round, simulate
from fmlirl.irl.sac import Actor, SACConfig

ENV = "Pendulum-v1"
TINY_IRL = {"env_steps": 120, "agent_trajectories": 2, "eval_episodes": 1, "horizon": 50}
TINY_SAC = SACConfig(hidden=(16, 16), batch_size=32, start_steps=60)


def tiny(method: str, **irl: object) -> LearnerConfig:
    return LearnerConfig(irl=ContinuousConfig.model_validate({**TINY_IRL, "method": method, **irl}),
                         sac=TINY_SAC)


@pytest.fixture(scope="module")
def expert() -> Shard:
    return load_shard(bundled_shards(ENV)[0])  # 0_expert.npz: 5 trajectories of 200 steps, return -143


# -- losses, by hand -----------------------------------------------------------------------------
def _set(layer: torch.nn.Linear, w: float, b: float) -> None:
    with torch.no_grad():
        layer.weight.fill_(w)
        layer.bias.fill_(b)


def test_bce_and_gradient_penalty_on_a_tiny_input() -> None:
    disc = Discriminator(1, 1, residual=False, mean=torch.tensor([1.0]), std=torch.tensor([2.0]))
    _set(disc.first, 0.5, 0.1)
    _set(disc.blocks[0], -1.5, 0.2)
    _set(disc.last, 2.0, -0.3)

    def logit(x: float) -> float:  # x already normalised
        return 2.0 * math.tanh(-1.5 * math.tanh(0.5 * x + 0.1) + 0.2) - 0.3

    def dlogit(x: float) -> float:
        h1 = math.tanh(0.5 * x + 0.1)
        h2 = math.tanh(-1.5 * h1 + 0.2)
        return 2.0 * (1 - h2**2) * -1.5 * (1 - h1**2) * 0.5

    # s = 3 and s = -1 normalise to +1 and -1; eps = 0.25 interpolates to -0.5.
    total, bce, penalty, accuracy = discriminator_loss(
        disc, torch.tensor([[3.0]]), torch.tensor([[-1.0]]), torch.tensor([[0.25]]), 4.0)
    softplus = lambda z: math.log1p(math.exp(z))  # noqa: E731
    want_bce = 0.5 * (softplus(-logit(1.0)) + softplus(logit(-1.0)))
    want_gp = (abs(dlogit(-0.5)) - 1) ** 2
    assert bce.item() == pytest.approx(want_bce, rel=1e-6)
    assert penalty.item() == pytest.approx(want_gp, rel=1e-6)
    assert total.item() == pytest.approx(want_bce + 4.0 * want_gp, rel=1e-6)
    # logit(+1) = -0.44 < 0 misclassifies the expert; logit(-1) = 0.66 > 0 the agent.
    assert accuracy.item() == (logit(1.0) > 0) * 0.5 + (logit(-1.0) <= 0) * 0.5 == 0.0
    total.backward()  # the penalty is differentiable in the parameters (double backward)
    assert disc.first.weight.grad is not None and torch.isfinite(disc.first.weight.grad).all()


def test_residual_discriminator_and_clamp() -> None:
    disc = Discriminator(1, 1, residual=True)
    _set(disc.first, 2.0, 0.0)
    _set(disc.blocks[0], 1.0, 0.5)
    _set(disc.blocks[1], -1.0, 0.0)
    _set(disc.last, 3.0, 1.0)
    h = 2.0 * 0.7
    h = h + math.tanh(h + 0.5)
    h = h + math.tanh(-h)
    assert disc(torch.tensor([[0.7]])).item() == pytest.approx(3.0 * h + 1.0, rel=1e-6)
    _set(disc.last, 100.0, 0.0)
    assert disc(torch.tensor([[0.7]])).item() == 10.0  # logits clamped to [-10, 10]


@pytest.mark.parametrize(("div", "f", "df", "const"), [
    ("fkl", lambda u: u * math.log(u), lambda u: math.log(u) + 1, 0.0),
    ("rkl", lambda u: -math.log(u), lambda u: -1 / u, 1.0),
    ("js", lambda u: u * math.log(u) - (1 + u) * math.log((1 + u) / 2),
     lambda u: math.log(u) - math.log((1 + u) / 2), math.log(2.0)),
])
def test_firl_h_is_f_minus_u_fprime_up_to_a_constant(div: Divergence, f: Callable[[float], float],
                                                     df: Callable[[float], float],
                                                     const: float) -> None:
    for u in (0.2, 1.0, 3.0):
        h = f(u) - u * df(u)
        got = firl_h(div, torch.tensor(math.log(u), dtype=torch.float64)).item()
        assert h - got == pytest.approx(const, abs=1e-12)


def test_firl_surrogate_gradient_is_the_covariance() -> None:
    """With r_theta(s) = theta . s, grad of the surrogate = Cov_k(h_k, sum_t s_kt) / T."""
    g = torch.Generator().manual_seed(0)
    K, T, d = 4, 3, 2
    s = torch.randn(K, T, d, generator=g, dtype=torch.float64)
    h = torch.randn(K, generator=g, dtype=torch.float64).requires_grad_(True)
    theta = torch.randn(d, generator=g, dtype=torch.float64).requires_grad_(True)
    loss = firl_surrogate(h, (s @ theta).sum(1), T)
    loss.backward()
    S = s.sum(1).numpy()
    hk = h.detach().numpy()
    manual = ((hk - hk.mean())[:, None] * (S - S.mean(0))).mean(0) / T
    assert theta.grad is not None
    np.testing.assert_allclose(theta.grad.numpy(), manual, rtol=1e-12)
    assert h.grad is None  # h_f is a constant weight, not trained through the reward loss


def test_bc_log_prob_matches_the_actor_and_nll_decreases(expert: Shard) -> None:
    torch.manual_seed(0)
    actor = Actor(3, 2, (16, 16))
    obs, noise = torch.randn(5, 3), torch.randn(5, 2)
    act, logp = actor(obs, noise)
    torch.testing.assert_close(tanh_gaussian_log_prob(actor, obs, act), logp, rtol=1e-5, atol=1e-5)
    bc = BCLearner(ENV, [expert], tiny("bc", bc_steps=20), seed=0)
    before = bc.nll().item()
    bc.local_step()
    assert bc.nll().item() < before - 0.3  # measured: 0.93 -> 0.53 in 20 full-batch Adam steps
    assert bc.env_steps == 0


# -- config and dispatch ---------------------------------------------------------------------------
def test_method_dispatch_and_config_validation(expert: Shard) -> None:
    kinds = {"mlirl": ContinuousLearner, "gail": GAILLearner, "fkl": FIRLLearner,
             "rkl": FIRLLearner, "js": FIRLLearner, "bc": BCLearner}
    for method, cls in kinds.items():
        lr = make_learner(ENV, [expert], tiny(method), seed=0)
        assert type(lr) is cls
    with pytest.raises(ValidationError):
        ContinuousConfig.model_validate({"method": "airl"})
    with pytest.raises(ValueError, match="finite MDP"):
        make_learner("fmlirl/Gridworld-v0", [], tiny("gail"), seed=0)
    # f-IRL's reward is r(s) (the reference) unless reward_input is given; the others keep (s, a).
    assert ContinuousConfig(method="fkl").reward_input == "s"
    assert ContinuousConfig(method="js", reward_input="sa").reward_input == "sa"
    assert ContinuousConfig().reward_input == ContinuousConfig(method="gail").reward_input == "sa"
    firl = make_learner(ENV, [expert], tiny("rkl"), seed=0)
    assert isinstance(firl, FIRLLearner) and firl.reward_net.net[0].in_features == 3


# -- ML-IRL unchanged -------------------------------------------------------------------------------
def test_mlirl_numbers_unchanged(expert: Shard) -> None:
    """Produced by the code BEFORE the baselines were added (/tmp script, same settings):
    ContinuousLearner(ENV, [0_expert.npz], TINY, seed=3, init_seed=1), two local steps; TINY is
    tests/irl/test_continuous.py's. The hooks must leave ML-IRL bit-for-bit as it was (checked
    identical on the development machine; the tolerance only allows for other CPUs' kernels)."""
    cfg = LearnerConfig(irl=ContinuousConfig.model_validate(TINY_IRL), sac=TINY_SAC)
    lr = make_learner(ENV, [expert], cfg, seed=3, init_seed=1)
    assert isinstance(lr, ContinuousLearner)
    for _ in range(2):
        m = lr.local_step()
    want = {"irl/reward_loss": 2.511625289916992, "irl/reward_gap": -2.511625289916992,
            "irl/grad_norm": 47.001060485839844, "irl/agent_length": 50.0,
            "sac/critic_loss": 0.007671433035284281, "sac/actor_loss": -0.3664748966693878,
            "sac/q_mean": 0.23166169226169586, "sac/entropy": 0.7299855947494507}
    diagnostics = {"irl/reward_agent_step", "irl/reward_falling_step", "irl/agent_terminated",
                   "irl/reward_expert_step"}  # added later, computed beside the step
    assert set(m) == set(want) | diagnostics
    assert {k: m[k] for k in want} == pytest.approx(want, rel=1e-6)
    sums = {n: float(sum(v.double().sum() for v in g.values())) for n, g in lr.get_groups().items()}
    assert sums == pytest.approx({"reward": 7.381855493345938, "critic": 1.4042888772091828,
                                  "actor": 2.9091002731584013}, rel=1e-6)
    assert lr.env_steps == 440
    assert lr.evaluate()["eval/true_return"] == pytest.approx(-1365.9723541200035, rel=1e-6)


# -- short runs on Pendulum-v1 ----------------------------------------------------------------------
@pytest.mark.parametrize("method", ["gail", "fkl", "rkl", "js"])
def test_adversarial_and_firl_local_steps(expert: Shard, method: str) -> None:
    lr = make_learner(ENV, [expert], tiny(method, disc_steps=5, disc_batch=64), seed=0)
    assert isinstance(lr, GAILLearner | FIRLLearner)
    ms = [lr.local_step() for _ in range(2)]
    for m in ms:
        assert all(np.isfinite(v) for v in m.values())
        assert {"irl/disc_loss", "irl/disc_accuracy", "irl/reward_gap", "sac/critic_loss"} <= set(m)
        assert 0.0 <= m["irl/disc_accuracy"] <= 1.0
    assert ("irl/reward_loss" in ms[0]) == (method != "gail")
    assert lr.env_steps == 2 * (120 + 2 * 50)  # the ML-IRL budget: SAC steps + agent trajectories
    assert set(lr.get_groups()) == {"reward", "critic", "actor"}


def test_gail_reward_is_its_discriminator(expert: Shard) -> None:
    cfg = tiny("gail", disc_steps=5, disc_batch=64)
    a = make_learner(ENV, [expert], cfg, seed=0)
    b = make_learner(ENV, [expert], cfg, seed=1)
    assert isinstance(a, GAILLearner) and isinstance(b, GAILLearner)
    a.local_step()
    groups = a.get_groups(["reward"])
    assert {"obs_mean", "obs_std", "first.weight"} <= set(groups["reward"])
    torch.testing.assert_close(groups["reward"]["obs_mean"], a.expert_states.mean(0))
    s = a.expert_states[:7]
    with torch.no_grad():
        r = a.policy_reward(s, torch.zeros(7, 1))
        logit = a.discriminator(s)
        # the default: -log(1 - D) >= 0, so surviving longer never lowers the return
        assert torch.allclose(r, -0.2 * torch.log1p(-torch.sigmoid(logit)), atol=1e-6)
        assert (r >= 0).all()
        for form, expected in (("log D", 0.2 * F.logsigmoid(logit)), ("logit", 0.2 * logit)):
            other = make_learner(ENV, [expert], tiny("gail", disc_steps=5, disc_batch=64,
                                                     gail_reward=form), seed=0)
            assert isinstance(other, GAILLearner)
            other.set_groups(groups)
            torch.testing.assert_close(other.policy_reward(s, torch.zeros(7, 1)), expected)
        b.set_groups(groups)
        torch.testing.assert_close(b.policy_reward(s, torch.zeros(7, 1)), r, rtol=0, atol=0)
    torch.testing.assert_close(b.reward_state()["last.bias"], groups["reward"]["last.bias"])


def test_bc_beats_random_on_the_expert_shard(expert: Shard) -> None:
    """Measured: 2000 Adam steps (about 4 s) reach -954 (this test) / -1023 / -1190 / -1010 for seeds 0-3
    (10 episodes) against -1376 for random actions on the same episode seeds; the expert
    scores -143. BC from 5 trajectories stays far from the expert (about -550 to -900 after
    8000 steps): compounding errors off the demonstrated states."""
    cfg = LearnerConfig.model_validate({"irl": {"method": "bc", "bc_steps": 500, "eval_episodes": 10},
                                        "sac": {"hidden": (64, 64)}})
    bc = make_learner(ENV, [expert], cfg, seed=0)
    assert isinstance(bc, BCLearner)
    with torch.no_grad():
        mse0 = (bc.sac.actor.mean_action(bc.expert_obs) - bc.expert_act).square().mean().item()
    for _ in range(4):
        bc.local_step()
    with torch.no_grad():
        mse = (bc.sac.actor.mean_action(bc.expert_obs) - bc.expert_act).square().mean().item()
    assert mse < 0.3 * mse0  # measured: 0.081 -> 0.015
    assert bc.evaluate()["eval/true_return"] > bc.random_return(10) + 150


@pytest.mark.parametrize("method", ["gail", "bc"])
def test_simulate_runs_a_baseline_without_communication(tmp_path: Path, method: str) -> None:
    shards = [load_shard(p) for p in bundled_shards(ENV)[:2]]
    cfg = tiny(method, disc_steps=5, disc_batch=64, bc_steps=5)
    settings = RunSettings.of(cfg, env=ENV, rounds=1, local_steps=2, aggregate=AggregateMode.NONE)
    summary = simulate(settings, shards, tmp_path / "run", progress=False).summary
    assert len(summary["true_return_per_client"]) == 2
    assert summary["env_steps"] == (0 if method == "bc" else 2 * 2 * (120 + 2 * 50))
    assert (tmp_path / "run" / "reward.safetensors").is_file()


@pytest.mark.parametrize("method", ["fkl", "rkl", "js"])
def test_firl_reward_step_favours_the_expert_like_trajectory(expert: Shard, method: str) -> None:
    """Two 'agent' trajectories: the expert's first one and uniform noise states. The
    discriminator rates the first as more expert-like (smaller h_f sum), so one small reward step
    on the covariance loss must raise its reward sum relative to the other's."""
    lr = make_learner(ENV, [expert], tiny(method, disc_steps=200, disc_batch=64, reward_lr=1e-5),
                      seed=0)
    assert isinstance(lr, FIRLLearner)
    g = torch.Generator().manual_seed(0)
    noise = torch.rand(lr.horizon, 3, generator=g) * torch.tensor([2.0, 2.0, 16.0]) \
        - torch.tensor([1.0, 1.0, 8.0])
    a_obs = torch.stack([lr.expert_obs[0], noise])
    a_act, a_mask = torch.zeros(2, lr.horizon, 1), torch.ones(2, lr.horizon)

    def gap() -> float:
        with torch.no_grad():
            r = lr.reward_net(lr.reward_input(a_obs, a_act)).sum(1)
        return float(r[0] - r[1])

    before = gap()
    m = lr.reward_step(a_obs, a_act, a_mask)
    assert m["irl/disc_accuracy"] > 0.6
    assert gap() > before


@pytest.mark.parametrize("method", ["gail", "bc"])
def test_fedavg_baselines_average_their_networks(method: str) -> None:
    """The naive federated baselines (the tier's fedavg_bc, fedavg_gail): after a round every
    client holds the mean of the clients' networks, the policy and for GAIL the discriminator and
    critic too; without aggregation they stay apart."""
    shards = [load_shard(p) for p in bundled_shards(ENV)[:2]]
    cfg = tiny(method, disc_steps=5, disc_batch=64, bc_steps=5)
    settings = RunSettings.of(cfg, env=ENV, rounds=1, local_steps=1, aggregate=AggregateMode.DUAL)
    learners = build_learners(settings, shards)
    names = groups_for_mode(AggregateMode.DUAL, learners[0].group_names)
    assert names == (("reward", "critic", "actor") if method == "gail" else ("actor",))
    seen: list[dict[str, dict[str, torch.Tensor]]] = []
    run_round(learners, settings, None, 1, (),
              lambda ls: seen.extend(lr.get_groups(names) for lr in ls))
    assert any(not torch.equal(seen[0][g][n], seen[1][g][n]) for g in names for n in seen[0][g])
    mean = aggregate(seen, [1.0, 1.0], names)
    for lr in learners:
        got = lr.get_groups(names)
        assert all(torch.equal(got[g][n], mean[g][n]) for g in names for n in got[g])
