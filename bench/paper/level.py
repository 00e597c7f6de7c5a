"""The shared reward's level against the agents' survival, round to round, over a set of cells.

A diagnostic for docs/diagnosis.md. On a task with terminations whose clients' demonstrations
end in falls at different lengths, a client whose demonstrations are shorter than the agent's
trajectories sees the agent's reward sums exceed its experts' (the reward is positive per
step), and its reward step lowers the reward where the agent is. Averaged over clients, the
reward's level then follows the agents' mean trajectory length against the clients' mean
demonstration length (``--threshold``): it falls while the agents outlive the demonstrations,
rises while they die sooner. The level is read as ``irl/reward_falling_step_mean`` (the reward
on fixed states of a random policy: its value there moves with the level and nothing else the
agent does), the survival as ``irl/agent_length_mean``, both from each round's row of the cells'
``metrics.jsonl``.

For every round-to-round transition of every matching cell: the agents' length in the round and
the change of the level to the next. Prints both per cell, then how often the level fell after
a round above the threshold and rose after one at or below it, and the correlation.

    .venv/bin/python -m fmlirl.bench.paper.level --tier mujoco/variants/rounds16 \
        --task Hopper-v5 --pattern 'n5_L1000_M16_T5_fmlirl_s*' --threshold 610
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

LEVEL = "irl/reward_falling_step_mean"
LENGTH = "irl/agent_length_mean"


def series(metrics: Path) -> tuple[list[float], list[float]]:
    """(agent lengths, levels) of one cell's rounds that report both."""
    lengths, levels = [], []
    for line in metrics.read_text().splitlines():
        row = json.loads(line) if line.strip() else {}
        if LEVEL in row and LENGTH in row:
            lengths.append(float(row[LENGTH]))
            levels.append(float(row[LEVEL]))
    return lengths, levels


def cell_metrics(results: Path, tier: str, task: str, pattern: str) -> list[Path]:
    """The ``metrics.jsonl`` of each of ``tier``'s ``task`` cell work directories matching
    ``pattern``, in name order."""
    work = results / tier / "cells" / task / "work"
    return [d / "metrics.jsonl" for d in sorted(work.glob(pattern)) if (d / "metrics.jsonl").is_file()]


def cells_parser(description: str | None, several_tiers: bool = False) -> argparse.ArgumentParser:
    """The arguments of every diagnostic over a tier's cells: ``--results``, ``--tier`` (one, or
    with ``several_tiers`` one or more), ``--task`` and ``--pattern``."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", type=Path, default=Path("results"))
    if several_tiers:
        p.add_argument("--tier", nargs="+", default=["mujoco"], help="tiers, or TIER/variants/NAME")
    else:
        p.add_argument("--tier", default="mujoco", help="a tier, or TIER/variants/NAME")
    p.add_argument("--task", default="Hopper-v5")
    p.add_argument("--pattern", required=True, help="cell work directory names, a glob")
    return p


def summary(cells: Sequence[tuple[list[float], list[float]]], threshold: float) -> dict[str, float]:
    """Over every transition (length in round r, level change r -> r + 1) of ``cells``."""
    pairs = np.array([(ln[i], lv[i + 1] - lv[i]) for ln, lv in cells for i in range(len(ln) - 1)])
    if not len(pairs):
        return {"transitions": 0}
    above, below = pairs[pairs[:, 0] > threshold], pairs[pairs[:, 0] <= threshold]
    return {"transitions": len(pairs),
            "above": len(above), "above_fell": int((above[:, 1] < 0).sum()),
            "above_mean_change": float(above[:, 1].mean()) if len(above) else float("nan"),
            "below": len(below), "below_rose": int((below[:, 1] > 0).sum()),
            "below_mean_change": float(below[:, 1].mean()) if len(below) else float("nan"),
            "correlation": float(np.corrcoef(pairs[:, 0], pairs[:, 1])[0, 1])
            if len(pairs) > 2 else float("nan")}


def main(argv: Sequence[str] | None = None) -> None:
    p = cells_parser(__doc__)
    p.add_argument("--threshold", type=float, required=True,
                   help="the clients' mean demonstration length, in steps")
    args = p.parse_args(argv)
    cells = []
    for m in cell_metrics(args.results, args.tier, args.task, args.pattern):
        if (cell := series(m))[0]:
            cells.append(cell)
            name = m.parent.name
            print(f"{name}: agent length {' / '.join(f'{x:.0f}' for x in cell[0])}")
            print(f"{' ' * len(name)}  level        {' / '.join(f'{x:+.2f}' for x in cell[1])}")
    if not cells:
        raise SystemExit(f"no cell matching {args.pattern!r} reports {LEVEL} and {LENGTH}")
    s = summary(cells, args.threshold)
    print(f"{s['transitions']} transitions; after a round above {args.threshold:g} steps the "
          f"level fell in {s['above_fell']} of {s['above']} (mean change "
          f"{s['above_mean_change']:+.3f}); at or below, it rose in {s['below_rose']} of "
          f"{s['below']} ({s['below_mean_change']:+.3f}); correlation of length with the next "
          f"change {s['correlation']:+.2f}")


if __name__ == "__main__":
    main()
