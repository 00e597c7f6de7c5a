"""The self-describing reward file (irl/reward_file.py): every writer's file loads with
``fmlirl.load_reward`` and evaluates as the learner does; ``RewardWrapper`` and the
imitation-style ``RewardFn`` put it into gymnasium and stable-baselines3."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors import safe_open
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

import fmlirl
from fmlirl.common.shards import Shard, bundled_shards, load_shard
from fmlirl.common.tensors import load_tensors, save_tensors
from fmlirl.irl.config import ContinuousConfig, FiniteConfig, LearnerConfig, RunSettings
from fmlirl.irl.factory import make_learner, space_spec
from fmlirl.irl.federation import simulate
from fmlirl.irl.finite import FiniteLearner
from fmlirl.irl.reward_file import (
    METADATA_KEY,
    RewardFileError,
    RewardSpaceError,
    read_metadata,
    save_reward,
)
from fmlirl.irl.sac import SACConfig
from fmlirl.server.checkpoint import write_outputs

PENDULUM = "Pendulum-v1"
TINY = LearnerConfig(
    irl=ContinuousConfig(env_steps=120, agent_trajectories=2, eval_episodes=1, horizon=50,
                         reward_hidden=(8, 8)),
    sac=SACConfig(hidden=(16, 16), batch_size=32, start_steps=60),
)


def fake_shard(seed: int, K: int = 2, L: int = 50) -> Shard:
    rng = np.random.default_rng(seed)
    return Shard(rng.normal(size=(K, L, 3)).astype(np.float32),
                 rng.uniform(-2, 2, size=(K, L, 1)).astype(np.float32),
                 np.full(K, L, dtype=np.int64), {"env_id": PENDULUM, "mean_return": -150.0})


def tiny(**irl: Any) -> LearnerConfig:
    return LearnerConfig.model_validate({**TINY.model_dump(), "irl": {
        **TINY.irl.model_dump(exclude={"reward_input"}), **irl}})


def saved(tmp_path: Path, learner: Any, config: LearnerConfig, env: str = PENDULUM,
          name: str = "reward.safetensors", **run: Any) -> Path:
    settings = RunSettings.of(config, env=env, **run)
    path = tmp_path / name
    save_reward(path, learner.reward_state(), settings, round_=7, model="global")
    return path


def batch(n: int = 32, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    act = rng.uniform(-2.5, 2.5, size=(n, 1)).astype(np.float32)  # beyond the bounds: clipped
    return obs, act


@pytest.mark.parametrize("method,irl", [("mlirl", {}), ("mlirl", {"reward_input": "s"}),
                                        ("fkl", {}), ("gail", {})])
def test_continuous_reward_evaluates_as_the_learner(tmp_path: Path, method: str,
                                                    irl: dict[str, Any]) -> None:
    config = tiny(method=method, **irl)
    learner = make_learner(PENDULUM, [fake_shard(0)], config, seed=1)
    with torch.no_grad():  # a reward that is not the initialisation
        if method != "gail":
            for p in learner.reward_net.parameters():  # type: ignore[attr-defined]
                p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(3)))
    path = saved(tmp_path, learner, config)
    reward = fmlirl.load_reward(path)
    obs, act = batch()
    want = learner.reward_of(torch.from_numpy(obs),  # type: ignore[attr-defined]
                             torch.from_numpy(learner.sac.from_env(act)).float())  # type: ignore[attr-defined]
    got = reward.reward(obs, act)
    assert isinstance(got, np.ndarray) and got.shape == (32,) and got.dtype == np.float32
    np.testing.assert_allclose(got, want.detach().numpy(), rtol=1e-6, atol=1e-6)
    t = reward.reward(torch.from_numpy(obs), torch.from_numpy(act))
    assert isinstance(t, torch.Tensor)
    np.testing.assert_array_equal(t.numpy(), got)
    # any leading shape, and a single row
    np.testing.assert_array_equal(reward.reward(obs.reshape(4, 8, 3), act.reshape(4, 8, 1)),
                                  got.reshape(4, 8))
    md = reward.metadata
    assert (md["kind"], md["env_id"], md["method"], md["obs_dim"], md["act_dim"]) == (
        "continuous", PENDULUM, method, 3, 1)
    assert md["action_low"] == [-2.0] and md["action_high"] == [2.0]
    assert md["provenance"]["round"] == 7 and md["provenance"]["model"] == "global"
    assert md["input"] == ("s" if method in ("fkl", "gail") or irl else "sa")
    if method != "gail":
        assert md["network"] == {"type": "mlp", "hidden": [8, 8], "activation": "relu",
                                 "clamp": 10.0}
    # the file's tensors are the reward group, unchanged
    assert set(load_tensors(path)) == set(learner.reward_state())


def test_absorbing_reward_carries_r_abs(tmp_path: Path) -> None:
    config = tiny(terminations="absorbing")
    learner = make_learner(PENDULUM, [fake_shard(0)], config, seed=1)
    with torch.no_grad():
        learner.reward_net.absorbing.fill_(-0.5)  # type: ignore[attr-defined]
    reward = fmlirl.load_reward(saved(tmp_path, learner, config))
    assert reward.metadata["terminations"] == "absorbing"
    assert "absorbing" in load_tensors(reward.path)
    assert reward.r_abs == -0.5
    gamma = config.sac.gamma
    assert reward.absorbing_value() == pytest.approx(-0.5 * gamma / (1 - gamma))


def test_an_absorbing_input_reward_loads_with_its_r_abs(tmp_path: Path) -> None:
    """irl.absorbing_reward = input: the file says so (network.absorbing), and its r_abs is the
    net's output at the absorbing input, as the learner computes it."""
    config = tiny(terminations="absorbing", absorbing_reward="input")
    learner = make_learner(PENDULUM, [fake_shard(0)], config, seed=1)
    with torch.no_grad():
        learner.reward_net.absorbing.normal_()  # type: ignore[attr-defined]
    reward = fmlirl.load_reward(saved(tmp_path, learner, config))
    assert reward.metadata["network"]["absorbing"] == "input"
    assert reward.r_abs == pytest.approx(float(learner.reward_net.absorbing_reward().detach()))  # type: ignore[operator]


def test_simulate_writes_self_describing_rewards(tmp_path: Path) -> None:
    """``fml simulate``'s files: the global reward, and each client's where it is not
    averaged; the learning is what it was (the file is written after it)."""
    shards = [fake_shard(0), fake_shard(1)]
    settings = RunSettings.of(TINY, env=PENDULUM, rounds=1, local_steps=1, aggregate="none")
    summary = simulate(settings, shards, tmp_path / "run", progress=False).summary
    r0 = fmlirl.load_reward(tmp_path / "run" / "reward.safetensors")
    r1 = fmlirl.load_reward(tmp_path / "run" / "reward_client1.safetensors")
    run_id = summary["run_id"]  # the run's id, in its summary and in each of its reward files
    assert isinstance(run_id, str) and len(run_id) == 32
    assert r0.metadata["provenance"] == {"run_id": run_id, "round": 1, "aggregate": "none",
                                         "model": "client 0", "seed": 0, "preset": "none",
                                         "weighting": "uniform"}
    assert r1.metadata["provenance"]["model"] == "client 1"
    assert r1.metadata["provenance"]["run_id"] == run_id
    with safe_open(str(r0.path), framework="pt") as f:  # the keys older readers used stay
        assert {k: v for k, v in (f.metadata() or {}).items() if k != METADATA_KEY} == {
            "env_id": PENDULUM, "aggregate": "none"}


def test_server_outputs_write_the_same_file(tmp_path: Path) -> None:
    """write_outputs (fml-server's, and so the demo's) saves through the same writer."""
    learner = make_learner(PENDULUM, [fake_shard(0)], TINY, seed=1)
    settings = RunSettings.of(TINY, env=PENDULUM, rounds=3)
    write_outputs(tmp_path, {"env": PENDULUM}, learner.reward_state(), settings, 3,
                  space_spec(PENDULUM), run_id="r1")
    reward = fmlirl.load_reward(tmp_path / "reward.safetensors")
    assert reward.metadata["provenance"]["round"] == 3
    assert reward.metadata["provenance"]["run_id"] == "r1"
    assert reward.metadata["provenance"]["model"] == "global"
    assert json.loads((tmp_path / "summary.json").read_text()) == {"env": PENDULUM}
    simulated = tmp_path / "sim.safetensors"
    save_reward(simulated, learner.reward_state(), settings, round_=3, model="global", run_id="r1")
    assert read_metadata(simulated) == reward.metadata


@pytest.mark.parametrize("env_id", ["FrozenLake8x8-v1", "fmlirl/Gridworld-v0"])
@pytest.mark.parametrize("kind", ["tabular", "state", "linear"])
def test_finite_reward_evaluates_as_the_learner(tmp_path: Path, env_id: str, kind: str) -> None:
    shards = [load_shard(p, space_spec(env_id)) for p in bundled_shards(env_id)[:1]]
    config = LearnerConfig(finite=FiniteConfig(reward=kind))
    learner = FiniteLearner(env_id, shards, config.finite, seed=0)
    for _ in range(3):
        learner.local_step()
    reward = fmlirl.load_reward(saved(tmp_path, learner, config, env=env_id), kind="finite")
    S, A = learner.mdp.n_states, learner.mdp.n_actions
    s, a = np.meshgrid(np.arange(S), np.arange(A), indexing="ij")
    np.testing.assert_allclose(reward.reward(s, a), learner.reward(), rtol=0, atol=1e-12)
    got = reward.reward(torch.tensor([0, 1]), torch.tensor([1, 0]))
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
    md = reward.metadata
    assert (md["kind"], md["reward"], md["n_states"], md["n_actions"], md["gamma"]) == (
        "finite", kind, S, A, learner.gamma)
    with pytest.raises(ValueError, match="states must be in"):
        reward.reward(np.array([S]), np.array([0]))


def test_finite_wrapper_on_frozenlake(tmp_path: Path) -> None:
    env_id = "FrozenLake8x8-v1"
    shards = [load_shard(p, space_spec(env_id)) for p in bundled_shards(env_id)[:1]]
    learner = FiniteLearner(env_id, shards, FiniteConfig(), seed=0)
    learner.local_step()
    env = fmlirl.RewardWrapper(gym.make(env_id), saved(tmp_path, learner, LearnerConfig(),
                                                       env=env_id))
    obs, _ = env.reset(seed=0)
    for t in range(20):
        action = t % 4
        nxt, r, terminated, truncated, info = env.step(action)
        assert r == pytest.approx(learner.reward()[obs, action], abs=1e-12)
        assert "original_reward" in info
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()


def test_wrapper_replaces_the_reward_of_the_step(tmp_path: Path) -> None:
    learner = make_learner(PENDULUM, [fake_shard(0)], TINY, seed=1)
    reward = fmlirl.load_reward(saved(tmp_path, learner, TINY))
    env = fmlirl.RewardWrapper(gym.make(PENDULUM), reward)
    raw = gym.make(PENDULUM)
    obs, _ = env.reset(seed=5)
    raw.reset(seed=5)
    for t in range(10):
        action = np.array([np.sin(t)], dtype=np.float32) * 2
        nxt, r, *_, info = env.step(action)
        _, r_raw, *_ = raw.step(action)
        assert r == pytest.approx(float(reward.reward(obs[None], action[None])[0]))
        assert info["original_reward"] == r_raw
        obs = nxt
    with pytest.raises(RewardSpaceError, match=r"MountainCarContinuous-v0.*Pendulum-v1") as e:
        fmlirl.RewardWrapper(gym.make("MountainCarContinuous-v0"), reward)
    assert str(reward.path) in str(e.value)
    with pytest.raises(RewardSpaceError):  # other action bounds
        rescaled = gym.wrappers.RescaleAction(gym.make(PENDULUM), np.float32(-1), np.float32(1))
        fmlirl.RewardWrapper(rescaled, reward)


class LearnedRewardVecEnv(VecEnvWrapper):
    """imitation's RewardVecEnvWrapper in a nutshell: each step's rewards are
    reward_fn(obs before the step, actions, next obs, dones)."""

    def __init__(self, venv: VecEnv, reward_fn: Any) -> None:
        super().__init__(venv)
        self.reward_fn = reward_fn
        self._obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def reset(self) -> Any:
        self._obs = self.venv.reset()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        obs, rews, dones, infos = self.venv.step_wait()
        next_obs = obs.copy()
        for i, info in enumerate(infos):  # the observation the episode ended in
            if dones[i] and "terminal_observation" in info:
                next_obs[i] = info["terminal_observation"]
        assert self._obs is not None
        rewards = self.reward_fn(self._obs, self._actions, next_obs, dones)
        for i, info in enumerate(infos):
            info["original_reward"] = rews[i]
        self._obs = obs
        return obs, rewards, dones, infos


def test_reward_fn_in_a_vec_env_and_sb3_sac(tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    learner = make_learner(PENDULUM, [fake_shard(0)], TINY, seed=1)
    reward = fmlirl.load_reward(saved(tmp_path, learner, TINY))
    obs, act = batch(4)
    r = reward.reward_fn(obs, act, obs, np.zeros(4, dtype=bool))
    assert r.shape == (4,) and r.dtype == np.float32
    np.testing.assert_array_equal(reward(obs, act, obs, np.zeros(4, dtype=bool)), r)

    venv = LearnedRewardVecEnv(DummyVecEnv([lambda: gym.make(PENDULUM)] * 2), reward.reward_fn)
    venv.seed(0)
    o = venv.reset()
    for _ in range(5):
        a = np.random.default_rng(0).uniform(-2, 2, size=(2, 1)).astype(np.float32)
        o2, rews, _, infos = venv.step(a)
        np.testing.assert_allclose(rews, reward.reward(o, a), rtol=1e-6)
        assert all("original_reward" in i for i in infos)
        o = o2

    env = fmlirl.RewardWrapper(gym.make(PENDULUM), reward)
    model = SAC("MlpPolicy", env, learning_starts=100, batch_size=32, buffer_size=1000,
                policy_kwargs={"net_arch": [16, 16]}, seed=0, device="cpu")
    model.learn(total_timesteps=300)
    assert model.num_timesteps == 300


def test_refused_files(tmp_path: Path) -> None:
    learner = make_learner(PENDULUM, [fake_shard(0)], TINY, seed=1)
    old = tmp_path / "old.safetensors"  # what runs wrote before format 1
    save_tensors(old, learner.reward_state(), {"env_id": PENDULUM, "aggregate": "dual"})
    with pytest.raises(RewardFileError, match=r"old\.safetensors.*no 'fmlirl' metadata"):
        fmlirl.load_reward(old)
    assert issubclass(RewardFileError, ValueError)

    good = saved(tmp_path, learner, TINY)
    with pytest.raises(RewardFileError, match=r"a continuous reward .*not a finite one"):
        fmlirl.load_reward(good, kind="finite")

    def rewritten(name: str, tensors: dict[str, torch.Tensor], **change: Any) -> Path:
        doc = {**read_metadata(good), **change}
        path = tmp_path / name
        save_tensors(path, tensors, {METADATA_KEY: json.dumps(doc)})
        return path

    tensors = load_tensors(good)
    with pytest.raises(RewardFileError, match=r"future\.safetensors.*version 2"):
        fmlirl.load_reward(rewritten("future.safetensors", tensors, version=2))
    wider = {**read_metadata(good)["network"], "hidden": [16, 8]}
    with pytest.raises(RewardFileError, match=r"wider\.safetensors: tensors .* do not match"):
        fmlirl.load_reward(rewritten("wider.safetensors", tensors, network=wider))
    with pytest.raises(RewardFileError, match=r"extra\.safetensors: tensors"):
        fmlirl.load_reward(rewritten("extra.safetensors", {**tensors, "x": torch.zeros(1)}))
    bc = RunSettings.of(tiny(method="bc"), env=PENDULUM)
    save_reward(tmp_path / "bc.safetensors", {}, bc, round_=1, model="global")
    with pytest.raises(RewardFileError, match=r"bc\.safetensors: method 'bc' learns no reward"):
        fmlirl.load_reward(tmp_path / "bc.safetensors")
    with pytest.raises(FileNotFoundError, match="no such reward file"):
        fmlirl.load_reward(tmp_path / "missing.safetensors")
    with pytest.raises(RewardFileError, match="not a safetensors"):
        (tmp_path / "junk.safetensors").write_bytes(b"\x80\x04junk")
        fmlirl.load_reward(tmp_path / "junk.safetensors")


def test_import_fmlirl_stays_cheap() -> None:
    """The API is loaded on first use (fml-client --help must not import torch)."""
    assert fmlirl.RewardWrapper.__module__ == "fmlirl.irl.reward_file"
    code = ("import sys, fmlirl; assert 'torch' not in sys.modules; "
            "assert {'load_reward', 'LearnedReward', 'RewardWrapper'} <= set(dir(fmlirl))")
    subprocess.run([sys.executable, "-c", code], check=True)
