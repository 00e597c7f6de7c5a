"""Does the policy broaden when the shared reward's level falls? Per client, round to round.

A diagnostic for docs/diagnosis.md. For SAC at a fixed temperature, a reward that shrinks acts
like a temperature that rises: the Q differences that shape the policy shrink against alpha, and
the policy's entropy grows. If that is how the late falls come about, then in every client's
rounds the change of the reward's level (``irl/reward_falling_step``, the reward on fixed states
of a random policy, which only the reward steps move) goes against the change of the policy's
entropy (``sac/entropy``) over the same round, and a rise in entropy is followed by shorter
training trajectories (``irl/agent_length``) in the round after. For every matching cell, and
for each tier given: both correlations, and how often the entropy rose in a round where the level
fell, and fell where the level rose. Over all of them, also the entropy's value against the mean
action's evaluated length (``eval/reward_survive``) in the same client-round.

    .venv/bin/python -m fmlirl.bench.paper.temperature --tier mujoco mujoco/variants/utd2 \
        --task Hopper-v5 --pattern '*fmlirl_s*'
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmlirl.bench.paper.falls import EVALUATED, pairs
from fmlirl.bench.paper.level import cell_metrics, cells_parser

LEVEL = "irl/reward_falling_step"
ENTROPY = "sac/entropy"
LENGTH = "irl/agent_length"


def client_series(metrics: Path) -> list[np.ndarray]:
    """Per client: an array of (level, entropy, length), one row per round that reports all three."""
    by_client: dict[int, list[tuple[float, float, float]]] = {}
    for line in metrics.read_text().splitlines():
        row = json.loads(line) if line.strip() else {}
        for i, c in enumerate(row.get("clients", [])):
            if LEVEL in c and ENTROPY in c and LENGTH in c:
                by_client.setdefault(int(c.get("client", i)), []).append(
                    (float(c[LEVEL]), float(c[ENTROPY]), float(c[LENGTH])))
    return [np.array(v, dtype=float) for _, v in sorted(by_client.items())]


def summary(series: Sequence[np.ndarray]) -> dict[str, float]:
    """Over every client's round-to-round changes: the level's against the entropy's in the same
    round, and the entropy's against the trajectories' length in the next."""
    same = np.array([(d[i, 0], d[i, 1]) for s in series if len(s) > 1
                     for d in [np.diff(s, axis=0)] for i in range(len(d))]).reshape(-1, 2)
    lagged = np.array([(d[i, 1], d[i + 1, 2]) for s in series if len(s) > 2
                       for d in [np.diff(s, axis=0)] for i in range(len(d) - 1)]).reshape(-1, 2)
    out: dict[str, float] = {"transitions": len(same), "lagged": len(lagged)}
    if len(same) > 2:
        fell, rose = same[same[:, 0] < 0], same[same[:, 0] > 0]
        out |= {"level_entropy": float(np.corrcoef(same.T)[0, 1]),
                "fell": len(fell), "fell_broadened": int((fell[:, 1] > 0).sum()),
                "rose": len(rose), "rose_narrowed": int((rose[:, 1] < 0).sum())}
    if len(lagged) > 2:
        out["entropy_next_length"] = float(np.corrcoef(lagged.T)[0, 1])
    return out


def _line(name: str, s: dict[str, float]) -> str:
    if "level_entropy" not in s:
        return f"{name}: {s['transitions']} client transitions, too few to summarise"
    lag = (f"; entropy's change against the next round's length change "
           f"{s['entropy_next_length']:+.2f} ({s['lagged']})" if "entropy_next_length" in s else "")
    return (f"{name}: {s['transitions']} client transitions; level's change against entropy's "
            f"{s['level_entropy']:+.2f}; level fell in {s['fell']}, entropy rose in "
            f"{s['fell_broadened']} of them; level rose in {s['rose']}, entropy fell in "
            f"{s['rose_narrowed']}{lag}")


def main(argv: Sequence[str] | None = None) -> None:
    p = cells_parser(__doc__, several_tiers=True)
    args = p.parse_args(argv)
    pooled: list[np.ndarray] = []
    evaluated: list[tuple[float, float]] = []
    cells = 0
    for tier in args.tier:
        series = []
        for m in cell_metrics(args.results, tier, args.task, args.pattern):
            if got := client_series(m):
                cells += 1
                series += got
                evaluated += pairs(m, ENTROPY, EVALUATED)
        if series:
            print(_line(tier, summary(series)))
            pooled += series
    if not pooled:
        raise SystemExit(f"no cell matching {args.pattern!r} reports {LEVEL}, {ENTROPY} and {LENGTH}")
    if len(args.tier) > 1:
        print(_line(f"all {cells} cells", summary(pooled)))
    if len(evaluated) > 2:
        e = np.array(evaluated)
        print(f"entropy against the mean action's evaluated length, same client-round: "
              f"{np.corrcoef(e.T)[0, 1]:+.2f} over {len(e)}")


if __name__ == "__main__":
    main()
