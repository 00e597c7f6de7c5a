"""The continuous learner: groups, sync semantics, determinism, expert/agent alignment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fmlirl.common.aggregation import AggregateMode
from fmlirl.common.shards import Shard, save_shard
from fmlirl.irl.config import ContinuousConfig, LearnerConfig, RunSettings
from fmlirl.irl.continuous import FALLING_EPISODES, FALLING_MAX_STEPS, ContinuousLearner
from fmlirl.irl.federation import simulate
from fmlirl.irl.sac import SACConfig

TINY = LearnerConfig(
    irl=ContinuousConfig(env_steps=120, agent_trajectories=2, eval_episodes=1, horizon=50),
    sac=SACConfig(hidden=(16, 16), batch_size=32, start_steps=60),
)


def fake_shard(seed: int, K: int = 2, L: int = 50) -> Shard:
    rng = np.random.default_rng(seed)
    return Shard(rng.normal(size=(K, L, 3)).astype(np.float32),
                 rng.uniform(-2, 2, size=(K, L, 1)).astype(np.float32),
                 np.full(K, L, dtype=np.int64), {"env_id": "Pendulum-v1"})


def test_groups_round_trip_and_sync_resets_target() -> None:
    a = ContinuousLearner("Pendulum-v1", [fake_shard(0)], TINY, seed=1)
    b = ContinuousLearner("Pendulum-v1", [fake_shard(1)], TINY, seed=2)
    a.local_step()
    groups = a.get_groups()
    assert set(groups) == {"reward", "critic", "actor"}
    b.set_groups(groups)
    for name, g in b.get_groups().items():
        for k, v in g.items():
            torch.testing.assert_close(v, groups[name][k], rtol=0, atol=0)
    for p, q in zip(b.sac.critic_target.parameters(), b.sac.critic.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    with pytest.raises(KeyError):
        b.set_groups({"buffer": {}})


def test_same_seed_same_learning() -> None:
    runs = []
    for _ in range(2):
        lr = ContinuousLearner("Pendulum-v1", [fake_shard(0)], TINY, seed=5)
        m = [lr.local_step() for _ in range(2)]
        runs.append((m, lr.get_groups()))
    assert runs[0][0] == runs[1][0]
    for name, g in runs[0][1].items():
        for k, v in g.items():
            torch.testing.assert_close(v, runs[1][1][name][k], rtol=0, atol=0)


def test_expert_actions_are_normalised_and_padding_masked() -> None:
    s = fake_shard(0)
    s = Shard(s.observations, s.actions, np.array([50, 10]), s.meta)
    lr = ContinuousLearner("Pendulum-v1", [s], TINY, seed=0)
    assert lr.expert_act.abs().max() <= 1.0
    np.testing.assert_allclose(lr.expert_act[0, :, 0].numpy(), s.actions[0, :, 0] / 2.0, atol=1e-6)
    assert lr.expert_mask.sum(1).tolist() == [50.0, 10.0]


def test_local_steps_count_env_steps() -> None:
    lr = ContinuousLearner("Pendulum-v1", [fake_shard(0)], TINY, seed=0)
    gaps = [lr.local_step()["irl/reward_gap"] for _ in range(3)]
    assert all(np.isfinite(gaps))
    assert lr.env_steps == 3 * (120 + 2 * 50)


def test_simulate_writes_the_run_directory(tmp_path: Path) -> None:
    paths = []
    for i in range(2):
        s = fake_shard(i)
        paths.append(tmp_path / f"{i}.npz")
        save_shard(paths[-1], Shard(s.observations, s.actions, s.lengths,
                                    {"env_id": "Pendulum-v1", "mean_return": -150.0}))
    from fmlirl.common.shards import load_shard

    shards = [load_shard(p) for p in paths]
    settings = RunSettings.of(TINY, env="Pendulum-v1", rounds=2, local_steps=1)
    summary, history = simulate(settings, shards, tmp_path / "run", progress=False)
    for f in ("metrics.jsonl", "summary.json", "reward.safetensors"):
        assert (tmp_path / "run" / f).is_file()
    assert len(history) == 2 and summary["preset"] == "none"
    assert len(summary["true_return_per_client"]) == 2
    assert summary["true_return_per_client"][0] == summary["true_return_per_client"][1]
    assert summary["env_steps"] == 2 * 2 * (120 + 2 * 50)


def test_federation_clients_share_their_initialisation() -> None:
    from fmlirl.irl.federation import build_learners

    settings = RunSettings.of(TINY, env="Pendulum-v1", rounds=1, local_steps=1,
                              aggregate=AggregateMode.DUAL, seed=3)
    a, b = build_learners(settings, [fake_shard(0), fake_shard(1)])
    for name, g in a.get_groups().items():
        for k, v in g.items():
            torch.testing.assert_close(v, b.get_groups()[name][k], rtol=0, atol=0)
    # ... but not their noise: the first local steps differ.
    assert a.local_step() != b.local_step()


def test_a_mujoco_task_runs_a_local_step() -> None:
    """Any Box-space gymnasium env works, MuJoCo v5 included (terminations end the sums)."""
    rng = np.random.default_rng(0)
    shard = Shard(rng.normal(size=(1, 30, 11)).astype(np.float32),
                  rng.uniform(-1, 1, size=(1, 30, 3)).astype(np.float32),
                  np.array([30]), {"env_id": "Hopper-v5"})
    lr = ContinuousLearner("Hopper-v5", [shard], TINY, seed=0)
    m = lr.local_step()
    assert np.isfinite(m["irl/reward_gap"]) and 1 <= m["irl/agent_length"] <= 30
    assert set(lr.get_groups()) == {"reward", "critic", "actor"}


def test_diagnostics_say_what_the_reward_pays_on_expert_agent_and_falling_states(tmp_path: Path) -> None:
    """Every local step reports the learned reward's mean per real step on the demonstrations,
    the agent's trajectories and a fixed random policy's episodes (which fall on Hopper), and
    how many agent trajectories ended in a real termination; rows carry each client's and the
    means, the summary each client's last."""
    rng = np.random.default_rng(0)
    shard = Shard(rng.normal(size=(2, 30, 11)).astype(np.float32),
                  rng.uniform(-1, 1, size=(2, 30, 3)).astype(np.float32),
                  np.array([30, 12]), {"env_id": "Hopper-v5"})
    config = TINY.model_copy(update={"irl": TINY.irl.model_copy(update={"horizon": 400})})
    lr = ContinuousLearner("Hopper-v5", [shard], config, seed=0)
    other = ContinuousLearner("Hopper-v5", [shard], config, seed=9)
    obs, act = lr.falling_states
    assert torch.equal(obs, other.falling_states[0]) and torch.equal(act, other.falling_states[1])
    assert FALLING_EPISODES * 5 < len(obs) < FALLING_EPISODES * FALLING_MAX_STEPS  # they fall
    with torch.no_grad():  # the reward before the step (SAC steps do not move it)
        r = lr.reward_net(lr.reward_input(lr.expert_obs, lr.expert_act))
        expert = float((r * lr.expert_mask).sum() / 42)
        falling = float(lr.reward_net(torch.cat([obs, act], -1)).mean())
    m = lr.local_step()
    assert m["irl/reward_expert_step"] == pytest.approx(expert, rel=1e-6)
    assert m["irl/reward_falling_step"] == pytest.approx(falling, rel=1e-6)
    assert np.isfinite(m["irl/reward_agent_step"])
    assert m["irl/agent_terminated"] == 1.0  # a barely trained Hopper falls within 400 steps

    settings = RunSettings.of(config, env="Hopper-v5", rounds=2, local_steps=1)
    summary, history = simulate(settings, [shard, shard], None, progress=False)
    keys = {"irl/reward_expert_step", "irl/reward_agent_step", "irl/reward_falling_step",
            "irl/agent_terminated", "irl/agent_length", "irl/reward_gap"}
    for row in history:
        assert all(keys <= set(c) for c in row["clients"])
        assert {f"{k}_mean" for k in keys} <= set(row)
    assert [set(d) for d in summary["diagnostics_per_client"]] == [keys, keys]
    last = history[-1]["clients"][1]
    assert summary["diagnostics_per_client"][1]["irl/reward_gap"] == last["irl/reward_gap"]


def test_absorbing_terminations_learn_that_a_fall_costs() -> None:
    """irl.terminations = absorbing: a fall leads to an absorbing state whose reward r_abs is a
    parameter of the reward group. Demonstrations that never fall against an agent that does
    (a barely trained Hopper) push r_abs down, so falling stops paying whatever the sign of the
    rest of the reward; SAC's terminal transitions bootstrap with gamma r_abs / (1 - gamma)."""
    rng = np.random.default_rng(0)
    standing = Shard(rng.normal(size=(2, 40, 11)).astype(np.float32),
                     rng.uniform(-1, 1, size=(2, 40, 3)).astype(np.float32),
                     np.array([40, 40]), {"env_id": "Hopper-v5"})
    config = TINY.model_copy(update={"irl": TINY.irl.model_copy(
        update={"terminations": "absorbing", "horizon": 40, "reward_lr": 1e-2})})
    lr = ContinuousLearner("Hopper-v5", [standing], config, seed=0)
    assert "absorbing" in lr.get_groups()["reward"] and lr.expert_absorbing.sum() == 0
    values = [lr.local_step()["irl/reward_absorbing"] for _ in range(3)]
    assert values[0] == 0.0 and values[0] > values[1] > values[2]  # down, step by step
    value = lr.absorbing_value()
    assert value is not None
    torch.testing.assert_close(value, lr.reward_net.absorbing_reward() * 0.99 / 0.01)
    # the literal default has no absorbing parameter, and a demonstration that ends in a real
    # termination within the horizon sits in the absorbing state for the rest of it
    assert "absorbing" not in ContinuousLearner("Hopper-v5", [standing], TINY, seed=0).get_groups()["reward"]
    terminals = np.zeros((2, 40), dtype=bool)
    terminals[1, 24] = True
    fell = Shard(standing.observations, standing.actions, np.array([40, 25]), {"env_id": "Hopper-v5"},
                 terminals)
    lr = ContinuousLearner("Hopper-v5", [fell], config, seed=0)
    assert lr.expert_absorbing[0].sum() == 0 and lr.expert_absorbing[1].tolist() == [0.0] * 25 + [1.0] * 15
    with pytest.raises(ValueError, match="F-ML-IRL option"):
        ContinuousConfig(method="gail", terminations="absorbing")


def test_an_absorbing_input_ties_r_abs_to_the_nets_level() -> None:
    """irl.absorbing_reward = input (DAC's absorbing state as an input of the reward net): r_abs
    is the net's output at the zero state-action with an indicator feature of its own, so a
    shift of the net's output bias shifts r_abs alike, and that shift gets no gradient when
    every trajectory's sum spans the horizon (real steps, then absorbing ones)."""
    rng = np.random.default_rng(0)
    terminals = np.zeros((2, 40), dtype=bool)
    terminals[1, 24] = True
    fell = Shard(rng.normal(size=(2, 40, 11)).astype(np.float32),
                 rng.uniform(-1, 1, size=(2, 40, 3)).astype(np.float32),
                 np.array([40, 25]), {"env_id": "Hopper-v5"}, terminals)
    config = TINY.model_copy(update={"irl": TINY.irl.model_copy(update={
        "terminations": "absorbing", "absorbing_reward": "input", "horizon": 40})})
    lr = ContinuousLearner("Hopper-v5", [fell], config, seed=0)
    net = lr.reward_net
    assert net.absorbing is not None and net.absorbing.shape == (64,)  # the first layer's width
    with torch.no_grad():
        net.absorbing.normal_()
        x = torch.zeros(1, 14 + 1)
        x[0, -1] = 1.0  # what the same net with a 15th input column = `absorbing` would read
        first = net.net[0]
        assert isinstance(first, torch.nn.Linear)
        wide = torch.cat([first.weight, net.absorbing[:, None]], 1)
        h = x @ wide.T + first.bias
        for layer in list(net.net)[1:]:
            h = layer(h)
        torch.testing.assert_close(net.absorbing_reward(), h.squeeze(-1))
        before = float(net.absorbing_reward())
        last = net.net[-1]
        assert isinstance(last, torch.nn.Linear)
        last.bias += 0.25
        assert float(net.absorbing_reward()) == pytest.approx(before + 0.25)
    # the output bias's gradient: horizon - horizon = 0 for any agent trajectories
    obs, act = torch.randn(3, 40, 11), torch.rand(3, 40, 3) * 2 - 1
    mask = torch.ones(3, 40)
    mask[0, 10:] = 0
    mask[2, 30:] = 0
    absorbing = 1 - mask  # both ended in a fall
    r_expert = ((net(lr.reward_input(lr.expert_obs, lr.expert_act)) * lr.expert_mask).sum(1)
                + net.absorbing_reward() * lr.expert_absorbing.sum(1)).mean()
    r_agent = ((net(lr.reward_input(obs, act)) * mask).sum(1)
               + net.absorbing_reward() * absorbing.sum(1)).mean()
    (r_expert - r_agent).backward()
    assert last.bias.grad is not None and abs(float(last.bias.grad)) < 1e-4
    assert float(net.absorbing.grad.abs().sum()) > 0  # type: ignore[union-attr]
    metrics = lr.local_step()
    assert "irl/reward_absorbing" in metrics
    with pytest.raises(ValueError, match=r"needs irl\.terminations absorbing"):
        ContinuousConfig(absorbing_reward="input")


def test_the_sgd_reward_step_is_the_likelihood_gradient_times_the_rate() -> None:
    """irl.reward_optimizer = sgd: theta <- theta + lr grad (E_expert[R] - E_agent[R]), eq. (12)
    without Adam's per-client normalisation (so averaged client steps are the pooled gradient's)."""
    config = TINY.model_copy(update={"irl": TINY.irl.model_copy(
        update={"reward_optimizer": "sgd", "reward_lr": 1e-3, "reward_weight_decay": 0.0})})
    lr = ContinuousLearner("Pendulum-v1", [fake_shard(0)], config, seed=1)
    obs, act, mask = torch.randn(3, 50, 3), torch.rand(3, 50, 1) * 2 - 1, torch.ones(3, 50)
    before = [p.detach().clone() for p in lr.reward_net.parameters()]
    gap = (lr.reward_net(lr.reward_input(lr.expert_obs, lr.expert_act)) * lr.expert_mask).sum(1).mean() \
        - (lr.reward_net(lr.reward_input(obs, act)) * mask).sum(1).mean()
    grads = torch.autograd.grad(gap, list(lr.reward_net.parameters()))
    lr.reward_step(obs, act, mask)
    for p, p0, g in zip(lr.reward_net.parameters(), before, grads, strict=True):
        torch.testing.assert_close(p.detach(), p0 + 1e-3 * g)


def test_decaying_reward_step_follows_eq_12() -> None:
    """irl.reward_lr_decay = sigma: the k-th reward step of a learner's life runs at
    reward_lr / k^sigma (eq. 12, Theorem 1's sigma in (0, 1)); sigma = 0 is the constant step."""
    decaying = TINY.model_copy(update={"irl": TINY.irl.model_copy(update={"reward_lr_decay": 0.5})})
    lr = ContinuousLearner("Pendulum-v1", [fake_shard(0)], decaying, seed=1)
    const = ContinuousLearner("Pendulum-v1", [fake_shard(0)], TINY, seed=1)
    base = TINY.irl.reward_lr
    for k in range(1, 4):
        before = [p.detach().clone() for p in lr.reward_net.parameters()]
        lr.local_step()
        const.local_step()
        assert lr.reward_opt.param_groups[0]["lr"] == pytest.approx(base / k ** 0.5)
        assert const.reward_opt.param_groups[0]["lr"] == base
        moved = max(float((p.detach() - q).abs().max()) for p, q in zip(lr.reward_net.parameters(), before,
                                                               strict=True))
        assert 0 < moved <= 1.01 * base / k ** 0.5  # Adam moves each weight by at most ~lr
