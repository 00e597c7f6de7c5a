"""Do the evaluated policies fall where the training trajectories do? Per client and round.

A diagnostic for docs/diagnosis.md. A reward step of an ML-IRL learner sees the K trajectories
its SAC policy samples (``irl/agent_length``: their mean length); the true return of a round is
the same policy's mean action, evaluated (``eval/reward_survive``: on Hopper, 1 per step alive,
so the evaluation episodes' mean length). If the sampled trajectories fell while the mean action
stood, the falls would be the sampling noise's (the entropy temperature's), not the policy's.
For every client-round of every matching cell that reports both: the two lengths, and how often
a round whose sampled trajectories are short (``--short``) has a mean action that stands
(``--stands``).

    .venv/bin/python -m fmlirl.bench.paper.falls --tier mujoco/variants/utd2 \
        --task Hopper-v5 --pattern 'n5_L1000_M8_T5_fmlirl_s*'
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmlirl.bench.paper.level import cell_metrics, cells_parser

SAMPLED = "irl/agent_length"
EVALUATED = "eval/reward_survive"


def pairs(metrics: Path, first: str = SAMPLED, second: str = EVALUATED) -> list[tuple[float, float]]:
    """(``first``, ``second``) of each client in each round that reports both: by default the
    sampled and the evaluated length."""
    out = []
    for line in metrics.read_text().splitlines():
        row = json.loads(line) if line.strip() else {}
        out += [(float(c[first]), float(c[second])) for c in row.get("clients", [])
                if first in c and second in c]
    return out


def summary(points: Sequence[tuple[float, float]], short: float, stands: float) -> dict[str, float]:
    a = np.array(points, dtype=float).reshape(-1, 2)
    if len(a) < 3:
        return {"client_rounds": len(a)}
    s = a[:, 0] < short
    return {"client_rounds": len(a), "correlation": float(np.corrcoef(a[:, 0], a[:, 1])[0, 1]),
            "short": int(s.sum()), "short_stands": int((a[s, 1] >= stands).sum()),
            "short_evaluated_median": float(np.median(a[s, 1])) if s.any() else float("nan"),
            "long": int((~s).sum()), "long_stands": int((a[~s, 1] >= stands).sum())}


def main(argv: Sequence[str] | None = None) -> None:
    p = cells_parser(__doc__, several_tiers=True)
    p.add_argument("--short", type=float, default=400, help="sampled trajectories shorter: short")
    p.add_argument("--stands", type=float, default=900, help="evaluated this long or more: stands")
    args = p.parse_args(argv)
    points: list[tuple[float, float]] = []
    cells = 0
    for tier in args.tier:
        for m in cell_metrics(args.results, tier, args.task, args.pattern):
            if got := pairs(m):
                cells += 1
                points += got
    if not points:
        raise SystemExit(f"no cell matching {args.pattern!r} reports {SAMPLED} and {EVALUATED}")
    s = summary(points, args.short, args.stands)
    if s["client_rounds"] < 3:
        raise SystemExit(f"{s['client_rounds']} client-rounds: too few to summarise")
    print(f"{cells} cells, {s['client_rounds']} client-rounds; correlation of the sampled "
          f"trajectories' length with the mean action's {s['correlation']:+.2f}. Sampled shorter "
          f"than {args.short:g} steps: {s['short']}, of which the mean action stood "
          f"({args.stands:g}+ steps) in {s['short_stands']} (median {s['short_evaluated_median']:.0f}"
          f" steps); {args.short:g} or longer: {s['long']}, standing in {s['long_stands']}")


if __name__ == "__main__":
    main()
