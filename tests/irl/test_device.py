"""``--device`` (irl/device.py): networks, optimisers and the update's buffers on the device;
draws and the replay buffer on the CPU; groups leave on the CPU.

On a CPU-only machine the rule is checked on torch's ``meta`` device: a tensor left on the CPU
among meta tensors raises (as it would among CUDA tensors), so every op of the SAC update, the
batched update and the relabelled reward runs here with its placement checked. Where torch
sees a GPU, the last tests compare cuda against cpu (scripts/gpu_check.sh runs them there).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import Shard
from fmlirl.irl.config import ContinuousConfig, LearnerConfig
from fmlirl.irl.device import (
    CPU,
    DeviceUnavailableError,
    integers,
    normal,
    resolve_device,
    uniform,
    use_device,
)
from fmlirl.irl.factory import federated_learner, make_learner
from fmlirl.irl.sac import SAC, ReplayBuffer, SACConfig
from fmlirl.irl.sac_batched import BatchedSAC

CUDA = torch.cuda.is_available()


@pytest.fixture
def meta() -> Iterator[None]:
    """torch's default device is meta inside the test."""
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(CPU)


def _filled(obs_dim: int, act_dim: int, seed: int) -> ReplayBuffer:
    buf, rng = ReplayBuffer(obs_dim, act_dim, 500), np.random.default_rng(seed)
    for _ in range(200):
        buf.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), float(rng.normal()),
                rng.normal(size=obs_dim), bool(rng.random() < 0.05))
    return buf


def _shard(env_id: str, obs_dim: int, act_dim: int) -> Shard:
    rng = np.random.default_rng(0)
    return Shard(rng.normal(size=(2, 30, obs_dim)).astype(np.float32),
                 rng.uniform(-1, 1, size=(2, 30, act_dim)).astype(np.float32),
                 np.array([30, 20], dtype=np.int64), {"env_id": env_id})


def test_resolve_names_the_cause(monkeypatch: pytest.MonkeyPatch) -> None:
    assert resolve_device("cpu") == CPU
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == CPU
    with pytest.raises(DeviceUnavailableError, match=r"^--device cuda: .*use --device cpu or auto"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="--device must be one of cpu, cuda, auto, got 'tpu'"):
        resolve_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")


def test_cpu_leaves_the_default_device_alone() -> None:
    assert use_device("cpu") == CPU and torch.get_default_device() == CPU


def test_draws_are_the_cpu_generators_whatever_the_default_device(meta: None) -> None:
    g, again = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert normal((2, 3), g).device.type == "meta"
    assert uniform((4,), g).device.type == "meta" and integers(9, (4,), g).device.type == "meta"
    # the generator moved on exactly as the same CPU draws move it
    torch.randn((2, 3), generator=again, device=CPU)
    torch.rand((4,), generator=again, device=CPU)
    torch.randint(9, (4,), generator=again, device=CPU)
    assert torch.equal(g.get_state(), again.get_state())


def test_sac_lives_on_the_device_its_buffer_and_generator_on_the_cpu(meta: None) -> None:
    sac = SAC(11, 3, -np.ones(3), np.ones(3), SACConfig(hidden=(32, 32), batch_size=16), 0)
    tensors = [*sac.actor.parameters(), *sac.critic.parameters(), *sac.critic_target.parameters(),
               *sac.critic.ws, *sac.critic_target.ws, sac.actor_flat.data, sac.critic_flat.grad,
               sac.target_flat.data, sac.actor_opt.exp_avg, sac.critic_opt.exp_avg_sq,
               sac.critic_opt.step_count]
    assert {t.device.type for t in tensors} == {"meta"}
    assert sac.generator.device == CPU
    buf = _filled(11, 3, 0)
    assert buf.sample_rows(16, sac.generator).device == CPU
    batch = buf.sample(16, sac.generator)
    assert batch.obs.device.type == "meta"
    sac.update(batch)  # every op of the update: a CPU tensor among them would raise
    sac.polyak()


def test_the_batched_update_runs_on_the_device(meta: None) -> None:
    cfg = SACConfig(hidden=(16, 16), batch_size=8)
    agents = [SAC(3, 1, -np.ones(1), np.ones(1), cfg, s) for s in range(3)]
    buffers = [_filled(3, 1, s) for s in range(3)]
    rows = torch.stack([b.sample_rows(8, a.generator) for b, a in zip(buffers, agents, strict=True)])
    noise = torch.stack([torch.randn((2, 8, 1), generator=a.generator, device=CPU) for a in agents])
    engine = BatchedSAC()
    engine.update(agents, buffers[0].split(rows.to("meta")), noise.to("meta"))
    assert engine.act(agents, torch.zeros(3, 4, 3), torch.zeros(3, 4, 1)).device.type == "meta"


# (GAIL's and f-IRL's expert states come from a boolean mask, whose size meta cannot know.)
@pytest.mark.parametrize("method", ["mlirl", "bc"])
@pytest.mark.filterwarnings("ignore:for .*copying from a non-meta parameter:UserWarning")
def test_a_learner_builds_on_the_device_and_relabels_there(method: str) -> None:
    cfg = LearnerConfig(irl=ContinuousConfig(env_steps=10, agent_trajectories=1, method=method,
                                             eval_episodes=1),
                        sac=SACConfig(hidden=(16, 16), batch_size=8, start_steps=5))
    shards = [_shard("Pendulum-v1", 3, 1)]
    groups = federated_learner("Pendulum-v1", shards, cfg, 1, 0).get_groups()
    # what leaves a learner is on the CPU (the wire, the aggregation, the checkpoints)
    assert {v.device for g in groups.values() for v in g.values()} == {CPU}
    torch.set_default_device("meta")
    try:
        # its own initial networks (a common init is loaded through CPU copies, which meta lacks)
        _on_meta(make_learner("Pendulum-v1", shards, cfg, 1), groups, method)
    finally:
        torch.set_default_device(CPU)


def _on_meta(learner: Any, groups: Groups, method: str) -> None:
    assert {t.device.type for t in learner.sac.actor.parameters()} == {"meta"}
    learner.set_groups(groups)  # a server's CPU tensors into the device's networks
    if method == "bc":
        return
    assert learner.expert_obs.device.type == "meta"
    for _ in range(10):
        learner.step_env(learner.random_action())
    batch = learner.buffer.sample(8, learner.sac.generator)
    assert learner.policy_reward(batch.obs, batch.act).device.type == "meta"


def test_a_cuda_request_without_one_is_one_line_and_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if CUDA:
        pytest.skip("torch sees a GPU here")
    from fmlirl.cli.main import main as fml_main  # here: the GPU check's machine may lack grpc

    assert fml_main(["simulate", "--env", "Pendulum-v1", "--device", "cuda",
                     "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fml: error: --device cuda: ") and err.count("\n") == 1, err
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(not CUDA, reason="needs a GPU (scripts/gpu_check.sh runs it on one)")
def test_cuda_starts_where_cpu_starts_and_updates_to_float_rounding() -> None:
    states = []
    try:
        for device in ("cpu", "cuda"):
            use_device(device)
            sac = SAC(11, 3, -np.ones(3), np.ones(3), SACConfig(hidden=(64, 64), batch_size=32), 0)
            start = sac.actor_state()
            buf = _filled(11, 3, 0)
            for _ in range(20):
                sac.update(buf.sample(32, sac.generator))
            states.append((start, sac.actor_state(), sac.critic_state()))
            assert {v.device for v in states[-1][1].values()} == {CPU}  # groups leave on the CPU
    finally:
        use_device("cpu")
    (s0, a0, c0), (s1, a1, c1) = states
    assert all(torch.equal(s0[k], s1[k]) for k in s0)
    for k in a0:
        torch.testing.assert_close(a0[k], a1[k], rtol=1e-4, atol=1e-5)
    for k in c0:
        torch.testing.assert_close(c0[k], c1[k], rtol=1e-4, atol=1e-5)


def test_fml_client_refuses_a_cuda_it_does_not_have(capsys: pytest.CaptureFixture[str]) -> None:
    if CUDA:
        pytest.skip("torch sees a GPU here")
    from fmlirl.client.main import main as client_main
    from fmlirl.common.shards import bundled_shards

    shard = bundled_shards("Pendulum-v1")[0]
    assert client_main(["--data", str(shard), "--server", "127.0.0.1:1", "--insecure",
                        "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fml-client: error: --device cuda: ") and err.count("\n") == 1, err
