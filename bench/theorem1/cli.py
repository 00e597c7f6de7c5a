"""``fml bench theorem1``: Theorem 1's rates in M, T and sigma, measured exactly on finite MDPs.

    fml bench theorem1 [--plan full|quick] [--jobs 2] [--draws N] [--cells-dir DIR] [--docs DIR]
                       [--report-only]

Runs every cell of the plan (:mod:`.plan`) that is not stored yet, in ``--jobs`` processes
(resumable: cells are kept as they finish), then writes docs/theorem1.md and its plots from the
cell files. The full plan takes about 8 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from fmlirl.bench.provenance import short_commit
from fmlirl.bench.theorem1.cells import load_cell, run_cells
from fmlirl.bench.theorem1.plan import PLANS, Cell, all_cells
from fmlirl.bench.theorem1.report import write_report
from fmlirl.common.config import ConfigError
from fmlirl.common.files import write_atomic

LAST_RUN = "last-run.json"
"""In the cells directory: the command, commit and wall time of the last run that ran cells."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench theorem1", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--plan", choices=sorted(PLANS), default="full",
                   help="full: docs/theorem1.md; quick: a 3x3 gridworld in seconds (the tests')")
    p.add_argument("--jobs", type=int, default=2, help="processes running disjoint cells")
    p.add_argument("--draws", type=int, help="data draws per setting (default: the plan's)")
    p.add_argument("--cells-dir", help="default results/theorem1/<plan> (the results store)")
    p.add_argument("--docs", default="docs", help="where theorem1.md and its PNGs go")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: the report from the cells already stored")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    args = p.parse_args(argv)
    plan = PLANS[args.plan]
    if args.draws is not None:
        if args.draws < 2:
            raise ConfigError("--draws must be at least 2: the intervals are over draws")
        plan = replace(plan, draws=args.draws, frozen_draws=min(plan.frozen_draws, args.draws))
    if args.jobs < 1:
        raise ConfigError("--jobs must be at least 1")
    cells_dir = Path(args.cells_dir or f"results/theorem1/{plan.name}")
    cells = all_cells(plan)
    t0 = time.perf_counter()
    records: dict[Cell, dict[str, Any]] = {}
    log = None if args.quiet else (lambda s: print(s, flush=True))
    if args.report_only:
        for cell, rounds in cells.items():
            record = load_cell(cells_dir, cell, rounds, plan.trajectories)
            if record is None:
                raise ConfigError(f"--report-only: cell {cell.name} is not stored in {cells_dir} "
                                  "(run without --report-only first)")
            records[cell] = record
    command = ("fml bench theorem1 " + shlex.join(argv if argv is not None else sys.argv[3:])).strip()
    if not args.report_only:
        stored = sum(load_cell(cells_dir, c, m, plan.trajectories) is not None for c, m in cells.items())
        records = run_cells(cells, cells_dir, plan.trajectories, args.jobs, log)
        if stored < len(cells):
            write_atomic(cells_dir / LAST_RUN, json.dumps({
                "command": command, "commit": short_commit(), "jobs": args.jobs,
                "cells_run": len(cells) - stored, "wall_seconds": round(time.perf_counter() - t0, 1),
                "date": time.strftime("%Y-%m-%d")}, indent=1) + "\n")
    last_run = json.loads((cells_dir / LAST_RUN).read_text()) if (cells_dir / LAST_RUN).exists() else None
    path = write_report(records, plan, Path(args.docs), command, short_commit(), last_run)
    if log is not None:
        log(f"wrote {path}")
    return 0
