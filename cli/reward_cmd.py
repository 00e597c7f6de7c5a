"""``fml reward eval``: how a learned reward scores what it should and what it should not.

    fml reward eval REWARD [--env ENV] [--shards A.npz ...] [--transfer STEPS] [--out DIR]

For a continuous reward file (:func:`fmlirl.irl.reward_file.load_reward`): the mean learned
reward per step and the mean learned and true returns of the demonstrations (``--shards``,
default the env's bundled shards), of ``--episodes`` episodes of a uniformly random policy and
of the falling policy the learner's diagnostics use (``irl/reward_falling_step``:
:func:`fmlirl.irl.continuous.falling_states`); whether staying alive pays; the Spearman rank
correlation of the learned with the true returns over the shards' trajectories; and with
``--transfer STEPS`` a fresh SAC trained on the learned reward alone for STEPS env steps (the
learner's own SAC loop, as ``fml bench paper``'s transfer cells run it), its true return
reported. Writes ``reward_eval.md`` (also printed), ``reward_eval.json`` and ``reward_eval.png``
into ``--out`` (default: the reward file's directory).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fmlirl.common.config import ConfigError, add_flags, load_settings, merge_trees
from fmlirl.common.shards import Shard, bundled_shards, load_shard
from fmlirl.irl.presets import DEFAULT_PRESET, Preset, preset_values
from fmlirl.irl.sac import SACConfig

EVAL_FILES = ("reward_eval.md", "reward_eval.json", "reward_eval.png")


class TransferSettings(BaseModel):
    """The fresh SAC of ``--transfer``: the preset's SAC settings for the env, then the flags."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    preset: Preset = Field(DEFAULT_PRESET, description="SAC settings of --transfer for every "
                           "--sac flag not given, as fml simulate's preset gives them for the env "
                           "(gamma: the reward's own)")
    sac: SACConfig = SACConfig()


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True)
    e = sub.add_parser("eval", help="score a learned reward (a Markdown table and a PNG)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("reward", help="a reward file (reward.safetensors of a run)")
    e.add_argument("--env", help="the env to evaluate on (default: the reward's env_id; its "
                   "spaces must match the reward's)")
    e.add_argument("--shards", nargs="+", help="demonstrations to score (default: the env's "
                   "bundled shards)")
    e.add_argument("--transfer", type=int, default=0, metavar="STEPS",
                   help="also train a fresh SAC on the learned reward for STEPS env steps and "
                   "report its true return (default: 0, none)")
    e.add_argument("--episodes", type=int, default=10,
                   help="episodes of the random policy and of the transferred SAC (default 10)")
    e.add_argument("--seed", type=int, default=0, help="seed of the transfer's SAC (default 0)")
    e.add_argument("--out", help="directory of reward_eval.md/.json/.png (default: the "
                   "reward file's directory)")
    add_flags(e, TransferSettings)
    e.set_defaults(func=run)


@dataclass
class Row:
    """One line of the table: what was scored and how the reward and the env scored it."""

    what: str
    episodes: int
    steps: int
    reward_per_step: float
    learned_return: float | None = None
    true_return: float | None = None
    true_return_std: float | None = None
    terminated: float | None = None
    learned_returns: list[float] = field(default_factory=list)
    true_returns: list[float] = field(default_factory=list)
    label: str = ""
    """A short name for the plot."""


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (ties get their average rank); nan where undefined (fewer
    than 2 points, or one side constant)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 2 or len(x) != len(y):
        return math.nan
    rx, ry = _ranks(x), _ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return math.nan
    return float(np.corrcoef(rx, ry)[0, 1])


def _ranks(v: np.ndarray) -> np.ndarray:
    order = np.argsort(v, kind="stable")
    ranks = np.empty(len(v), dtype=np.float64)
    ranks[order] = np.arange(len(v), dtype=np.float64)
    for value in np.unique(v):  # ties: the mean of their ranks
        tie = v == value
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks


def _rollouts(env_id: str, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int,
              reward: Any) -> Row | None:
    """``episodes`` episodes of ``act`` (obs -> env action) from the env seeds seed, seed + 1,
    ...; their learned and true returns (None for no episodes)."""
    import gymnasium as gym

    if episodes < 1:
        return None
    env = gym.make(env_id)
    learned, true, steps, terminated, per_step = [], [], 0, 0, []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            o_rows, a_rows, total, done = [], [], 0.0, False
            while not done:
                o = np.ravel(obs)
                a = np.asarray(act(o))
                o_rows.append(o)
                a_rows.append(np.ravel(a))
                obs, r, term, trunc, _ = env.step(a)
                total += float(r)
                done = term or trunc
            terminated += int(term)
            r_learned = reward.reward(np.array(o_rows, dtype=np.float32), np.array(a_rows))
            per_step.append(r_learned)
            learned.append(float(r_learned.sum()))
            true.append(total)
            steps += len(o_rows)
    finally:
        env.close()
    return Row("", episodes, steps, float(np.concatenate(per_step).mean()),
               float(np.mean(learned)), float(np.mean(true)), float(np.std(true)),
               terminated / episodes, learned, true)


def _shard_row(shard: Shard, reward: Any) -> Row:
    r = reward.reward(shard.observations, shard.actions) * shard.mask()
    learned = r.sum(axis=1).astype(np.float64)
    true = ((shard.rewards * shard.mask()).sum(axis=1).astype(np.float64)
            if shard.rewards is not None else None)
    name = Path(shard.path).name + (f" ({shard.meta['expertise']})" if "expertise" in shard.meta else "")
    term = None
    if shard.terminals is not None:
        last = shard.terminals[np.arange(shard.num_trajectories), shard.lengths - 1]
        term = float(last.mean())
    return Row(f"demonstrations {name}", shard.num_trajectories, shard.num_steps,
               float(r.sum() / shard.num_steps), float(learned.mean()),
               None if true is None else float(true.mean()),
               None if true is None else float(true.std()), term,
               learned.tolist(), [] if true is None else true.tolist(), Path(shard.path).stem)


def _verdict(demo: float | None, falling: float, threshold: float, absorbing: bool,
             terminations: bool, env_id: str) -> str:
    """Whether staying alive pays under the learned reward, from the per-step rewards."""
    if not terminations:
        return (f"no episode here terminated ({env_id} ends only at its time limit, as far as "
                "these episodes show): whether falling pays does not arise")
    base = (f"r_abs = {threshold:.3f}, what a step in the absorbing state after a fall earns"
            if absorbing else "0, what a step after a fall earns (the sum stops there)")
    if falling > threshold:
        return (f"yes: even a falling policy's states earn {falling:.3f} per step, more than "
                f"{base}: every step survived adds")
    if demo is not None and demo < threshold:
        return (f"no: even the demonstrations' states earn {demo:.3f} per step, less than {base}: "
                "ending an episode early pays")
    shown = f"{demo:.3f}" if demo is not None else "n/a"
    return (f"only where the agent is good: the demonstrations' states earn {shown} per step, "
            f"a falling policy's {falling:.3f}, against {base}")


def evaluate_reward(reward_path: str | Path, env_id: str | None, shard_paths: list[str] | None,
                    transfer: int, episodes: int, seed: int,
                    transfer_sac: TransferSettings | None = None) -> dict[str, Any]:
    """The evaluation ``fml reward eval`` reports, as a JSON-able dict."""
    import gymnasium as gym
    import torch

    from fmlirl.bench.paper.tiers import TRANSFER_SEED
    from fmlirl.irl.config import ContinuousConfig, LearnerConfig
    from fmlirl.irl.continuous import (
        EVAL_SEED,
        FALLING_EPISODES,
        ContinuousLearner,
        falling_states,
    )
    from fmlirl.irl.factory import make_learner, space_spec
    from fmlirl.irl.reward_file import REWARD_NET_METHODS, RewardSpaceError, load_reward
    from fmlirl.irl.sac import SAC

    try:
        lr = load_reward(reward_path)
    except (ValueError, FileNotFoundError) as e:  # RewardFileError is a ValueError
        raise ConfigError(str(e)) from None
    if lr.kind != "continuous":
        raise ConfigError(f"{reward_path}: a finite reward ({lr.env_id}); fml reward eval scores "
                          "continuous rewards (a finite one is its table: "
                          "fmlirl.load_reward(path).table)")
    env_id = env_id or lr.env_id
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        raise ConfigError(f"--env {env_id!r} is not a known environment ({e})") from None
    try:
        lr.check_spaces(env.observation_space, env.action_space, env_id)
    except RewardSpaceError as e:
        raise ConfigError(str(e)) from None
    finally:
        env.close()
    md = lr.metadata
    spec = space_spec(env_id)
    paths = [Path(p) for p in shard_paths] if shard_paths else bundled_shards(env_id)
    shards = [load_shard(p, spec) for p in paths]
    rows: list[Row] = [_shard_row(s, lr) for s in shards]

    random_row = _rollouts(env_id, _random_policy(env_id, EVAL_SEED), episodes, EVAL_SEED, lr)
    if random_row is not None:
        random_row.what = "random policy (uniform actions, whole episodes)"
        random_row.label = "random policy"
        rows.append(random_row)
    helper = SAC(lr.obs_dim, lr.act_dim, lr.low, lr.high, SACConfig(hidden=(1,)), 0)
    f_obs, f_act = falling_states(env_id, helper)
    r_fall = lr.reward(f_obs.numpy(), helper.to_env(f_act.numpy().astype(np.float64)))
    falling = Row("falling policy (the learner's irl/reward_falling_step states)", FALLING_EPISODES,
                  len(r_fall), float(np.mean(r_fall)), label="falling policy")
    rows.append(falling)

    transfer_out: dict[str, Any] | None = None
    if transfer > 0:
        if not shards:
            raise ConfigError(f"--transfer builds the learner's SAC, which needs demonstrations: "
                              f"none bundled for {env_id}, give --shards")
        ts = transfer_sac or TransferSettings()
        given = ts.sac.model_dump(exclude_unset=True)
        sac_cfg = SACConfig.model_validate(merge_trees(
            {**preset_values(ts.preset, env_id).get("sac", {}), "gamma": lr.gamma}, given))
        net = md["network"]
        irl: dict[str, Any]
        if net["type"] == "mlp":
            method = "mlirl"
            irl = {"method": "mlirl", "reward_input": md["input"],
                   "reward_hidden": tuple(net["hidden"]), "reward_clamp": float(net["clamp"]),
                   "terminations": md["terminations"]}
        else:
            method = "gail"
            irl = {"method": "gail", "disc_hidden": int(net["hidden"]),
                   "gail_reward": net["output"], "gail_reward_scale": float(net["scale"])}
        assert method == "gail" or md["method"] in REWARD_NET_METHODS
        irl["eval_episodes"] = max(episodes, 1)
        config = LearnerConfig(irl=ContinuousConfig(**irl), sac=sac_cfg)
        sac_seed = TRANSFER_SEED + seed
        learner = make_learner(env_id, shards, config, sac_seed)
        assert isinstance(learner, ContinuousLearner)
        learner.set_groups({"reward": {k: v.detach().clone().to(torch.float32)
                                       for k, v in lr.module.state_dict().items()}})
        learner.train_policy(transfer)  # SAC steps on the learned reward only, no reward step
        sac = learner.sac
        row = _rollouts(env_id, lambda o: sac.to_env(sac.act(o, deterministic=True)), episodes,
                        EVAL_SEED, lr)
        if row is not None:
            row.what = f"fresh SAC trained {transfer} steps on the learned reward"
            row.label = f"SAC on it ({transfer} steps)"
            rows.append(row)
        transfer_out = {"steps": transfer, "seed": sac_seed, "env_steps": learner.env_steps,
                        "sac": sac_cfg.model_dump(mode="json"),
                        "true_return_mean": None if row is None else row.true_return,
                        "true_return_std": None if row is None else row.true_return_std}

    learned = [x for r in rows[: len(shards)] for x in r.learned_returns]
    true = [x for r in rows[: len(shards)] for x in r.true_returns]
    rho = spearman(np.array(learned), np.array(true)) if len(true) == len(learned) else math.nan
    absorbing = lr.r_abs is not None
    threshold = float(lr.r_abs) if lr.r_abs is not None else 0.0
    demo_steps = sum(r.steps for r in rows[: len(shards)])
    demo = (sum(r.reward_per_step * r.steps for r in rows[: len(shards)]) / demo_steps
            if demo_steps else None)
    terminations = any((r.terminated or 0) > 0 for r in rows)
    return {
        "reward": str(reward_path), "env_id": env_id, "reward_env_id": lr.env_id,
        "method": md.get("method"), "input": md.get("input"),
        "terminations": md.get("terminations"), "r_abs": lr.r_abs,
        "provenance": md.get("provenance", {}),
        "rows": [asdict(r) for r in rows], "demonstrations": len(shards),
        "spearman": None if math.isnan(rho) else rho, "spearman_n": len(true),
        "staying_alive": _verdict(demo, falling.reward_per_step, threshold, absorbing,
                                  terminations, env_id),
        "transfer": transfer_out,
    }


def _random_policy(env_id: str, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    import gymnasium as gym

    env = gym.make(env_id)
    space = env.action_space
    env.close()
    space.seed(seed)
    return lambda _obs: np.asarray(space.sample())


def _num(v: float | None, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def markdown(result: dict[str, Any]) -> str:
    """The evaluation as Markdown: a heading, what the reward is, the table, the verdicts."""
    prov = result["provenance"]
    lines = [f"# Reward evaluation: {result['reward']}", "",
             f"Reward: {result['method']} on {result['reward_env_id']} (input {result['input']}, "
             f"terminations {result['terminations']}"
             + (f", r_abs {result['r_abs']:.3f}" if result["r_abs"] is not None else "")
             + f"; {prov.get('model', '?')} model after round {prov.get('round', '?')}, "
             f"aggregate {prov.get('aggregate', '?')}); evaluated on {result['env_id']}.", "",
             "| scored | episodes | steps | learned reward per step | learned return | true return "
             "| terminated |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        true = _num(r["true_return"], 1) + (f" ± {r['true_return_std']:.1f}"
                                            if r["true_return_std"] is not None else "")
        lines.append(f"| {r['what']} | {r['episodes'] or '—'} | {r['steps']} | "
                     f"{r['reward_per_step']:.4f} | {_num(r['learned_return'], 2)} | {true} | "
                     f"{_num(r['terminated'], 2)} |")
    rho = result["spearman"]
    lines += ["", f"Spearman rank correlation of the learned with the true returns over the "
              f"{result['spearman_n']} demonstrations' trajectories: "
              + (f"**{rho:.3f}**" if rho is not None else "n/a (fewer than 2 trajectories with "
                 "true rewards, or one side constant)") + ".",
              "", f"Does staying alive pay? {result['staying_alive']}.", "",
              "Learned returns are the sums of r(s_t, a_t) over each episode's steps (the "
              "absorbing state after a fall is not counted); true returns are the env's own, "
              "undiscounted (for demonstrations, from the shard's stored rewards). The random "
              "policy and the transferred SAC (deterministic actions) run from the learners' "
              "fixed evaluation seeds."]
    t = result["transfer"]
    if t is not None:
        lines += ["", f"Transfer: {t['steps']} env steps of SAC (seed {t['seed']}, hidden "
                  f"{t['sac']['hidden']}, start_steps {t['sac']['start_steps']}) on the learned "
                  f"reward alone; true return {_num(t['true_return_mean'], 1)}."]
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], path: Path) -> None:
    """Left: learned against true return per trajectory; right: learned reward per step."""
    from fmlirl.common.plots import plt  # matplotlib, headless (Agg), as the repo's other plots

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.4))
    markers = iter("os^vD<>phX*")
    for r in result["rows"]:
        if r["true_returns"]:
            ax.scatter(r["true_returns"], r["learned_returns"], s=22, marker=next(markers, "o"),
                       label=r["label"], alpha=0.8)
    rho = result["spearman"]
    ax.set_xlabel("true return")
    ax.set_ylabel("learned return")
    ax.set_title(f"{result['env_id']}: Spearman {rho:.3f} over the demonstrations"
                 if rho is not None else f"{result['env_id']}: learned vs true return")
    ax.legend(fontsize=6)
    names = [r["label"] for r in result["rows"]]
    values = [r["reward_per_step"] for r in result["rows"]]
    bx.barh(range(len(values)), values, color="tab:blue")
    bx.set_yticks(range(len(values)), names, fontsize=8)
    bx.invert_yaxis()
    base = result["r_abs"] if result["r_abs"] is not None else 0.0
    bx.axvline(base, color="tab:red", ls="--", lw=1,
               label="r_abs (absorbing)" if result["r_abs"] is not None else "0")
    bx.set_xlabel("learned reward per step")
    bx.set_title("does staying alive pay?")
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    ts = load_settings(TransferSettings, args)
    if args.transfer < 0 or args.episodes < 0:
        raise ConfigError("--transfer and --episodes must be >= 0")
    result = evaluate_reward(args.reward, args.env, args.shards, args.transfer, args.episodes,
                             args.seed, ts)
    out = Path(args.out) if args.out else Path(args.reward).parent
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(result)
    (out / EVAL_FILES[0]).write_text(text)
    (out / EVAL_FILES[1]).write_text(json.dumps(result, indent=1) + "\n")
    plot(result, out / EVAL_FILES[2])
    print(text, end="")
    print(f"written: {', '.join(str(out / f) for f in EVAL_FILES)}")
    return 0
