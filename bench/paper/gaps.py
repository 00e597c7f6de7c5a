"""Each client's pull on the shared reward, round by round: the reward gaps of a set of cells.

A diagnostic for the findings (docs/results/mujoco/findings.md, Figure 2): a client's reward
step ascends its expert's reward minus its agent's (eq. 10-12), and ``irl/reward_gap`` in a
cell's ``metrics.jsonl`` is that difference as the client's steps saw it (summed along each
trajectory, averaged over trajectories and over the round's T local steps). A negative gap
means the client's agent already scores above its expert under the reward, so its step pushes
the reward down on what the agent does: a client whose expert is weaker than the federation's
policy pulls the average reward against progress.
For every cell work directory matching ``--pattern``, one row per round: the evaluated return
(every ``eval_every`` rounds), each client's gap, how many are negative, their mean (the
direction of the averaged step, all clients weighing alike) and the agents' mean episode length.
Read from the committed work directories alone (ML-IRL family cells; not under DP, which
reports no gap).

    .venv/bin/python -m fmlirl.bench.paper.gaps --tier mujoco --task Hopper-v5 \
        --pattern 'n5_L1000_M8_T5_fmlirl_s*'
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def rows(records: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown rows for one cell's metrics records (one per round)."""
    out = []
    for r in records:
        clients = r.get("clients", [])
        gaps = [c["irl/reward_gap"] for c in clients if "irl/reward_gap" in c]
        if not gaps:
            continue
        lengths = [c["irl/agent_length"] for c in clients if "irl/agent_length" in c]
        ev = next((c["eval/true_return"] for c in clients if "eval/true_return" in c), None)
        mean_len = f"{sum(lengths) / len(lengths):.0f}" if lengths else "-"
        out.append(f"| {r['round']} | {'-' if ev is None else f'{ev:.0f}'} | "
                   f"{' / '.join(f'{g:.0f}' for g in gaps)} | {sum(g < 0 for g in gaps)} | "
                   f"{sum(gaps) / len(gaps):.0f} | {mean_len} |")
    return out


def table(results: Path, tier: str, task: str, pattern: str) -> list[str]:
    """One Markdown table per matching cell work directory, in name order."""
    lines: list[str] = []
    for d in sorted((results / tier / "cells" / task / "work").glob(pattern)):
        f = d / "metrics.jsonl"
        if not f.is_file():
            continue
        records = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
        body = rows(records)
        if not body:
            continue
        lines += [f"{d.name}:", "",
                  "| round | true return | reward gap per client | negative | mean gap | "
                  "agent length |", "|---|---|---|---|---|---|", *body, ""]
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", type=Path, default=Path("results"),
                   help="the results store (default: results/, at the repository root)")
    p.add_argument("--tier", default="mujoco")
    p.add_argument("--task", default="Hopper-v5")
    p.add_argument("--pattern", default="n5_L1000_M8_T5_fmlirl_s*",
                   help="cell work directory names, a glob")
    args = p.parse_args(argv)
    lines = table(args.results, args.tier, args.task, args.pattern)
    if not lines:
        raise SystemExit(f"no work directory with reward gaps matches {args.pattern!r} under "
                         f"{args.results / args.tier / 'cells' / args.task / 'work'}")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
