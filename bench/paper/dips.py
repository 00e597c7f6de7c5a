"""How often a learned policy loses what it had learned: the "late collapses" of a set of cells.

A diagnostic for the findings (docs/results/cpu/findings.md, Pendulum-v1): for every cell file
matching ``--pattern`` under a tier's cells and each of its variants, when the curve first
reaches ``--learned`` (the swing-up, on Pendulum), and how many of the evaluations after that
round fall below ``--below`` (the swing-up lost). Read from the committed cell files alone.

    .venv/bin/python -m fmlirl.bench.paper.dips --tier cpu --task Pendulum-v1 \
        --pattern 'n3_L200_M16_T5_fmlirl_s*' --learned -300 --below -500
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def dips(curve: Sequence[dict[str, Any]], learned: float, below: float) -> tuple[int | None, int, int]:
    """(first round at or above ``learned`` or None, evaluations after it, of those below
    ``below``)."""
    first = next((p["round"] for p in curve if p["true_return_mean"] >= learned), None)
    if first is None:
        return None, 0, 0
    after = [p["true_return_mean"] for p in curve if p["round"] > first]
    return first, len(after), sum(v < below for v in after)


def table(results: Path, tier: str, task: str, pattern: str, learned: float, below: float) -> list[str]:
    """One Markdown row per cell set (the tier's cells, then each variant's) that has cells."""
    root = results / tier
    sets = [("(the tier)", root / "cells")] + [
        (d.name, d / "cells") for d in sorted((root / "variants").glob("*")) if d.is_dir()]
    lines = [f"| cells | seeds | first round >= {learned:g} (per seed) | evaluations after it | "
             f"of them < {below:g} | final returns |", "|---|---|---|---|---|---|"]
    for name, cells in sets:
        files = sorted((cells / task).glob(f"{pattern}.json"))
        if not files:
            continue
        firsts, n_after, n_below, finals = [], 0, 0, []
        for f in files:
            record = json.loads(f.read_text())
            if record["cell"].get("kind", "run") != "run":  # transfer cells have no curve
                continue
            curve = record["result"]["curve"]
            first, a, b = dips(curve, learned, below)
            firsts.append("never" if first is None else str(first))
            n_after, n_below = n_after + a, n_below + b
            finals.append(f"{curve[-1]['true_return_mean']:.0f}" if curve else "-")
        if not firsts:
            continue
        lines.append(f"| {name} | {len(firsts)} | {', '.join(firsts)} | {n_after} | {n_below} | "
                     f"{', '.join(finals)} |")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", type=Path, default=Path("results"),
                   help="the results store (default: results/, at the repository root)")
    p.add_argument("--tier", default="cpu")
    p.add_argument("--task", default="Pendulum-v1")
    p.add_argument("--pattern", default="n3_L200_M16_T5_fmlirl_s*",
                   help="cell file names (without .json), a glob")
    p.add_argument("--learned", type=float, default=-300.0,
                   help="a return at or above this is 'learned' (Pendulum: swung up)")
    p.add_argument("--below", type=float, default=-500.0,
                   help="an evaluation below this after the first learned one is a collapse")
    args = p.parse_args(argv)
    print("\n".join(table(args.results, args.tier, args.task, args.pattern, args.learned,
                          args.below)))


if __name__ == "__main__":
    main()
