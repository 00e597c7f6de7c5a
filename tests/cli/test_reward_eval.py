"""``fml reward eval``: the table, the JSON and the PNG; the rank correlation; whether staying
alive pays; the transfer to a fresh SAC; one-line refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from fmlirl.cli.main import main
from fmlirl.cli.reward_cmd import spearman
from fmlirl.common.shards import Shard, bundled_shards, save_shard
from fmlirl.irl.config import ContinuousConfig, LearnerConfig, RunSettings
from fmlirl.irl.continuous import RewardNet
from fmlirl.irl.reward_file import save_reward

HIDDEN = (8, 8)


def reward_file(path: Path, env_id: str, obs_dim: int, act_dim: int, *, bias: float | None = None,
                terminations: str = "literal", seed: int = 0) -> Path:
    """A reward file as a run writes it: a reward MLP of ``HIDDEN`` (random, or the constant
    ``bias`` everywhere)."""
    torch.manual_seed(seed)
    absorbing = terminations == "absorbing"
    net = RewardNet(obs_dim + act_dim, HIDDEN, 10.0, absorbing=absorbing)
    if bias is not None:
        with torch.no_grad():
            last = net.net[-1]
            assert isinstance(last, torch.nn.Linear)
            last.weight.zero_()
            last.bias.fill_(bias)
    config = LearnerConfig(irl=ContinuousConfig(reward_hidden=HIDDEN, terminations=terminations))
    save_reward(path, {k: v.detach().clone() for k, v in net.state_dict().items()},
                RunSettings.of(config, env=env_id), round_=3, model="global")
    return path


def hopper_shard(path: Path, episodes: int = 4) -> Path:
    """Random Hopper-v5 episodes, which fall within tens of steps."""
    env = gym.make("Hopper-v5")
    env.action_space.seed(0)
    rows = []
    for ep in range(episodes):
        o, _ = env.reset(seed=ep)
        obs, act, rew = [], [], []
        while True:
            a = env.action_space.sample()
            obs.append(o)
            act.append(a)
            o, r, term, trunc, _ = env.step(a)
            rew.append(r)
            if term or trunc:
                break
        rows.append((np.array(obs), np.array(act), np.array(rew), term))
    L = max(len(r[0]) for r in rows)
    K = len(rows)
    p_obs, p_act = np.zeros((K, L, 11), np.float32), np.zeros((K, L, 3), np.float32)
    p_rew, ends = np.zeros((K, L), np.float32), np.zeros((K, L), bool)
    lengths = np.array([len(r[0]) for r in rows])
    for k, (o, a, r, term) in enumerate(rows):
        n = len(o)
        p_obs[k, :n], p_act[k, :n], p_rew[k, :n], ends[k, n - 1] = o, a, r, term
    save_shard(path, Shard(p_obs, p_act, lengths, {"env_id": "Hopper-v5", "expertise": "random"},
                           ends, p_rew))
    return path


def evaluated(out: Path) -> dict[str, Any]:
    for name in ("reward_eval.md", "reward_eval.png"):
        assert (out / name).stat().st_size > 0
    result: dict[str, Any] = json.loads((out / "reward_eval.json").read_text())
    return result


def test_table_json_png_on_the_bundled_shards(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    path = reward_file(tmp_path / "reward.safetensors", "Pendulum-v1", 3, 1)
    assert main(["reward", "eval", str(path), "--episodes", "2"]) == 0  # out: the file's directory
    printed = capsys.readouterr().out
    result = evaluated(tmp_path)
    assert printed.startswith("# Reward evaluation") and (tmp_path / "reward_eval.md").read_text() in printed
    rows = result["rows"]
    shards = bundled_shards("Pendulum-v1")
    assert [r["what"].split()[1] for r in rows[: len(shards)]] == [p.name for p in shards]
    assert rows[len(shards)]["what"].startswith("random policy") and rows[len(shards)]["episodes"] == 2
    assert rows[len(shards) + 1]["what"].startswith("falling policy")
    assert result["spearman_n"] == 15 and -1 <= result["spearman"] <= 1
    assert result["transfer"] is None and "does not arise" in result["staying_alive"]
    for r in rows[: len(shards)]:  # the true returns are the shards' stored ones
        assert len(r["learned_returns"]) == len(r["true_returns"]) == 5
    assert "| demonstrations 0_expert.npz (expert) | 5 | 1000 |" in printed


def test_spearman_matches_the_definition() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert spearman(x, x ** 3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    # ties take their mean rank: ranks (0, 1.5, 1.5, 3) against (0, 1, 2, 3)
    expected = np.corrcoef([0, 1.5, 1.5, 3], [0, 1, 2, 3])[0, 1]
    assert spearman(np.array([1, 2, 2, 3.0]), np.array([1, 2, 3, 4.0])) == pytest.approx(expected)
    assert math.isnan(spearman(np.ones(4), x[:4])) and math.isnan(spearman(x[:1], x[:1]))
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 5, 30).astype(float), rng.normal(size=30)
    assert spearman(a, b) == pytest.approx(scipy_stats.spearmanr(a, b).statistic)


@pytest.mark.parametrize(("bias", "terminations", "verdict"), [
    (1.0, "literal", "yes"), (-1.0, "literal", "no"), (-1.0, "absorbing", "yes")])
def test_staying_alive_on_a_task_that_falls(tmp_path: Path, bias: float, terminations: str,
                                            verdict: str) -> None:
    """Hopper's random episodes fall: a reward of +1 per step pays to stay up, -1 pays to fall,
    and -1 against an absorbing state of r_abs = -1.5 pays to stay up again."""
    path = reward_file(tmp_path / "r.safetensors", "Hopper-v5", 11, 3, bias=bias,
                       terminations=terminations)
    if terminations == "absorbing":
        from safetensors.torch import load_file

        from fmlirl.common.tensors import save_tensors
        from fmlirl.irl.reward_file import read_metadata

        tensors = load_file(str(path))
        tensors["absorbing"] = torch.tensor([-1.5])
        doc = read_metadata(path)
        save_tensors(path, tensors, {"fmlirl": json.dumps(doc)})
    shard = hopper_shard(tmp_path / "hopper.npz")
    out = tmp_path / "eval"
    assert main(["reward", "eval", str(path), "--shards", str(shard), "--episodes", "2",
                 "--out", str(out)]) == 0
    result = evaluated(out)
    assert result["staying_alive"].startswith(verdict), result["staying_alive"]
    assert all(r["reward_per_step"] == pytest.approx(bias) for r in result["rows"])
    assert result["rows"][0]["terminated"] == 1.0  # the shard's episodes all fell
    # a constant reward per step ranks by length, as Hopper's alive bonus does the true returns
    assert np.sign(result["spearman"]) == np.sign(bias)


def test_transfer_trains_a_fresh_sac_on_the_reward(tmp_path: Path) -> None:
    path = reward_file(tmp_path / "reward.safetensors", "Pendulum-v1", 3, 1)
    out = tmp_path / "eval"
    assert main(["reward", "eval", str(path), "--episodes", "1", "--transfer", "150",
                 "--sac.start-steps", "50", "--sac.hidden", "8,8", "--sac.batch-size", "32",
                 "--shards", str(bundled_shards("Pendulum-v1")[0]), "--out", str(out)]) == 0
    result = evaluated(out)
    t = result["transfer"]
    assert t["steps"] == 150 and t["env_steps"] == 150 and t["sac"]["hidden"] == [8, 8]
    assert t["sac"]["gamma"] == 0.99 and t["sac"]["batch_size"] == 32  # the reward's gamma
    assert t["true_return_mean"] is not None and t["true_return_mean"] < 0  # Pendulum's costs
    assert result["rows"][-1]["what"].startswith("fresh SAC trained 150 steps")
    assert "Transfer: 150 env steps" in (out / "reward_eval.md").read_text()


def test_refusals_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = reward_file(tmp_path / "reward.safetensors", "Pendulum-v1", 3, 1)
    for argv, part in (
        (["--env", "Hopper-v5"], "do not match"),
        (["--env", "NoSuchEnv-v0"], "NoSuchEnv-v0"),
        (["--shards", str(tmp_path / "missing.npz")], "missing.npz"),
    ):
        assert main(["reward", "eval", str(path), "--out", str(tmp_path / "o"), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and part in err[0], err
    assert main(["reward", "eval", str(tmp_path / "none.safetensors")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.safetensors" in err[0]
