"""Expert demonstrations at several expertise levels (non-iid clients, the paper's Data 1-7).

Finite MDPs need no training: the expert of level beta is the soft-optimal policy of beta times
the true reward (a Boltzmann temperature of 1/beta), so a larger beta is a more skilled expert.
Continuous tasks: a SAC agent trained on the true reward, with checkpoints along the way; each
checkpoint is an expertise level.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from fmlirl.common.shards import Shard, save_shard
from fmlirl.common.tensors import save_tensors
from fmlirl.irl import soft
from fmlirl.irl.continuous import random_policy_return
from fmlirl.irl.finite import default_gamma
from fmlirl.irl.mdp import GRIDWORLD_ID, TINY_GRIDWORLD_ID, FiniteMDP, make_mdp
from fmlirl.irl.sac import SAC, SACConfig, evaluate, train_sac

# Expertise levels per finite env: (name, beta), best first; trajectory length per env.
FINITE_LEVELS: dict[str, tuple[tuple[str, float], ...]] = {
    GRIDWORLD_ID: (("expert", 50.0), ("medium", 8.0), ("novice", 3.0)),
    TINY_GRIDWORLD_ID: (("expert", 50.0), ("medium", 8.0), ("novice", 3.0)),
    "FrozenLake8x8-v1": (("expert", 1000.0), ("medium", 300.0), ("novice", 100.0)),
}
FINITE_LENGTH = {GRIDWORLD_ID: 60, TINY_GRIDWORLD_ID: 60, "FrozenLake8x8-v1": 600}


def finite_expert_shards(env_id: str, out_dir: Path, trajectories: int = 5,
                         length: int | None = None, seed: int = 0,
                         levels: Sequence[tuple[str, float]] | None = None) -> list[Path]:
    """Write one shard per expertise level; return their paths (best level first)."""
    mdp = make_mdp(env_id)
    gamma = default_gamma(env_id)
    length = length or FINITE_LENGTH.get(env_id, 100)
    levels = levels or finite_levels(env_id)
    rng = np.random.default_rng(seed)
    paths = []
    for i, (name, beta) in enumerate(levels):
        shard = finite_level_shard(mdp, i, name, beta, gamma, trajectories, length, rng,
                                   f"seed {seed}")
        path = out_dir / f"{i}_{name}.npz"
        save_shard(path, shard)
        paths.append(path)
    (out_dir / "experts.json").write_text(json.dumps(
        [json.loads(json.dumps(_meta(p))) for p in paths], indent=2) + "\n")
    return paths


def finite_levels(env_id: str) -> tuple[tuple[str, float], ...]:
    """The expertise levels (name, beta) of a finite env, best first."""
    return FINITE_LEVELS.get(env_id) or (("expert", 100.0), ("medium", 20.0), ("novice", 5.0))


def finite_level_shard(mdp: FiniteMDP, level: int, name: str, beta: float, gamma: float,
                       trajectories: int, length: int, rng: np.random.Generator,
                       source: str) -> Shard:
    """``trajectories`` demonstrations of ``length`` steps by the expert of level ``beta``: the
    soft-optimal policy of beta x the true reward under discount ``gamma``."""
    policy = soft.boltzmann_policy(soft.soft_optimal_q(mdp.P, beta * mdp.R, gamma))
    states, actions = mdp.sample_trajectories(policy, trajectories, length, rng)
    meta: dict[str, Any] = {
        "env_id": mdp.env_id, "expertise": name, "level": level, "beta": beta, "gamma": gamma,
        "mean_return": soft.policy_return(mdp.P, mdp.R, policy, mdp.eta, gamma),
        "return_kind": "exact discounted return of the expert policy",
        "source": f"soft-optimal policy of {beta} x true reward, {source}",
    }
    return Shard(states, actions, np.full(trajectories, length, dtype=np.int64), meta,
                 rewards=mdp.R[states, actions].astype(np.float32))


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
    run = _train_and_score(env_id, steps, seed, eval_every, sac_config)
    sac, checkpoints, scores, random_return = run.sac, run.checkpoints, run.scores, run.random_return
    best = max(scores, key=lambda h: h[1])
    scale = best[1] - random_return
    ckpt_dir = out_dir / "checkpoints"
    paths = []
    env = gym.make(env_id)
    max_len = length or _episode_length(env)
    for i, (name, frac) in enumerate(CONTINUOUS_LEVELS):
        step, score = min(scores, key=lambda h: abs(h[1] - (random_return + frac * scale)))
        sac.load_actor(checkpoints[step])
        save_tensors(ckpt_dir / f"{i}_{name}_step{step}.safetensors", checkpoints[step],
                     {"env_id": env_id, "step": str(step), "eval_return": f"{score:.3f}"})
        obs, act, rew, term, lengths = rollouts(env, sac, trajectories, max_len,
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
        [*(_meta(p) for p in paths), {"training_curve": run.history, "checkpoint_scores": scores}],
        indent=2) + "\n")
    return paths


@dataclass
class _ScoredRun:
    """One SAC run on the true reward: its actor checkpoints, each re-scored on 20 episodes."""

    sac: Any
    history: list[tuple[int, float]]
    checkpoints: dict[int, Any]
    scores: list[tuple[int, float]]
    random_return: float
    train_seconds: float
    score_seconds: float


def _train_and_score(env_id: str, steps: int, seed: int, eval_every: int,
                     sac_config: Any, score_episodes: int = 20) -> _ScoredRun:
    """Train SAC, keep the actor every ``eval_every`` steps, and score every checkpoint again on
    ``score_episodes`` fresh deterministic episodes (env seeds seed + 50_000, ...)."""
    config = sac_config or SACConfig()
    checkpoints: dict[int, dict[str, torch.Tensor]] = {}

    def keep(step: int, sac: SAC) -> None:
        if step % eval_every == 0:
            checkpoints[step] = sac.actor_state()

    t0 = time.perf_counter()
    sac, history = train_sac(env_id, steps, config, seed, eval_every=eval_every,
                             eval_episodes=5, callback=keep)
    t1 = time.perf_counter()
    # The training curve's 5-episode scores are noisy; score every checkpoint again on 20
    # fresh episodes before choosing levels, so that the levels come out in order.
    scores: list[tuple[int, float]] = []
    for step, state in sorted(checkpoints.items()):
        sac.load_actor(state)
        scores.append((step, float(np.mean(evaluate(env_id, sac, score_episodes, seed + 50_000)))))
    random_return = random_policy_return(env_id, episodes=20, seed=seed)
    return _ScoredRun(sac, history, checkpoints, scores, random_return, t1 - t0,
                      time.perf_counter() - t1)


def _episode_length(env: Any) -> int:
    """The env's time limit (its full episode), 1000 where it declares none."""
    spec_len = env.spec.max_episode_steps if env.spec is not None else None
    return int(spec_len or 1000)


def level_fractions(levels: int, lowest: float = 0.4) -> list[float]:
    """``levels`` target fractions of (best - random), evenly spaced from 1.0 down to ``lowest``,
    best first (5 levels: 1.0, 0.85, 0.7, 0.55, 0.4)."""
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    if not 0.0 < lowest <= 1.0:
        raise ValueError(f"the lowest fraction must be in (0, 1], got {lowest}")
    if levels == 1:
        return [1.0]
    return [round(1.0 - (1.0 - lowest) * k / (levels - 1), 4) for k in range(levels)]


def pick_levels(scores: Sequence[tuple[int, float]], floor: float,
                fractions: Sequence[float], min_gap: float = 0.02) -> list[tuple[int, float]]:
    """One distinct checkpoint per target fraction, best first, with strictly falling scores.

    Level k takes the checkpoint nearest ``floor + fractions[k] * (best - floor)`` among those
    scoring at least ``min_gap * (best - floor)`` below level k-1 and above the floor (the
    random policy's return, or the worst checkpoint's); the first level (fraction 1.0) is the
    best checkpoint. Raises ``ValueError`` if some level has no such checkpoint (train longer
    or checkpoint more often).
    """
    best = max(scores, key=lambda h: h[1])
    scale = best[1] - floor
    if scale <= 0:
        raise ValueError(f"no checkpoint beats the floor ({floor:.1f}): train longer")
    chosen: list[tuple[int, float]] = []
    ceiling = float("inf")
    for frac in fractions:
        target = floor + frac * scale
        pool = [h for h in scores if h[1] < ceiling and h[1] > floor + min_gap * scale]
        if not pool:
            raise ValueError(f"no checkpoint left for the level at fraction {frac} (scores "
                             f"{[round(h[1], 1) for h in scores]}): train longer or checkpoint "
                             "more often")
        pick = min(pool, key=lambda h: abs(h[1] - target))
        chosen.append(pick)
        ceiling = pick[1] - min_gap * scale
    return chosen


PAPER_FRESH_SEED = 70_000
"""Env seeds (seed + 70_000, ...) of the 20 fresh episodes reported for every paper level:
disjoint from training (seed), training evaluation (seed + 10_000) and selection (seed + 50_000)."""


def paper_expert_shards(env_id: str, out_dir: Path, levels: int = 5, trajectories: int = 8,
                        length: int | None = None, steps: int = 30_000, seed: int = 0,
                        eval_every: int = 2000, sac_config: Any = None, lowest: float = 0.4,
                        floor: str = "random", score_episodes: int = 20,
                        keep_checkpoints: bool = True) -> list[Path]:
    """The reproduction data of one continuous task: ``levels`` SAC agents of falling skill
    (the paper's Data 1-7), a pool of ``trajectories`` full-length trajectories each.

    Writes ``level{k}_{frac}.npz`` (k = 1 is the best), ``experts.json`` (every level's
    checkpoint step and true return, mean ± std over the pool and over 20 fresh deterministic
    episodes, plus the run's budget, wall times and curve), ``experts.md`` (the table) and, with
    ``keep_checkpoints``, the chosen actors under ``checkpoints/``. Checkpoints are scored on
    ``score_episodes`` episodes (env seeds seed + 50_000, ...) to choose the levels. Returns the
    shard paths, best first. The fractions are of (best - floor); ``floor`` is ``"random"`` (uniform random
    actions' return) or ``"worst"`` (the worst checkpoint's score: for tasks such as Reacher,
    where doing nothing already beats random actions' control cost by far). Every level's pool
    starts from the same initial states (env seeds 100_000 + 10_000 * seed + j), so that the
    levels' returns compare pair by pair.
    """
    if not 1 <= trajectories <= 1000:
        raise ValueError(f"trajectories must be in [1, 1000], got {trajectories}")
    if score_episodes < 1:
        raise ValueError(f"score_episodes must be >= 1, got {score_episodes}")
    if floor not in ("random", "worst"):
        raise ValueError(f"floor must be 'random' or 'worst', got {floor!r}")
    config = sac_config or SACConfig()
    fractions = level_fractions(levels, lowest)
    run = _train_and_score(env_id, steps, seed, eval_every, config, score_episodes)
    floor_value = run.random_return if floor == "random" else min(s for _, s in run.scores)
    chosen = pick_levels(run.scores, floor_value, fractions)
    sac = run.sac
    env = gym.make(env_id)
    max_len = length or _episode_length(env)
    paths: list[Path] = []
    rows: list[dict[str, Any]] = []
    try:
        for k, (frac, (step, score)) in enumerate(zip(fractions, chosen, strict=True), start=1):
            stem = f"level{k}_{frac:.2f}"
            sac.load_actor(run.checkpoints[step])
            obs, act, rew, term, lengths = rollouts(
                env, sac, trajectories, max_len, seed=100_000 + 10_000 * seed)
            pool = rew.sum(axis=1).astype(np.float64)
            fresh = np.asarray(evaluate(env_id, sac, 20, seed + PAPER_FRESH_SEED), np.float64)
            meta: dict[str, Any] = {
                "env_id": env_id, "expertise": f"level{k}", "level": k, "target_fraction": frac,
                "checkpoint_step": step, "checkpoint_eval_return": score,
                "mean_return": float(pool.mean()), "std_return": float(pool.std()),
                "fresh_return_mean": float(fresh.mean()), "fresh_return_std": float(fresh.std()),
                "random_return": run.random_return,
                "return_kind": "mean undiscounted true return of the shard's trajectories",
                "source": f"SAC on the true reward, {steps} steps, hidden {list(config.hidden)}, "
                          f"seed {seed}, deterministic actions",
            }
            path = out_dir / f"{stem}.npz"
            save_shard(path, Shard(obs, act, lengths, meta, terminals=term, rewards=rew))
            if keep_checkpoints:
                save_tensors(out_dir / "checkpoints" / f"{stem}_step{step}.safetensors",
                             run.checkpoints[step],
                             {"env_id": env_id, "step": str(step), "eval_return": f"{score:.3f}"})
            paths.append(path)
            rows.append(_meta(path))
    finally:
        env.close()
    pool_means = [r["mean_return"] for r in rows]
    fresh_means = [r["fresh_return_mean"] for r in rows]
    report: dict[str, Any] = {
        "env_id": env_id, "levels": rows,
        "ordered": {"pool": _falling(pool_means), "fresh": _falling(fresh_means),
                    "above_random": bool(min(fresh_means) > run.random_return)},
        "random_return": run.random_return, "floor": floor, "floor_return": floor_value,
        "trajectories": trajectories, "length": max_len, "score_episodes": score_episodes,
        "sac_steps": steps, "eval_every": eval_every, "seed": seed,
        "sac_config": config.model_dump(mode="json"),
        "train_seconds": run.train_seconds, "score_seconds": run.score_seconds,
        "training_curve": run.history, "checkpoint_scores": run.scores,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "experts.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "experts.md").write_text(experts_table(report))
    return paths


def _falling(values: Sequence[float]) -> bool:
    return all(a > b for a, b in itertools.pairwise(values))


def experts_table(report: dict[str, Any]) -> str:
    """The Markdown table of one task's levels (the paper's unpublished Table II)."""
    cfg = report["sac_config"]
    lines = [
        f"# {report['env_id']}: expert levels",
        "",
        f"One SAC run on the true reward: {report['sac_steps']} env steps, hidden "
        f"{'x'.join(str(h) for h in cfg['hidden'])}, batch {cfg['batch_size']}, seed "
        f"{report['seed']}; a checkpoint every {report['eval_every']} steps, each scored on "
        f"{report['score_episodes']} episodes. Training took {report['train_seconds']:.0f} s, scoring "
        f"{report['score_seconds']:.0f} s (1 CPU thread).",
        "",
        f"Returns are undiscounted true returns of the deterministic (mean) action; pool: the "
        f"shard's {report['trajectories']} trajectories of {report['length']} steps; fresh: 20 "
        f"new episodes (env seeds seed + {PAPER_FRESH_SEED}, ...).",
        "",
        "Target fraction: of (best - floor), the floor being "
        + ("the random policy's return" if report["floor"] == "random" else
           f"the worst checkpoint's score ({report['floor_return']:.1f})")
        + "; each level is the checkpoint scoring nearest its target, below the level above.",
        "",
        "| level | file | target fraction | checkpoint step | pool return | fresh return |",
        "|---|---|---|---|---|---|",
    ]
    for r in report["levels"]:
        lines.append(f"| {r['level']} | `{r['file']}` | {r['target_fraction']:.2f} | "
                     f"{r['checkpoint_step']} | {r['mean_return']:.1f} ± {r['std_return']:.1f} | "
                     f"{r['fresh_return_mean']:.1f} ± {r['fresh_return_std']:.1f} |")
    lines.append(f"| random | | {'0.00' if report['floor'] == 'random' else ''} | | | "
                 f"{report['random_return']:.1f} (mean of 20) |")
    ordered = report["ordered"]
    lines += ["", f"Levels strictly ordered: pool {ordered['pool']}, fresh {ordered['fresh']}; "
              f"every level above random: {ordered['above_random']}.", ""]
    return "\n".join(lines)


def rollouts(env: Any, sac: Any, n: int, max_len: int, seed: int
             ) -> tuple[np.ndarray, ...]:
    """``n`` episodes of ``sac``'s deterministic (mean) action from the reset seeds ``seed``,
    ``seed + 1``, ...: (obs, env actions, rewards, terminals, lengths), padded to ``max_len``."""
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
