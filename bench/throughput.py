"""`fml bench throughput`: what a local step costs per client when N clients share one process.

For N = 1, 3, 5, 10 clients and each network size, N continuous F-ML-IRL learners on Hopper-v5
(random demonstrations: the cost does not depend on them) run their local steps in lockstep
(:func:`fmlirl.irl.lockstep.lockstep_local_steps`, what `fml simulate` does): every env step
acts for all N in one batched forward pass, every SAC update of the N is one batched update.
Beside it, in the same run and with the same torch threads: stable-baselines3's SAC at the
same sizes as N separate learners, one after another (what N clients in one process cost
without batching), each learning on Hopper-v5's reward for the same env steps.

A local step here is ``--env-steps`` SAC env steps (each with its update) plus one agent
trajectory (``agent_trajectories = 1``) and one reward step. Reported per (size, N): seconds per
local step (all N clients), per-client env steps per second (SAC steps and agent steps), and
SB3's per-client env steps per second. Last line: ``ratio_n5=<seconds per local step at N=5 /
at N=1, 64x64>`` (the goal: at most 2.0). ``--write docs/throughput.md`` puts the table there.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from fmlirl.bench.compression import write_section
from fmlirl.bench.provenance import short_commit
from fmlirl.common.shards import Shard
from fmlirl.irl.config import ContinuousConfig, LearnerConfig
from fmlirl.irl.continuous import ContinuousLearner
from fmlirl.irl.lockstep import lockstep_local_steps
from fmlirl.irl.sac import SACConfig

ENV = "Hopper-v5"
BEGIN, END = "<!-- begin: fml bench throughput -->", "<!-- end: fml bench throughput -->"
SIZES = {"64x64": ((64, 64), 100), "256x256": ((256, 256), 256)}
"""Hidden widths and batch size: the cpu tier's small nets (batch 100) and the paper's 256x256
(batch 256, SB3's default and the size `fml bench sac-speed` times)."""


def _learners(n: int, hidden: tuple[int, ...], batch: int, env_steps: int) -> list[ContinuousLearner]:
    config = LearnerConfig(
        irl=ContinuousConfig(env_steps=env_steps, agent_trajectories=1, eval_episodes=1),
        sac=SACConfig(hidden=hidden, batch_size=batch, start_steps=batch))
    rng = np.random.default_rng(0)
    shard = Shard(rng.normal(size=(4, 1000, 11)).astype(np.float32),
                  rng.uniform(-1, 1, size=(4, 1000, 3)).astype(np.float32),
                  np.full(4, 1000, dtype=np.int64), {"env_id": ENV})
    return [ContinuousLearner(ENV, [shard], config, seed=i, init_seed=0) for i in range(n)]


def time_ours(n: int, hidden: tuple[int, ...], batch: int, env_steps: int, steps: int) -> dict[str, float]:
    """Seconds per lockstep local step of n learners (after one untimed local step that fills
    the buffers past start_steps), and the per-client env steps per second."""
    learners = _learners(n, hidden, batch, env_steps)
    lockstep_local_steps(learners, 1)
    before = [lr.env_steps for lr in learners]
    t0 = time.perf_counter()
    lockstep_local_steps(learners, steps)
    wall = time.perf_counter() - t0
    per_client = float(np.mean([lr.env_steps - b for lr, b in zip(learners, before, strict=True)]))
    return {"seconds_per_local_step": wall / steps, "env_steps_per_s": per_client / wall}


def time_sb3(n: int, hidden: tuple[int, ...], batch: int, env_steps: int) -> float:
    """Per-client env steps per second of n stable-baselines3 SACs learning one after another
    in this process, ``env_steps`` each after ``batch`` warm-up steps (untimed)."""
    from stable_baselines3 import SAC as SB3SAC  # optional extra: stable-baselines3 (fmlirl[bench])

    models = []
    for i in range(n):
        model = SB3SAC("MlpPolicy", gym.make(ENV), policy_kwargs={"net_arch": list(hidden)},
                       batch_size=batch, learning_starts=batch, ent_coef=0.2, learning_rate=1e-3,
                       buffer_size=100_000, device="cpu", seed=i)
        model.learn(total_timesteps=batch + 10)  # past learning_starts: every timed step updates
        models.append(model)
    t0 = time.perf_counter()
    for model in models:
        model.learn(total_timesteps=env_steps, reset_num_timesteps=False)
    return env_steps / (time.perf_counter() - t0)


def run(counts: Sequence[int], sizes: Sequence[str], env_steps: int, steps: int, threads: int,
        sb3: bool) -> list[dict[str, Any]]:
    torch.set_num_threads(threads)
    rows = []
    for size in sizes:
        hidden, batch = SIZES[size]
        for n in counts:
            row: dict[str, Any] = {"size": size, "batch": batch, "clients": n,
                                   **time_ours(n, hidden, batch, env_steps, steps)}
            if sb3:
                row["sb3_env_steps_per_s"] = time_sb3(n, hidden, batch, env_steps)
            rows.append(row)
            print(f"{size} N={n}: {row['seconds_per_local_step']:.3f} s per local step, "
                  f"{row['env_steps_per_s']:.0f} env steps/s per client"
                  + (f", SB3 {row['sb3_env_steps_per_s']:.0f}" if sb3 else ""), flush=True)
    return rows


def ratio_n5(rows: Sequence[dict[str, Any]]) -> float:
    by = {(r["size"], r["clients"]): r["seconds_per_local_step"] for r in rows}
    return float(by[("64x64", 5)] / by[("64x64", 1)])


def table(rows: Sequence[dict[str, Any]], env_steps: int, steps: int, threads: int) -> list[str]:
    lines = [f"Measured at commit {short_commit()} on {platform.processor() or platform.machine()}, "
             f"torch {torch.__version__}, {threads} torch thread(s); a local step = {env_steps} SAC "
             f"env steps + 1 agent trajectory + 1 reward step, {steps} timed local steps per cell.", "",
             "| size (batch) | clients N | s per local step (all N) | vs N = 1 | vs N x (N = 1): "
             "the batch's gain | env steps/s per client (ours, lockstep) | SB3 SAC env steps/s per "
             "client (N separate learners) | ours / SB3 |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    base = {r["size"]: r["seconds_per_local_step"] for r in rows if r["clients"] == 1}
    for r in rows:
        sb3 = r.get("sb3_env_steps_per_s")
        ours = r["env_steps_per_s"]
        ref = "- | -" if sb3 is None else f"{sb3:.0f} | {ours / sb3:.2f}"
        lines.append(f"| {r['size']} ({r['batch']}) | {r['clients']} | {r['seconds_per_local_step']:.3f} | "
                     f"{r['seconds_per_local_step'] / base[r['size']]:.2f} | "
                     f"{r['seconds_per_local_step'] / (r['clients'] * base[r['size']]):.2f} | "
                     f"{ours:.0f} | {ref} |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench throughput", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clients", type=int, nargs="+", default=[1, 3, 5, 10])
    p.add_argument("--sizes", nargs="+", choices=list(SIZES), default=list(SIZES))
    p.add_argument("--env-steps", type=int, default=200, help="SAC env steps per local step")
    p.add_argument("--steps", type=int, default=2, help="timed local steps per cell")
    p.add_argument("--threads", type=int, default=1, help="torch threads (one process per core)")
    p.add_argument("--no-sb3", action="store_true", help="skip the stable-baselines3 reference")
    p.add_argument("--write", type=Path, help="write the table into this Markdown file")
    args = p.parse_args(argv)
    rows = run(args.clients, args.sizes, args.env_steps, args.steps, args.threads, not args.no_sb3)
    lines = table(rows, args.env_steps, args.steps, args.threads)
    print("\n".join(lines))
    if args.write is not None:
        write_section(args.write, lines, BEGIN, END)
    if any(r["size"] == "64x64" for r in rows) and {1, 5} <= {r["clients"] for r in rows}:
        print(f"ratio_n5={ratio_n5(rows):.3f}")
    return 0
