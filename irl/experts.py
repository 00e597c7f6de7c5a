"""Expert demonstrations at several expertise levels (non-iid clients, the paper's Data 1-7).

Finite MDPs need no training: the expert of level beta is the soft-optimal policy of beta times
the true reward (a Boltzmann temperature of 1/beta), so a larger beta is a more skilled expert.
Continuous tasks: a SAC agent trained on the true reward, with checkpoints along the way; each
checkpoint is an expertise level.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fmlirl.common.shards import Shard, save_shard
from fmlirl.irl import soft
from fmlirl.irl.finite import default_gamma
from fmlirl.irl.mdp import GRIDWORLD_ID, make_mdp

# Expertise levels per finite env: (name, beta), best first; trajectory length per env.
FINITE_LEVELS: dict[str, tuple[tuple[str, float], ...]] = {
    GRIDWORLD_ID: (("expert", 50.0), ("medium", 8.0), ("novice", 3.0)),
    "FrozenLake8x8-v1": (("expert", 1000.0), ("medium", 300.0), ("novice", 100.0)),
}
FINITE_LENGTH = {GRIDWORLD_ID: 60, "FrozenLake8x8-v1": 600}


def finite_expert_shards(env_id: str, out_dir: Path, trajectories: int = 5,
                         length: int | None = None, seed: int = 0,
                         levels: Sequence[tuple[str, float]] | None = None) -> list[Path]:
    """Write one shard per expertise level; return their paths (best level first)."""
    mdp = make_mdp(env_id)
    gamma = default_gamma(env_id)
    length = length or FINITE_LENGTH.get(env_id, 100)
    levels = levels or FINITE_LEVELS.get(env_id) or (("expert", 100.0), ("medium", 20.0),
                                                     ("novice", 5.0))
    rng = np.random.default_rng(seed)
    paths = []
    for i, (name, beta) in enumerate(levels):
        policy = soft.boltzmann_policy(soft.soft_value_iteration(mdp.P, beta * mdp.R, gamma))
        states, actions = mdp.sample_trajectories(policy, trajectories, length, rng)
        meta: dict[str, Any] = {
            "env_id": env_id, "expertise": name, "level": i, "beta": beta, "gamma": gamma,
            "mean_return": soft.policy_return(mdp.P, mdp.R, policy, mdp.eta, gamma),
            "return_kind": "exact discounted return of the expert policy",
            "source": f"soft-optimal policy of {beta} x true reward, seed {seed}",
        }
        shard = Shard(states, actions, np.full(trajectories, length, dtype=np.int64), meta,
                      rewards=mdp.R[states, actions].astype(np.float32))
        path = out_dir / f"{i}_{name}.npz"
        save_shard(path, shard)
        paths.append(path)
    (out_dir / "experts.json").write_text(json.dumps(
        [json.loads(json.dumps(_meta(p))) for p in paths], indent=2) + "\n")
    return paths


def _meta(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        meta: dict[str, Any] = json.loads(str(z["meta"]))
    meta["file"] = path.name
    return meta


# Continuous levels: fractions of the best checkpoint's score over random, best first.
CONTINUOUS_LEVELS = (("expert", 1.0), ("medium", 0.75), ("novice", 0.5))


def continuous_expert_shards(env_id: str, out_dir: Path, steps: int = 30_000,
                             trajectories: int = 5, length: int | None = None, seed: int = 0,
                             eval_every: int = 2000, sac_config: Any = None) -> list[Path]:
    """Train SAC on the true reward, keep a checkpoint at every evaluation, and write one shard
    per expertise level from the checkpoint whose score is nearest the level's fraction of
    (best - random). Demonstrations use the deterministic (mean) action."""
    import gymnasium as gym
    import torch

    from fmlirl.common.tensors import save_tensors
    from fmlirl.irl.continuous import random_policy_return
    from fmlirl.irl.sac import SAC, SACConfig, evaluate, train_sac

    config = sac_config or SACConfig()
    checkpoints: dict[int, dict[str, torch.Tensor]] = {}

    def keep(step: int, sac: SAC) -> None:
        if step % eval_every == 0:
            checkpoints[step] = sac.actor_state()

    sac, history = train_sac(env_id, steps, config, seed, eval_every=eval_every,
                             eval_episodes=5, callback=keep)
    # The training curve's 5-episode scores are noisy; score every checkpoint again on 20
    # fresh episodes before choosing levels, so that the levels come out in order.
    scores: list[tuple[int, float]] = []
    for step, state in sorted(checkpoints.items()):
        sac.load_actor(state)
        scores.append((step, float(np.mean(evaluate(env_id, sac, 20, seed + 50_000)))))
    random_return = random_policy_return(env_id, episodes=20, seed=seed)
    best = max(scores, key=lambda h: h[1])
    scale = best[1] - random_return
    ckpt_dir = out_dir / "checkpoints"
    paths = []
    env = gym.make(env_id)
    spec_len = env.spec.max_episode_steps if env.spec is not None else None
    max_len = length or int(spec_len or 1000)
    for i, (name, frac) in enumerate(CONTINUOUS_LEVELS):
        step, score = min(scores, key=lambda h: abs(h[1] - (random_return + frac * scale)))
        sac.load_actor(checkpoints[step])
        save_tensors(ckpt_dir / f"{i}_{name}_step{step}.safetensors", checkpoints[step],
                     {"env_id": env_id, "step": str(step), "eval_return": f"{score:.3f}"})
        obs, act, rew, term, lengths = _rollouts(env, sac, trajectories, max_len,
                                                 seed=seed * 100 + 10 * i)
        meta: dict[str, Any] = {
            "env_id": env_id, "expertise": name, "level": i, "target_fraction": frac,
            "checkpoint_step": step, "checkpoint_eval_return": score,
            "mean_return": float((rew.sum(axis=1)).mean()),
            "random_return": random_return,
            "return_kind": "mean undiscounted true return of the shard's trajectories",
            "source": f"SAC on the true reward, {steps} steps, seed {seed}, deterministic actions",
        }
        path = out_dir / f"{i}_{name}.npz"
        save_shard(path, Shard(obs, act, lengths, meta, terminals=term, rewards=rew))
        paths.append(path)
    env.close()
    (out_dir / "experts.json").write_text(json.dumps(
        [*(_meta(p) for p in paths), {"training_curve": history, "checkpoint_scores": scores}],
        indent=2) + "\n")
    return paths


def _rollouts(env: Any, sac: Any, n: int, max_len: int, seed: int
              ) -> tuple[np.ndarray, ...]:
    obs_dim, act_dim = sac.obs_dim, sac.act_dim
    obs = np.zeros((n, max_len, obs_dim), np.float32)
    act = np.zeros((n, max_len, act_dim), np.float32)
    rew = np.zeros((n, max_len), np.float32)
    term = np.zeros((n, max_len), bool)
    lengths = np.zeros(n, np.int64)
    for k in range(n):
        o = np.ravel(env.reset(seed=seed + k)[0])
        for t in range(max_len):
            a_env = sac.to_env(sac.act(o, deterministic=True))
            obs[k, t], act[k, t] = o, a_env
            o, r, terminated, truncated, _ = env.step(a_env)
            o = np.ravel(o)
            rew[k, t], term[k, t] = r, terminated
            lengths[k] = t + 1
            if terminated or truncated:
                break
    return obs, act, rew, term, lengths
