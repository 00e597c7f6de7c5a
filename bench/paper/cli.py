"""``fml bench paper``: the paper's evaluation (Section V: Table I/II, Figures 2-4) and a reward
transfer, as resumable cells.

    fml bench paper --tier quick|cpu|paper --exp table1|fig2|fig3|fig4|transfer|all
                    [--tasks ...] [--seeds ...] [--methods ...] [--clients ...] [--lengths ...]
                    [--set KEY=VALUE --variant NAME] [--cells-dir DIR] [--out DIR] [--dry-run]

Tiers and their cells: :mod:`.tiers`; running and storing cells: :mod:`.cells`; the dry run's
cost model: :mod:`.cost`; the reports, computed from the cell files alone: :mod:`.report`.
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
import time
from pathlib import Path

import torch

from fmlirl.bench.paper.cells import data_status, run_cells
from fmlirl.bench.paper.cost import dry_run
from fmlirl.bench.paper.report import write_reports
from fmlirl.bench.paper.tiers import EXPERIMENTS, METHODS, TIERS, Cell, exp_cells, resolve_tier
from fmlirl.common.config import ConfigError
from fmlirl.irl.device import DEVICES, use_device

RESULTS = "results"
"""The results store (repository only, not in the wheel): every cell file and its run's work folder."""
REPORTS = "docs/results"
"""The reports (Markdown, PNG, claims.json) computed from the cells alone."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench paper", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tier", choices=sorted(TIERS), default="quick")
    p.add_argument("--exp", nargs="+", default=["all"], choices=[*EXPERIMENTS, "all"])
    p.add_argument("--tasks", nargs="+", help="only these env ids")
    p.add_argument("--seeds", type=int, nargs="+", help="override the tier's seeds")
    p.add_argument("--cells-dir", help="default results/<tier>/cells (the results store, committed "
                   "beside the reports, so that a tier run over several sessions resumes from them)")
    p.add_argument("--out", help="reports; default docs/results/<tier>")
    p.add_argument("--dry-run", action="store_true", help="list the cells and estimates only")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the reports from the cells already on disk")
    p.add_argument("--methods", nargs="+", help="only the cells of these methods (a transfer "
                   "cell counts as its source's method)")
    p.add_argument("--clients", type=int, nargs="+", help="only the cells of these client counts N")
    p.add_argument("--lengths", type=int, nargs="+", help="only the cells of these trajectory "
                   "lengths L (e.g. Table I's long setting alone)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a learner setting for every task of the tier, e.g. irl.reward_lr=1e-4, "
                   "or a task budget: task.rounds, task.local_steps, task.eval_every "
                   "(repeatable; needs --variant)")
    p.add_argument("--extra-methods", nargs="+", default=[], choices=sorted(METHODS),
                   metavar="METHOD", help="Table I methods the tier does not list, e.g. firl_rkl "
                   "firl_js (needs --variant)")
    p.add_argument("--variant", help="name of a --set / --extra-methods experiment: its cells "
                   "go to results/<tier>/variants/<name>/cells/ and its reports to "
                   "docs/results/<tier>/variants/<name>/, apart from the tier's")
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: the cells one after another in this process; ray: as Ray tasks, "
                   "one core each (the ray extra)")
    p.add_argument("--address", help="--executor ray: the address of a running Ray cluster "
                   "(default: start a local Ray)")
    p.add_argument("--ray-cpus", type=int, help="--executor ray without --address: the CPUs of "
                   "the local Ray (default: all)")
    p.add_argument("--device", choices=DEVICES, default="cpu",
                   help="--executor local: where the cells' learners compute (auto: cuda if "
                   "torch sees one); recorded in each cell's command")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    tier = TIERS[args.tier]
    if bool(args.overrides or args.extra_methods) != bool(args.variant):
        raise ConfigError("--set / --extra-methods and --variant go together (a variant's cells "
                          "must not mix with the tier's)")
    base = tier.name  # cells under results/<base>/cells, reports under docs/results/<base>
    if args.variant:
        if not re.fullmatch(r"[a-z0-9][a-z0-9_.-]{0,63}", args.variant):
            raise ConfigError(f"--variant {args.variant!r}: use lower-case letters, digits, . _ -")
        tier = resolve_tier(args.tier, args.overrides, args.extra_methods)
        base = f"{base}/variants/{args.variant}"
    exps = list(EXPERIMENTS) if "all" in args.exp else list(args.exp)
    cells_dir = Path(args.cells_dir or f"{RESULTS}/{base}/cells")
    out = Path(args.out or f"{REPORTS}/{base}")
    for t in args.tasks or []:
        tier.task(t)
    if args.dry_run:
        print("\n".join(dry_run(tier, exps, args.tasks, args.seeds, cells_dir, args.methods,
                                  args.clients, args.lengths)))
        return 0

    def chosen(exp: str) -> list[Cell]:
        return exp_cells(tier, exp, args.tasks, args.seeds, args.methods, args.clients, args.lengths)

    every = [c for exp in exps for c in chosen(exp)]
    if not every:
        raise ConfigError("no cells match --exp/--tasks/--methods/--clients/--lengths")
    missing = [f"{env_id}: {status}" for env_id in dict.fromkeys(c.task for c in every)
               if (status := data_status(tier, env_id, max(c.clients for c in every if c.task == env_id),
                                         max(c.length for c in every if c.task == env_id))
                   ).startswith("NOT READY")]
    if missing and not args.report_only:
        raise ConfigError("demonstrations missing (run the others with --tasks):\n  " + "\n  ".join(missing))
    torch.set_num_threads(1)
    command = "fml bench paper " + shlex.join(sys.argv[3:] if argv is None else argv)
    t0 = time.perf_counter()
    counts = {"ran": 0, "kept": 0, "blocked": 0}
    if (args.address or args.ray_cpus) and args.executor != "ray":
        raise ConfigError("--address and --ray-cpus go with --executor ray")
    if args.device != "cpu" and args.executor == "ray":
        raise ConfigError("--device goes with --executor local (a Ray task takes one CPU core)")
    use_device(args.device)
    if args.executor == "ray" and not args.report_only:
        from fmlirl.bench.paper.ray_executor import run_cells_ray  # optional extra: ray

        # Every experiment's cells at once (a transfer waits for its source run).
        counts = run_cells_ray(args.tier, args.overrides, args.extra_methods, every, cells_dir,
                               command, progress=not args.no_progress, address=args.address,
                               num_cpus=args.ray_cpus)
    for exp in [] if args.report_only or args.executor == "ray" else exps:
        c = run_cells(tier, chosen(exp), cells_dir, command,
                      progress=not args.no_progress)
        counts = {k: counts[k] + c[k] for k in counts}
    wall = time.perf_counter() - t0
    # Reports cover every cell of the tier on disk, not only this invocation's --tasks.
    report_seeds = sorted({*tier.seeds, *(args.seeds or [])})
    written = write_reports(tier, exps, cells_dir, out, None, report_seeds,
                            readme=not args.variant)
    print(f"{counts['ran']} cells ran, {counts['kept']} kept, {wall:.0f} s; wrote "
          + ", ".join(str(w) for w in written))
    if counts["blocked"]:
        print(f"fml bench paper: {counts['blocked']} transfer cells skipped: their source run's "
              "learned reward is missing (each named above)", file=sys.stderr)
        return 1
    return 0

