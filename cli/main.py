"""``fml``: simulate, experts, inspect, import, export, reward, demo, credentials, bench.

    fml simulate [--env ENV] [--preset cpu|paper|none] [--shards A.npz B.npz ...] [--rounds M]
                 [--local-steps T] [--aggregate dual|q_only|reward_only|none|centralized]
                 [--seed S] [--out DIR]
    fml experts --env ENV [--out DIR] [--levels N --trajectories P --length T]
    fml inspect FILE [--check-env]
    fml data list [--env ENV]
    fml import minari DATASET | imitation PATH | arrays EPISODES.npz [--env ENV] [--out SHARD.npz]
    fml export minari SHARD --out DIR
    fml reward eval REWARD [--env ENV] [--shards ...] [--transfer STEPS] [--out DIR]
    fml demo [--env Pendulum-v1]
    fml credentials init|revoke|show --out DIR
    fml bench sac-speed | finite | pendulum | poison | paper | theorem1 | load | compression | throughput
              | privacy
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

import torch
from gymnasium import error as gym_error
from pydantic import BaseModel, ConfigDict, Field

from fmlirl.bench.attacks import AttackConfig, Poisoner
from fmlirl.cli import credentials, data_cmd, demo, reward_cmd
from fmlirl.common.config import ConfigError, add_flags, load_settings
from fmlirl.common.shards import ShardError, bundled_envs, bundled_shards, load_shard, summary
from fmlirl.common.tensorboard import TensorBoardSink
from fmlirl.irl.config import RunSettings
from fmlirl.irl.device import DeviceName, use_device
from fmlirl.irl.experts import continuous_expert_shards, finite_expert_shards, paper_expert_shards
from fmlirl.irl.factory import is_finite, space_spec
from fmlirl.irl.federation import simulate
from fmlirl.irl.presets import LEARNER_SECTIONS, preset_paths
from fmlirl.irl.presets import epilog as presets_epilog
from fmlirl.irl.sac import SACConfig

BENCHMARKS: dict[str, str] = {
    "sac-speed": "fmlirl.bench.sac_speed:main",
    "finite": "fmlirl.bench.federation:finite",
    "pendulum": "fmlirl.bench.federation:pendulum",
    "poison": "fmlirl.bench.poison:main",
    "paper": "fmlirl.bench.paper.cli:main",
    "theorem1": "fmlirl.bench.theorem1.cli:main",
    "load": "fmlirl.bench.load:main",
    "compression": "fmlirl.bench.compression:main",
    "privacy": "fmlirl.bench.privacy:main",
    "throughput": "fmlirl.bench.throughput:main",
    "device": "fmlirl.bench.device_check:main",
}
"""``fml bench NAME ARGS...`` -> the ``module:function`` called with ARGS; the module is imported
only when its benchmark runs (start-up: they pull in matplotlib, stable-baselines3, the paper's
tables; ``fml --help`` stays fast)."""


class SimulateSettings(RunSettings):
    """An in-process run of Algorithm 1: the run's settings plus where its data and outputs are."""

    shards: tuple[str, ...] = Field((), description="client shards; default: the env's "
                                   "bundled shards (fmlirl.data)")
    attack: AttackConfig = Field(AttackConfig(), description="experiment only: clients that send "
                                 "poisoned updates (scale, sign_flip, random)")
    out: str = Field("", description="run directory; default runs/<env>-<aggregate>[-<method>]-s<seed>")
    threads: int = Field(1, ge=1, description="torch intra-op threads (small nets run fastest "
                         "on one; the clients of a simulation share the cores anyway)")
    device: DeviceName = Field("cpu", description="where SAC, the reward nets and the batched "
                               "learner compute: cpu, cuda, or auto (cuda if torch sees one); "
                               "random draws and the replay buffer stay on the CPU (irl/device.py)")
    tensorboard: str = Field("", description="also write each round's row as TensorBoard scalars "
                             "into this directory (the tensorboard extra); default: off")


class ExpertSettings(BaseModel):
    """SAC settings of the expert trainer (continuous tasks)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    sac: SACConfig = SACConfig()


def data_dir(env_id: str) -> Path:
    return Path("data") / env_id


def _simulate(args: argparse.Namespace) -> int:
    from fmlirl.common.plots import convergence_plot  # start-up: matplotlib, ~0.7 s on fml --help

    settings = load_settings(SimulateSettings, args, args.config)
    torch.set_num_threads(settings.threads)
    use_device(settings.device)  # DeviceUnavailableError is a ConfigError: one line, exit 2
    shard_paths = [Path(p) for p in (args.shards or settings.shards)]
    if not shard_paths:
        shard_paths = bundled_shards(settings.env)
        if not shard_paths:
            raise ConfigError(f"no shards given and none bundled for {settings.env} (make them "
                              f"with: fml experts --env {settings.env}, then pass --shards)")
    spec_env = space_spec(settings.env)
    shards = [load_shard(p, spec_env) for p in shard_paths]
    method = "" if settings.irl.method == "mlirl" else f"-{settings.irl.method}"
    out = Path(settings.out or f"runs/{settings.env.replace('/', '_')}-{settings.aggregate.value}"
                               f"{method}-s{settings.seed}")
    run = RunSettings.model_validate(settings.model_dump(include=set(RunSettings.model_fields)))
    transforms = [Poisoner(settings.attack, settings.seed)] if settings.attack.active() else []
    sink = None
    if settings.tensorboard:
        sink = TensorBoardSink(settings.tensorboard)
    try:
        result, history = simulate(run, shards, out, transforms=transforms, on_round=sink)
    finally:
        if sink is not None:
            sink.close()
    convergence_plot(history, result, out / "convergence.png")
    print(json.dumps({k: result[k] for k in ("preset", "true_return_mean", "true_return_per_client",
                                             "expert_return_per_client", "random_return",
                                             "wall_seconds")}, indent=2))
    print(f"run directory: {out}")
    return 0


def _experts(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else data_dir(args.env)
    if is_finite(args.env) and args.levels is not None:
        raise ConfigError("--levels (the paper layout) is for continuous tasks; finite MDPs "
                          "take their levels from FINITE_LEVELS")
    if is_finite(args.env):
        paths = finite_expert_shards(args.env, out, trajectories=args.trajectories or 5,
                                     length=args.length, seed=args.seed)
    elif args.levels is not None:
        sac = load_settings(ExpertSettings, args).sac
        out = Path(args.out) if args.out else Path("data") / "paper" / args.env
        try:
            paths = paper_expert_shards(args.env, out, levels=args.levels,
                                        trajectories=args.trajectories or 8, length=args.length,
                                        steps=args.steps, seed=args.seed,
                                        eval_every=args.eval_every, sac_config=sac,
                                        lowest=args.lowest_fraction, floor=args.floor,
                                        score_episodes=args.score_episodes,
                                        keep_checkpoints=not args.no_checkpoints)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        print((out / "experts.md").read_text())
    else:
        sac = load_settings(ExpertSettings, args).sac
        paths = continuous_expert_shards(args.env, out, steps=args.steps,
                                         trajectories=args.trajectories or 5,
                                         length=args.length, seed=args.seed,
                                         eval_every=args.eval_every, sac_config=sac)
    for p in paths:
        print(summary(load_shard(p)), end="\n\n")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    shard = load_shard(args.file)
    if args.check_env:
        env_id = shard.meta["env_id"]
        try:
            space = space_spec(env_id)
        except (gym_error.Error, ValueError) as e:  # as fml-client says it: one line, exit 2
            raise ShardError(args.file, "meta", f"env_id {env_id!r} is not a known environment "
                             f"({e})") from None
        load_shard(args.file, space)
    print(summary(shard))
    return 0


def _data_list(args: argparse.Namespace) -> int:
    """The shards installed with the package, where they are (from a wheel too) and what is in
    each: what ``fml demo --env`` and ``fml-client --data`` can use without a checkout."""
    envs = [args.env] if args.env else bundled_envs()
    if args.env and not bundled_shards(args.env):
        raise ConfigError(f"no bundled shards for --env {args.env!r}; bundled: {', '.join(bundled_envs())}")
    print("| env | shard | trajectories | steps | expert's mean return | path |")
    print("|---|---|---|---|---|---|")
    for env_id in envs:
        for path in bundled_shards(env_id):
            shard = load_shard(path)
            ret = shard.meta.get("mean_return")
            print(f"| {env_id} | {path.name} | {shard.num_trajectories} | {shard.num_steps} | "
                  f"{'-' if ret is None else f'{float(ret):.4g}'} | {path} |")
    return 0


def _bench(args: argparse.Namespace) -> int:
    if args.what not in BENCHMARKS:
        raise ConfigError(f"unknown benchmark {args.what!r}")
    module, function = BENCHMARKS[args.what].split(":")
    return int(getattr(importlib.import_module(module), function)(args.rest))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fml", description="Federated maximum-likelihood IRL")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="run Algorithm 1 in one process", epilog=presets_epilog(),
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    sim.add_argument("--config", help="TOML file with the same keys as the flags")
    sim.add_argument("--shards", nargs="+", help="client shards (one client each)")
    add_flags(sim, SimulateSettings, skip=("shards",), preset_paths=preset_paths(),
              advanced=LEARNER_SECTIONS)
    sim.set_defaults(func=_simulate)

    ex = sub.add_parser("experts", help="make demonstration shards at several expertise levels")
    ex.add_argument("--env", required=True)
    ex.add_argument("--out", help="directory (default data/<env>)")
    ex.add_argument("--trajectories", type=int, help="trajectories per shard")
    ex.add_argument("--length", type=int, help="trajectory length")
    ex.add_argument("--steps", type=int, default=30_000, help="SAC training steps (continuous)")
    ex.add_argument("--seed", type=int, default=0)
    ex.add_argument("--eval-every", type=int, default=1000,
                    help="SAC steps between checkpoints (continuous)")
    ex.add_argument("--levels", type=int,
                    help="paper layout (continuous): this many SAC levels, target fractions of "
                         "(best - floor) from 1.0 down to --lowest-fraction, written as "
                         "data/paper/<env>/level{k}_{frac}.npz + experts.json + experts.md; "
                         "--trajectories defaults to 8 and --length to the full episode")
    ex.add_argument("--lowest-fraction", type=float, default=0.4,
                    help="the lowest level's target fraction (with --levels)")
    ex.add_argument("--floor", choices=["random", "worst"], default="random",
                    help="with --levels: the fractions are of (best - floor), the floor being "
                         "the random policy's return or the worst checkpoint's score")
    ex.add_argument("--score-episodes", type=int, default=20,
                    help="with --levels: episodes that score each checkpoint to choose the levels")
    ex.add_argument("--no-checkpoints", action="store_true",
                    help="with --levels: do not keep the chosen actors' weights")
    add_flags(ex, ExpertSettings)
    ex.set_defaults(func=_experts)

    ins = sub.add_parser("inspect", help="print a shard's summary or its error")
    ins.add_argument("file")
    ins.add_argument("--check-env", action="store_true",
                     help="also check it against its environment's spaces")
    ins.set_defaults(func=_inspect)

    data = sub.add_parser("data", help="the demonstration shards installed with the package")
    data_sub = data.add_subparsers(dest="data_command", required=True)
    lst = data_sub.add_parser("list", help="every bundled shard: env, size, expert return, path")
    lst.add_argument("--env", help="only this env's shards")
    lst.set_defaults(func=_data_list)

    imp = sub.add_parser("import", help="demonstrations from Minari, imitation or npz arrays "
                         "into a shard (checked against its env; docs/data.md)")
    data_cmd.add_import_arguments(imp)

    exp = sub.add_parser("export", help="a shard as a Minari dataset")
    data_cmd.add_export_arguments(exp)

    rew = sub.add_parser("reward", help="a learned reward: score it on demonstrations, random and "
                         "falling policies, and a fresh SAC (docs/reward.md)")
    reward_cmd.add_arguments(rew)

    d = sub.add_parser("demo", help="server + one client process per bundled shard, over gRPC")
    demo.add_arguments(d)
    d.set_defaults(func=demo.run)

    c = sub.add_parser("credentials", help="certificates, tokens and the client registry of a "
                       "deployment (TLS, mutual TLS)")
    credentials.add_arguments(c)

    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument("what", choices=list(BENCHMARKS))
    b.add_argument("rest", nargs=argparse.REMAINDER)
    b.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ShardError, ConfigError) as e:
        print(f"fml: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
