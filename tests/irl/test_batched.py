"""A batch of clients in one process (irl/sac_batched.py, irl/lockstep.py) is N learners run one
by one (each learner's own `local_step`, irl/continuous.py): the same bits in a batch of one, the
same maths in a batch of N, over several rounds."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from fmlirl.common.aggregation import aggregate
from fmlirl.common.shards import Shard
from fmlirl.irl.config import ContinuousConfig, LearnerConfig
from fmlirl.irl.continuous import ContinuousLearner
from fmlirl.irl.factory import federated_learner
from fmlirl.irl.federation import run_clients_local_steps
from fmlirl.irl.learner import run_local_steps
from fmlirl.irl.lockstep import lockstep_local_steps, train_policies
from fmlirl.irl.sac import SAC, ReplayBuffer, SACConfig
from fmlirl.irl.sac_batched import BatchedSAC


@pytest.mark.parametrize(("hidden", "batch", "obs_dim", "act_dim"), [
    ((64, 64), 100, 11, 3), ((256, 256), 64, 11, 3), ((16, 12), 32, 11, 3), ((64, 64), 32, 3, 1)])
def test_batched_update_is_each_agents_own_update_bit_for_bit(hidden: tuple[int, ...], batch: int,
                                                              obs_dim: int, act_dim: int) -> None:
    cfg = SACConfig(hidden=hidden, batch_size=batch)
    n = 4
    batched = [SAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), cfg, s) for s in range(n)]
    alone = [copy.deepcopy(a) for a in batched]
    buffers = []
    for s in range(n):
        buf, rng = ReplayBuffer(obs_dim, act_dim, 5000), np.random.default_rng(s)
        for _ in range(1000):
            buf.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), rng.normal(),
                    rng.normal(size=obs_dim), bool(rng.random() < 0.05))
        buffers.append(buf)
    engine = BatchedSAC()
    for _ in range(30):
        rows = torch.stack([b.sample_rows(batch, a.generator) for b, a in zip(buffers, batched, strict=True)])
        noise = torch.stack([torch.randn((2, batch, act_dim), generator=a.generator) for a in batched])
        engine.update(batched, buffers[0].split(rows), noise)
        for b, a in zip(buffers, alone, strict=True):
            a.update(b.sample(batch, a.generator))
    for x, y in zip(batched, alone, strict=True):
        for flat in ("actor_flat", "critic_flat", "target_flat"):
            assert torch.equal(getattr(x, flat).data, getattr(y, flat).data), flat
        assert torch.equal(x.actor_opt.exp_avg_sq, y.actor_opt.exp_avg_sq)
        assert x.metrics() == y.metrics()
    obs, noise = torch.randn(n, 5, obs_dim), torch.randn(n, 5, act_dim)
    together = engine.act(batched, obs, noise)
    for i, a in enumerate(batched):  # one agent acting alone: a batch of one, the same bits
        assert torch.equal(together[i], engine.act([a], obs[i:i + 1], noise[i:i + 1])[0])
        torch.testing.assert_close(together[i], a.actor(obs[i], noise[i])[0], rtol=0, atol=1e-6)


def _shard(env_id: str, obs_dim: int, act_dim: int, seed: int, lengths: list[int]) -> Shard:
    rng = np.random.default_rng(seed)
    L = max(lengths)
    return Shard(rng.normal(size=(len(lengths), L, obs_dim)).astype(np.float32),
                 rng.uniform(-1, 1, size=(len(lengths), L, act_dim)).astype(np.float32),
                 np.array(lengths, dtype=np.int64), {"env_id": env_id})


def _run(env_id: str, shards: list[Shard], config: LearnerConfig, rounds: int, local_steps: int,
         together: bool) -> list[ContinuousLearner]:
    """A dual-aggregation federation, with the clients' local steps in lockstep or one by one."""
    learners = [federated_learner(env_id, [s], config, 7, i) for i, s in enumerate(shards)]
    names = ["reward", "critic", "actor"]
    for _ in range(rounds):
        if together:
            run_clients_local_steps(learners, local_steps)
        else:
            for lr in learners:
                run_local_steps(lr, local_steps)
        merged = aggregate([lr.get_groups(names) for lr in learners], [1.0] * len(learners), names)
        for lr in learners:
            lr.set_groups(merged)
    return learners  # type: ignore[return-value]


@pytest.mark.parametrize(("env_id", "dims", "lengths", "start_steps", "target_entropy"), [
    ("Pendulum-v1", (3, 1), [[60, 60], [60, 60], [60, 60]], 50, None),
    # Hopper ends episodes early: clients pass start_steps at different env steps (the batch
    # updates a changing subset) and their horizons differ (shards of different lengths).
    ("Hopper-v5", (11, 3), [[40, 25], [30], [40, 40], [20]], 130, None),
    # automatic entropy tuning: each client's own temperature, in the batch too
    ("Hopper-v5", (11, 3), [[40, 25], [30], [40, 40]], 130, "auto"),
])
def test_lockstep_federation_equals_clients_one_by_one(env_id: str, dims: tuple[int, int],
                                                      lengths: list[list[int]], start_steps: int,
                                                      target_entropy: str | None) -> None:
    config = LearnerConfig(
        irl=ContinuousConfig(env_steps=60, agent_trajectories=2, eval_episodes=1),
        sac=SACConfig(hidden=(64, 64), batch_size=32, start_steps=start_steps,
                      target_entropy=target_entropy))
    shards = [_shard(env_id, *dims, i, ls) for i, ls in enumerate(lengths)]
    a = _run(env_id, shards, config, rounds=3, local_steps=2, together=True)
    b = _run(env_id, shards, config, rounds=3, local_steps=2, together=False)
    # To float tolerance: the batched and the one-by-one paths rounded alike on the machines
    # this test was written on, and do not on an AMD EPYC (AVX2) one (which kernel differs there
    # was not taken apart; the bit-for-bit SAC test above still holds). There the groups differ by at most
    # 4e-9 (reward), 3e-8 (critic) and 7e-8 (actor) after round 1, and the actor's by 1.3e-4
    # after round 3 (the SAC updates amplify rounding); a client's state mixed with another's,
    # or a step missed, differs by far more (the env step counts below must still match).
    close = {"rtol": 1e-3, "atol": 1e-3}
    for x, y in zip(a, b, strict=True):
        assert x.env_steps == y.env_steps
        for name, group in x.get_groups().items():
            for key, v in group.items():
                torch.testing.assert_close(v, y.get_groups([name])[name][key], **close,
                                           msg=lambda m, k=(name, key): f"{k}: {m}")
        torch.testing.assert_close(x.sac.critic_target.ws[0], y.sac.critic_target.ws[0], **close)
        torch.testing.assert_close(x.reward_opt.state_dict()["state"][0]["exp_avg"],
                                   y.reward_opt.state_dict()["state"][0]["exp_avg"], **close)
        assert x.sac.alpha == pytest.approx(y.sac.alpha, rel=1e-6)
        assert (x.sac.alpha != 0.2) == (target_entropy is not None)
    if env_id == "Hopper-v5":
        assert len({lr.env_steps for lr in a}) > 1  # the subsets really differed


def test_lockstep_metrics_are_each_learners_own() -> None:
    config = LearnerConfig(
        irl=ContinuousConfig(env_steps=40, agent_trajectories=2, eval_episodes=1),
        sac=SACConfig(hidden=(16, 16), batch_size=16, start_steps=20))
    shards = [_shard("Pendulum-v1", 3, 1, i, [50]) for i in range(2)]
    together = [federated_learner("Pendulum-v1", [s], config, 3, i) for i, s in enumerate(shards)]
    alone = [federated_learner("Pendulum-v1", [s], config, 3, i) for i, s in enumerate(shards)]
    assert lockstep_local_steps(together, 2) == [run_local_steps(lr, 2) for lr in alone]  # type: ignore[arg-type]


def _state(lr: ContinuousLearner) -> list[torch.Tensor]:
    """Everything a local step changes: the groups, the target critic, the optimisers' moments."""
    groups = [v for g in lr.get_groups().values() for v in g.values()]
    return [*groups, lr.sac.target_flat.data, lr.sac.actor_opt.exp_avg_sq, lr.sac.critic_opt.exp_avg,
            *(s for st in lr.reward_opt.state_dict()["state"].values() for s in st.values())]


@pytest.mark.parametrize(("env_id", "dims", "method", "terminations"), [
    ("Pendulum-v1", (3, 1), "mlirl", "literal"), ("Hopper-v5", (11, 3), "mlirl", "literal"),
    ("Hopper-v5", (11, 3), "gail", "literal"), ("Hopper-v5", (11, 3), "mlirl", "absorbing")])
def test_one_learners_local_step_is_a_lockstep_batch_of_one_bit_for_bit(
        env_id: str, dims: tuple[int, int], method: str, terminations: str) -> None:
    """The daemon runs `ContinuousLearner.local_step` (written for one client, top to bottom);
    `fml simulate` runs irl/lockstep.py. For one learner the two are the same bits, exactly: warm-up
    actions, policy actions, relabelled rewards, updates and agent trajectories alike."""
    config = LearnerConfig(
        irl=ContinuousConfig(env_steps=70, agent_trajectories=3, eval_episodes=1, method=method,
                             terminations=terminations),
        sac=SACConfig(hidden=(32, 32), batch_size=32, start_steps=60))
    shard = _shard(env_id, *dims, 0, [45, 30])
    alone = federated_learner(env_id, [shard], config, 5, 1)
    batch = federated_learner(env_id, [shard], config, 5, 1)
    assert isinstance(alone, ContinuousLearner) and isinstance(batch, ContinuousLearner)
    metrics = [run_local_steps(alone, 1) for _ in range(3)]
    assert metrics == [lockstep_local_steps([batch], 1)[0] for _ in range(3)]
    assert (alone.env_steps, alone.sample_resets) == (batch.env_steps, batch.sample_resets)
    for x, y in zip(_state(alone), _state(batch), strict=True):
        assert torch.equal(x, y)
    alone.train_policy(10)  # the lower level alone, too
    train_policies([batch], 10)
    for x, y in zip(_state(alone), _state(batch), strict=True):
        assert torch.equal(x, y)
