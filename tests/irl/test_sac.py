"""SAC lower level: batched twin critic vs plain MLPs, the update vs a plain-autograd reference,
determinism, state round trips, the replay buffer, and a Pendulum learning check."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fmlirl.irl.flat import FlatAdam, FlatParameters
from fmlirl.irl.sac import (
    LOG_STD_MAX,
    SAC,
    Actor,
    Batch,
    ReplayBuffer,
    SACConfig,
    TwinQ,
    evaluate,
    evaluate_rollouts,
    train_sac,
)

OBS, ACT = 5, 2
TINY = SACConfig(hidden=(16, 12), batch_size=32)


def plain_mlps(q: TwinQ) -> list[nn.Sequential]:
    """Two ordinary nn.Linear/ReLU MLPs holding copies of the ensemble members' weights."""
    nets = []
    for e in range(2):
        layers: list[nn.Module] = []
        for k, (w, b) in enumerate(zip(q.weights, q.biases, strict=True)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[e].t())
                lin.bias.copy_(b[e, 0])
            layers += [lin] if k == len(q.weights) - 1 else [lin, nn.ReLU()]
        nets.append(nn.Sequential(*layers))
    return nets


def plain_grads(nets: list[nn.Sequential]) -> list[Tensor]:
    """Gradients of the plain MLPs in the ensemble's layout: weights (2, in, out), biases (2, 1, out)."""
    lins = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
    ws = [torch.stack([lins[e][k].weight.grad.t() for e in range(2)]) for k in range(len(lins[0]))]
    bs = [torch.stack([lins[e][k].bias.grad[None] for e in range(2)]) for k in range(len(lins[0]))]
    return ws + bs


def random_batch(n: int, seed: int, terminal_rate: float = 0.2) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(n, OBS, generator=g),
        torch.rand(n, ACT, generator=g) * 2 - 1,
        torch.randn(n, generator=g),
        torch.randn(n, OBS, generator=g),
        (torch.rand(n, generator=g) < terminal_rate).float(),
    )


@pytest.mark.parametrize("tied", [False, True])
def test_batched_twin_critic_equals_two_plain_mlps(tied: bool) -> None:
    torch.manual_seed(0)
    q = TwinQ(OBS + ACT, (16, 12))
    if tied:  # identical members: every min is a tie and its gradient is split between both
        with torch.no_grad():
            for p in q.parameters():
                p[1].copy_(p[0])
    nets = plain_mlps(q)
    x = torch.randn(40, OBS + ACT, requires_grad=True)
    y = torch.randn(40)
    ref_q = torch.stack([net(x).squeeze(-1) for net in nets])
    torch.testing.assert_close(q(x), ref_q)
    with torch.no_grad():
        torch.testing.assert_close(q(x), ref_q)  # the no-grad path

    # Critic loss: gradients w.r.t. every parameter.
    ((ref_q - y).square().mean(1).sum()).backward(retain_graph=True)
    grads = torch.autograd.grad((q(x) - y).square().mean(1).sum(), list(q.parameters()))
    for ours, ref in zip(grads, plain_grads(nets), strict=True):
        torch.testing.assert_close(ours, ref)

    # Actor loss: gradient of min(Q1, Q2) w.r.t. the input, critic frozen or not.
    (ref_gx,) = torch.autograd.grad(ref_q.amin(0).mean(), x)
    for frozen in (False, True):
        (gx,) = torch.autograd.grad(q(x, frozen=frozen).amin(0).mean(), x)
        torch.testing.assert_close(gx, ref_gx)


def test_squashed_gaussian_log_prob() -> None:
    torch.manual_seed(0)
    actor = Actor(OBS, ACT, (16,))
    obs, noise = torch.randn(64, OBS), torch.randn(64, ACT)
    action, logp = actor(obs, noise)
    mean, log_std = actor.mean_log_std(obs)
    std = log_std.clamp(-20, 2).exp()
    u = mean + std * noise
    ref = (torch.distributions.Normal(mean, std).log_prob(u) - torch.log1p(-(torch.tanh(u) ** 2))).sum(-1)
    torch.testing.assert_close(logp, ref)
    torch.testing.assert_close(action, torch.tanh(u))
    assert torch.equal(actor.mean_action(obs), torch.tanh(mean))


def test_flat_adam_equals_torch_adam_on_the_separate_parameters() -> None:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 16), nn.ReLU(), nn.Linear(16, 3))
    copies = [copy.deepcopy(net) for _ in range(2)]
    flat = FlatParameters(list(net.parameters()))
    assert all(p.data_ptr() == g.data_ptr() - flat.grad.data_ptr() + flat.data.data_ptr()
               for p, g in zip(net.parameters(), flat.grads, strict=True))  # views, same offsets
    ours = FlatAdam(flat, lr=1e-2)
    fused = torch.optim.Adam(copies[0].parameters(), lr=1e-2, fused=True)
    plain = torch.optim.Adam(copies[1].parameters(), lr=1e-2)  # the for-loop implementation
    for _ in range(5):
        x = torch.randn(32, 5)
        for model, opt in ((copies[0], fused), (copies[1], plain)):
            opt.zero_grad()
            model(x).square().mean().backward()
            opt.step()
        grads = torch.autograd.grad(net(x).square().mean(), list(net.parameters()))
        with torch.no_grad():
            for g, d in zip(flat.grads, grads, strict=True):
                g.copy_(d)
        ours.step()
    for p, q, r in zip(net.parameters(), copies[0].parameters(), copies[1].parameters(), strict=True):
        assert torch.equal(p, q)  # the same kernel, bit for bit
        torch.testing.assert_close(p, r, rtol=1e-6, atol=1e-7)
    assert float(ours.step_count) == 5.0


def test_a_copy_of_an_agent_trains_its_own_flat_parameters() -> None:
    a = SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT), TINY, seed=0)
    b = copy.deepcopy(a)
    for s in (a, b):
        for p, v in zip([*s.actor.parameters(), *s.critic.parameters()],
                        [*s.actor_flat.grads, *s.critic_flat.grads], strict=True):
            assert p.shape == v.shape
        assert s.actor.head.bias.data_ptr() >= s.actor_flat.data.data_ptr()
        assert s.actor_opt.flat is s.actor_flat and s.critic_opt.flat is s.critic_flat
    assert a.actor_flat.data.data_ptr() != b.actor_flat.data.data_ptr()


class PlainSAC:
    """The test's oracle, independent of the package: textbook SAC (Spinning Up order: critic,
    actor on the updated critic, polyak) with two nn.Linear critics, torch.optim.Adam and plain
    autograd, starting from copies of `sac`'s networks."""

    def __init__(self, sac: SAC) -> None:
        self.cfg = sac.config
        self.actor, self.q_nets = copy.deepcopy(sac.actor), plain_mlps(sac.critic)
        self.q_targ = plain_mlps(sac.critic_target)
        self.q_params = [p for n in self.q_nets for p in n.parameters()]
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.cfg.actor_lr)
        self.q_opt = torch.optim.Adam(self.q_params, lr=self.cfg.critic_lr)
        self.losses = (0.0, 0.0)

    def update(self, batch: Batch, noise: Tensor) -> None:
        cfg, actor, q_nets, q_targ = self.cfg, self.actor, self.q_nets, self.q_targ
        obs, act, r, obs2, d = batch
        with torch.no_grad():
            a2, logp2 = actor(obs2, noise[1])
            x2 = torch.cat([obs2, a2], 1)
            q_pi_targ = torch.minimum(q_targ[0](x2), q_targ[1](x2)).squeeze(-1)
            backup = r + cfg.gamma * (1 - d) * (q_pi_targ - cfg.alpha * logp2)
        x = torch.cat([obs, act], 1)
        loss_q = sum(F.mse_loss(n(x).squeeze(-1), backup) for n in q_nets)
        self.q_opt.zero_grad()
        loss_q.backward()  # type: ignore[union-attr]
        self.q_opt.step()
        for p in self.q_params:
            p.requires_grad_(False)
        pi, logp = actor(obs, noise[0])
        xp = torch.cat([obs, pi], 1)
        loss_pi = (cfg.alpha * logp - torch.minimum(q_nets[0](xp), q_nets[1](xp)).squeeze(-1)).mean()
        self.actor_opt.zero_grad()
        loss_pi.backward()
        self.actor_opt.step()
        for p in self.q_params:
            p.requires_grad_(True)
        with torch.no_grad():
            for n, t in zip(q_nets, q_targ, strict=True):
                for p, pt in zip(n.parameters(), t.parameters(), strict=True):
                    pt.mul_(1 - cfg.tau).add_(cfg.tau * p)
        self.losses = (float(loss_q.detach()), float(loss_pi.detach()))  # type: ignore[union-attr]

    def assert_close_to(self, sac: SAC) -> None:
        for p, q in zip(sac.actor.parameters(), self.actor.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
        ours_q = plain_mlps(sac.critic) + plain_mlps(sac.critic_target)
        for net, ref in zip(ours_q, self.q_nets + self.q_targ, strict=True):
            for p, q in zip(net.parameters(), ref.parameters(), strict=True):
                torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)


def tie_critic_members(sac: SAC) -> None:
    """Make both critic members (and both target members) identical: every min is then a tie."""
    with torch.no_grad():
        for p in [*sac.critic.parameters(), *sac.critic_target.parameters()]:
            p[1].copy_(p[0])


def agent(hidden: tuple[int, ...], setup: str, impl: str) -> SAC:
    sac = SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT),
              SACConfig(hidden=hidden, batch_size=32, impl=impl), seed=3)  # type: ignore[arg-type]
    if setup == "tied":  # the actor-loss gradient of min(Q1, Q2) is then split between the members
        tie_critic_members(sac)
    if setup == "dominated":  # Q2 >> Q1 everywhere: the actor loss back-propagates no row of Q2
        with torch.no_grad():
            sac.critic.biases[-1][1] += 100.0
    if setup == "clamped":  # about half the rows' first log_std above LOG_STD_MAX: no gradient there
        with torch.no_grad():
            raw = sac.actor.mean_log_std(random_batch(32, seed=0).obs)[1][:, 0].sort().values
            # The bound between the two middle rows, not on one: a row exactly at the bound would
            # pass its gradient or not by the last bit of its matmul, which differs by kernel.
            sac.actor.head.bias[ACT] += LOG_STD_MAX - (raw[15] + raw[16]) / 2
    return sac


SETUPS = pytest.mark.parametrize(
    ("hidden", "setup"),
    [
        ((16, 12), "plain"),
        ((16, 12), "tied"),
        ((16, 12), "dominated"),
        ((16, 12), "clamped"),
        ((32,), "plain"),
        ((8, 9, 10), "plain"),
    ],
)


@SETUPS
@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_update_equals_textbook_sac(hidden: tuple[int, ...], setup: str, impl: str) -> None:
    sac = agent(hidden, setup, impl)
    ref = PlainSAC(sac)
    for step, n in enumerate([32, 32, 17, 32]):  # a new batch size rebuilds the update's buffers
        batch = random_batch(n, seed=step)
        # The update draws its (2, B, act) noise first from sac.generator: replay the same draw.
        noise = torch.randn((2, n, ACT), generator=torch.Generator().set_state(sac.generator.get_state()))
        ref.update(batch, noise)
        sac.update(batch)
        ref.assert_close_to(sac)
        m = sac.metrics()
        assert set(m) == {"sac/critic_loss", "sac/actor_loss", "sac/q_mean", "sac/entropy"}
        assert m["sac/critic_loss"] == pytest.approx(ref.losses[0], rel=1e-5)
        assert m["sac/actor_loss"] == pytest.approx(ref.losses[1], rel=1e-5)
        assert all(np.isfinite(v) for v in m.values())


@SETUPS
def test_fast_update_equals_the_reference(hidden: tuple[int, ...], setup: str) -> None:
    """The package's two implementations, same seed and batches, over updates that rebuild the
    fast one's buffers: equal to float rounding."""
    fast, ref = agent(hidden, setup, "fast"), agent(hidden, setup, "reference")
    for step, n in enumerate([32, 32, 17, 32, 32]):
        batch = random_batch(n, seed=step)
        fast.update(batch)
        ref.update(batch)
        for p, q in zip(all_params(fast), all_params(ref), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
        assert fast.metrics() == pytest.approx(ref.metrics(), rel=1e-5, abs=1e-6)
    assert torch.equal(fast.generator.get_state(), ref.generator.get_state())  # the same draws


def all_params(sac: SAC) -> list[Tensor]:
    return [*sac.actor.parameters(), *sac.critic.parameters(), *sac.critic_target.parameters()]


def copy_sac_state(src: SAC, dst: SAC) -> None:
    """dst takes src's networks (through the public load methods), Adam moments and RNG state."""
    dst.load_critic(src.critic_state())
    with torch.no_grad():  # load_critic restarts the target from the critic: set it as src's
        for p, q in zip(dst.critic_target.parameters(), src.critic_target.parameters(), strict=True):
            p.copy_(q)
    dst.load_actor(src.actor_state())
    for opt, src_opt in ((dst.actor_opt, src.actor_opt), (dst.critic_opt, src.critic_opt)):
        opt.exp_avg.copy_(src_opt.exp_avg)
        opt.exp_avg_sq.copy_(src_opt.exp_avg_sq)
        opt.step_count.copy_(src_opt.step_count)
    dst.generator.set_state(src.generator.get_state())


def test_update_after_load_and_deepcopy_uses_the_current_parameters() -> None:
    # The update reads the parameters through views made on its first call: loading new values
    # (in place) must be seen, and a deepcopy must update its own parameters, not the original's.
    a = SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT), TINY, seed=0)
    b = SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT), TINY, seed=1)
    for i in range(2):
        a.update(random_batch(32, seed=i))
        b.update(random_batch(32, seed=10 + i))
    copy_sac_state(a, b)
    c = copy.deepcopy(a)
    before = [p.clone() for p in all_params(a)]
    batch = random_batch(32, seed=5)
    c.update(batch)
    assert all(torch.equal(p, q) for p, q in zip(all_params(a), before, strict=True))  # a untouched
    a.update(batch)
    b.update(batch)
    assert all(torch.equal(p, q) for p, q in zip(all_params(a), all_params(b), strict=True))
    assert all(torch.equal(p, q) for p, q in zip(all_params(a), all_params(c), strict=True))
    assert a.metrics() == b.metrics() == c.metrics()


def test_same_seed_same_batches_bitwise_identical() -> None:
    global_state = torch.random.get_rng_state()
    a, b = (SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT), TINY, seed=7) for _ in range(2))
    c = SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT), TINY, seed=8)
    assert not torch.equal(next(a.actor.parameters()), next(c.actor.parameters()))
    for i in range(5):
        batch = random_batch(32, seed=i)
        a.update(batch)
        b.update(batch)
    assert all(torch.equal(p, q) for p, q in zip(all_params(a), all_params(b), strict=True))
    assert a.metrics() == b.metrics()
    obs = np.random.default_rng(0).normal(size=OBS)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))
    assert torch.equal(torch.random.get_rng_state(), global_state)  # torch's global RNG untouched


def test_load_critic_copies_into_target_and_state_round_trips() -> None:
    a = SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT), TINY, seed=0)
    b = SAC(OBS, ACT, -np.ones(ACT), np.ones(ACT), TINY, seed=1)
    for i in range(3):
        a.update(random_batch(32, seed=i))
        b.update(random_batch(32, seed=10 + i))
    moments = [m.clone() for m in (b.critic_opt.exp_avg, b.actor_opt.exp_avg)]
    critic, actor = a.critic_state(), a.actor_state()
    b.load_critic(critic)
    b.load_actor(actor)
    for k, v in b.critic_state().items():
        assert torch.equal(v, critic[k])
    for k, v in b.actor_state().items():
        assert torch.equal(v, actor[k])
    for (k, _), t in zip(b.critic.named_parameters(), b.critic_target.parameters(), strict=True):
        assert torch.equal(t, critic[k])  # the target restarts from the loaded critic
    after = (b.critic_opt.exp_avg, b.actor_opt.exp_avg)
    assert all(torch.equal(m, n) for m, n in zip(moments, after, strict=True))  # Adam untouched
    critic["weights.0"].add_(1.0)  # the states are clones, not views of the live parameters
    assert not torch.equal(b.critic.weights[0], critic["weights.0"])
    b.update(random_batch(32, seed=99))  # the loaded networks still train
    assert b.critic_target.ws[0] is b.critic_target.weights[0]  # deepcopy kept the cached views


def test_replay_buffer_grows_wraps_and_samples() -> None:
    buf = ReplayBuffer(OBS, ACT, capacity=3000)
    assert len(buf) == 0
    for i in range(3500):  # past the first 1024-row chunk and past capacity
        buf.add(np.full(OBS, i), np.full(ACT, 0.5), float(i), np.full(OBS, i + 1), i % 7 == 0)
    assert len(buf) == 3000
    batch = buf.sample(4000, torch.Generator().manual_seed(0))
    assert batch.obs.shape == (4000, OBS) and batch.act.shape == (4000, ACT)
    assert batch.reward.shape == batch.terminal.shape == (4000,)
    assert batch.obs.dtype == torch.float32
    torch.testing.assert_close(batch.obs[:, 0], batch.reward)  # rows stay together
    torch.testing.assert_close(batch.next_obs[:, 0], batch.reward + 1)
    torch.testing.assert_close(batch.terminal, (batch.reward % 7 == 0).float())
    assert batch.reward.min() >= 500  # the 500 oldest were overwritten
    again = buf.sample(4000, torch.Generator().manual_seed(0))
    assert torch.equal(again.obs, batch.obs)


def test_action_normalisation_and_act_shapes() -> None:
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 1.0])
    sac = SAC(OBS, ACT, low, high, TINY, seed=0)
    np.testing.assert_allclose(sac.to_env(np.array([-1.0, 1.0])), [-2.0, 1.0])
    np.testing.assert_allclose(sac.to_env(np.zeros(2)), [0.0, 0.5])
    np.testing.assert_allclose(sac.from_env(np.array([1.0, 0.25])), [0.5, -0.5])
    np.testing.assert_allclose(sac.from_env(np.array([5.0, -3.0])), [1.0, -1.0])  # clipped
    obs = np.random.default_rng(0).normal(size=(6, OBS)).astype(np.float32)
    assert sac.act(obs[0]).shape == (ACT,)
    batch_actions = sac.act(obs, deterministic=True)
    assert batch_actions.shape == (6, ACT) and np.all(np.abs(batch_actions) <= 1)
    np.testing.assert_array_equal(batch_actions, sac.act(obs, deterministic=True))


def test_train_sac_history_and_callback() -> None:
    steps: list[int] = []
    cfg = SACConfig(hidden=(8, 8), batch_size=16, start_steps=100)
    sac, history = train_sac(
        "Pendulum-v1", 300, cfg, seed=0, eval_every=150, eval_episodes=1, progress=False,
        callback=lambda step, _: steps.append(step),
    )  # fmt: skip
    assert [s for s, _ in history] == [150, 300]
    assert steps == list(range(1, 301))
    assert sac.metrics()  # it updated after start_steps
    assert len(evaluate("Pendulum-v1", sac, 2, seed=0)) == 2


def test_evaluation_reward_components_add_up_to_the_return() -> None:
    """Reacher-v5 reports reward_dist and reward_ctrl; their per-episode sums make up the return
    (what the benchmark reports use to say where a return comes from). Pendulum reports none."""
    import gymnasium as gym

    env = gym.make("Reacher-v5")
    assert env.action_space.shape is not None and env.observation_space.shape is not None
    sac = SAC(env.observation_space.shape[0], env.action_space.shape[0], env.action_space.low,
              env.action_space.high, TINY, seed=0)
    returns, lengths, components = evaluate_rollouts("Reacher-v5", sac, 2, seed=3)
    assert lengths == [50, 50] and set(components) == {"reward_ctrl", "reward_dist"}
    assert sum(components.values()) == pytest.approx(np.mean(returns), rel=1e-9)
    assert returns == evaluate("Reacher-v5", sac, 2, seed=3)
    pend = SAC(3, 1, np.array([-2.0]), np.array([2.0]), TINY, seed=0)
    assert evaluate_rollouts("Pendulum-v1", pend, 1, seed=0).components == {}


@pytest.mark.slow
def test_sac_learns_pendulum() -> None:
    # Small nets and batches (64x64, batch 64) learn Pendulum as well as 256x256 do, at a fraction
    # of the CPU time; most seeds need ~5,000 steps. -200 is a solved swing-up; a random policy
    # scores about -1,200. Which seed is slow is chaotic in float rounding: with the hand-written
    # update seeds 1-9 scored -129 to -145 after 7,000 steps and seed 0 -137 after 8,000; since
    # the actor loss back-propagates every critic member over all rows (sac_fast, for the batched
    # update's bits) seed 0 scores -212 after 8,000 steps (two of ten episodes not swung up) and
    # -134 after 10,000, seed 1 -136 after 8,000.
    cfg = SACConfig(hidden=(64, 64), batch_size=64, start_steps=1000)
    sac, _ = train_sac("Pendulum-v1", 10_000, cfg, seed=0, progress=False)
    returns = evaluate("Pendulum-v1", sac, episodes=10, seed=12345)
    assert np.mean(returns) >= -200, returns
