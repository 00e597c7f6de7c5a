"""SAC on a task's TRUE reward with a tier's SAC settings, evaluated along the way.

A diagnostic for the tiers' findings: how far does the lower level alone get at a tier's budget,
and do the transient collapses of the ML-IRL runs on Pendulum-v1 (a swing-up lost for one
evaluation, then found again) come from SAC at these settings, or from the learned reward moving
under it? Same SAC config, budget per client (M x T x env steps) and evaluation spacing
(eval_every rounds x T x env steps; the cpu tier's Pendulum: 5,000 env steps, 5 deterministic
episodes) as the tier's cells of that task.

    .venv/bin/python -m fmlirl.bench.paper.true_reward_curve --task Pendulum-v1 --seeds 0 1 2 \
        --out results/cpu/diagnostics/sac-true-reward-Pendulum-v1.json
    .venv/bin/python -m fmlirl.bench.paper.true_reward_curve --tier mujoco --task Walker2d-v5 \
        --seeds 0 --out results/mujoco/diagnostics/sac-true-reward-Walker2d-v5.json
    .venv/bin/python -m fmlirl.bench.paper.true_reward_curve --tier mujoco --task Walker2d-v5 \
        --seeds 0 --set 'sac.hidden=[128,128]' \
        --out results/mujoco/diagnostics/sac-true-reward-Walker2d-v5-128x128.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from fmlirl.bench.paper.tiers import TIERS, resolve_tier
from fmlirl.bench.provenance import git_state
from fmlirl.common.config import ConfigError
from fmlirl.irl.sac import train_sac


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tier", default="cpu", choices=sorted(TIERS))
    p.add_argument("--task", default="Pendulum-v1")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="as fml bench paper's --set: task.rounds=16, sac.hidden=[128,128], ...")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    torch.set_num_threads(1)
    try:
        budget = resolve_tier(args.tier, args.overrides).task(args.task)
    except ConfigError as e:
        p.error(str(e))
    steps = budget.rounds * budget.local_steps * budget.learner.irl.env_steps
    every = budget.eval_every * budget.local_steps * budget.learner.irl.env_steps
    curves = {}
    t0 = time.perf_counter()
    for seed in args.seeds:
        _, history = train_sac(args.task, steps, budget.learner.sac, seed, eval_every=every,
                               eval_episodes=budget.learner.irl.eval_episodes, progress=False)
        curves[str(seed)] = [{"env_steps": s, "true_return": r} for s, r in history]
        print(seed, [round(r) for _, r in history], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "tier": args.tier, "overrides": args.overrides, "task": args.task,
        "sac": budget.learner.sac.model_dump(mode="json"), "env_steps": steps,
        "eval_every": every, "eval_episodes": budget.learner.irl.eval_episodes,
        "commit": git_state(), "wall_seconds": time.perf_counter() - t0, "curves": curves}, indent=1) + "\n")


if __name__ == "__main__":
    main()
