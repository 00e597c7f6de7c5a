"""A poisoned client in a 5-client finite-MDP federation: plain mean vs robust aggregation.

    fml bench poison [--envs ENV ...] [--clients I ...] [--rounds M] [--docs DIR]

Five non-iid clients (expert shards of decreasing skill), one of which sends a poisoned update
every round (:mod:`fmlirl.bench.attacks`); every aggregation rule of :data:`RULES` against the
clean run and every attack of :data:`ATTACKS`. Writes ``docs/robust-aggregation.md``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from fmlirl.bench.attacks import AttackConfig, Poisoner
from fmlirl.bench.provenance import short_commit
from fmlirl.common.aggregation import AggregateMode, RobustConfig
from fmlirl.common.shards import Shard, load_shard
from fmlirl.irl.config import LearnerConfig, RunSettings
from fmlirl.irl.experts import finite_expert_shards
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import simulate
from fmlirl.irl.mdp import GRIDWORLD_ID

# Five expertise levels (best first) per env: the bundled three plus two in between.
LEVELS: dict[str, tuple[tuple[str, float], ...]] = {
    GRIDWORLD_ID: (("expert", 50.0), ("good", 20.0), ("medium", 8.0), ("fair", 5.0),
                   ("novice", 3.0)),
    "FrozenLake8x8-v1": (("expert", 1000.0), ("good", 500.0), ("medium", 300.0), ("fair", 200.0),
                         ("novice", 100.0)),
}
ROUNDS = {GRIDWORLD_ID: 40, "FrozenLake8x8-v1": 25}
# Which client is poisoned, one table each: the medium expert, and on the (cheap) gridworld
# also the best expert, whose demonstrations a defence loses along with the attack.
CLIENTS = {GRIDWORLD_ID: (2, 0), "FrozenLake8x8-v1": (2,)}

# Strengths an attacker would pick against a 5-client mean (measured, docs/robust-aggregation.md):
# a sign flip of N - 1 = 4 cancels the four honest updates and drives the mean backwards; a
# boost of 30 outweighs them; noise of 10x the honest update's RMS erases what was learned.
ATTACKS: dict[str, float] = {"scale": 30.0, "sign_flip": 4.0, "random": 10.0}

# Strengths tried on the gridworld to choose ATTACKS (the plain mean against the median).
SWEEP: dict[str, tuple[float, ...]] = {"scale": (3.0, 10.0, 30.0, 100.0),
                                       "sign_flip": (1.0, 2.0, 4.0, 10.0, 100.0),
                                       "random": (1.0, 3.0, 10.0, 100.0)}

CLIP_FACTOR = 1.0
RULES: dict[str, RobustConfig] = {
    "mean": RobustConfig(),
    "mean+clip": RobustConfig(clip_factor=CLIP_FACTOR),
    "median": RobustConfig(reward="median", critic="median", actor="median"),
    "trimmed_mean": RobustConfig(reward="trimmed_mean", critic="trimmed_mean",
                                 actor="trimmed_mean", trim_fraction=0.2),
    "trimmed_mean+clip": RobustConfig(reward="trimmed_mean", critic="trimmed_mean",
                                      actor="trimmed_mean", trim_fraction=0.2,
                                      clip_factor=CLIP_FACTOR),
}


def five_client_shards(env_id: str, out_dir: Path, trajectories: int = 3, seed: int = 1) -> list[Shard]:
    """Write and load the five shards of ``LEVELS[env_id]`` (3 trajectories each, like the
    bundled ones)."""
    paths = finite_expert_shards(env_id, out_dir, trajectories=trajectories, seed=seed,
                                 levels=LEVELS[env_id])
    spec = space_spec(env_id)
    return [load_shard(p, spec) for p in paths]


def run_case(env_id: str, shards: Sequence[Shard], rounds: int, robust: RobustConfig,
             attack: AttackConfig, seed: int = 0) -> dict[str, Any]:
    """One dual-aggregation federation with the exact gradient; its summary."""
    settings = RunSettings.of(LearnerConfig(), env=env_id, rounds=rounds, local_steps=5,
                              aggregate=AggregateMode.DUAL, seed=seed, robust=robust)
    transforms = [Poisoner(attack, seed)] if attack.active() else []
    return simulate(settings, shards, progress=False, transforms=transforms).summary


def normalised(value: float, random: float, clean: float) -> float:
    """0 = a uniformly random policy, 1 = the clean 5-client run with plain averaging."""
    return (value - random) / (clean - random)


INTRO = """# Robust aggregation against a poisoned client

The server (and `fml simulate`) can replace the weighted mean of a group by a robust rule, per
group, and clip every client's update before the rule:

```toml
[robust]
reward = "median"          # mean | median | trimmed_mean
critic = "median"
actor = "median"
trim_fraction = 0.2        # trimmed_mean drops floor(0.2 N) values at each end of a coordinate
clip_norm = 0.0            # clip each update delta x_i - reference to this L2 norm (0 = off)
clip_factor = 0.0          # ... or to this factor x the round's median delta norm (0 = off)
```

(flags `--robust.reward median`, environment `FMLIRL_ROBUST__REWARD=median`). The reference of
clipping is the global model of the previous round; in round 1, when there is none, it is the
coordinate-wise median of the round's updates. Norms run over all floating tensors of a group;
integer and bool tensors must agree and pass through. `median` and `trimmed_mean` ignore the
client weights (every client counts once, like Flower's FedMedian); `mean` with clipping keeps
them. All rules give the same bits whatever the order in which updates arrive. The default
(`mean`, no clipping) is the streaming mean, unchanged; the robust rules buffer the round's
validated updates (N copies of a group) and combine them when the round closes. The simulation
and the server call the same code (`fmlirl.common.aggregation.GroupAggregator`), and
`server.settings.run_identity` includes the rules, so a resumed run cannot switch them.

## The experiment

Five non-iid clients on each finite MDP: shards of 3 demonstrations from soft-optimal experts of
decreasing skill (the bundled expert / medium / novice levels plus two between), dual
aggregation, exact gradient (10), T = 5, a constant reward step (σ = 0: docs/theorem1.md
compares σ > 0). One client is poisoned: every round it trains honestly
and then sends, for every group, a transform of its honest update delta relative to the model it
started the round from (`fml simulate --attack.kind KIND --attack.clients I --attack.strength S`):

- `scale`: reference + s delta, s = {scale:g} (a boost that outweighs the four honest updates),
- `sign_flip`: reference - s delta, s = {sign_flip:g} (N - 1 = 4 cancels the honest updates),
- `random`: reference + Gaussian noise of per-coordinate std s RMS(delta), s = {random:g}.

Rules: `median` and `trimmed_mean` (trim_fraction 0.2: one of five values dropped at each end)
on every group; `+clip`: every update delta first clipped to clip_factor = {clip:g} x the round's
median delta norm (for `mean+clip` the weighted mean of the clipped updates).

Cells: the true (exact, discounted) return of the final global policy, and in brackets the
return normalised so that 0 = a uniformly random policy and 1 = the clean 5-client run with
plain averaging. "4 honest clients only" is the same rule without the poisoned client at all:
the best a defence can do is to ignore it, which also loses its demonstrations. The tests
(`tests/bench/test_poison.py`) run the gridworld case with client 2 poisoned at 20 rounds.

Reading the tables: a coordinate-wise rule stops the attacker from dragging a coordinate
arbitrarily far, but it can still move every coordinate by one rank among the honest values
(the median of 4 honest values and 1 extreme one is the second or third honest value). With
non-iid clients the honest values are far apart, so how much an attack costs depends on who is
poisoned; the second gridworld table, with the best expert poisoned, measures that case, and
the line under each table says which rules stay within 5% of the clean run there. Clipping
bounds the norm of an update, not its direction: a clipped sign flip or clipped noise still
pulls with about the weight of one honest client.
"""


def env_table(env_id: str, shards: Sequence[Shard], rounds: int, client: int
              ) -> tuple[list[str], dict[str, dict[str, float]]]:
    """Rules x (clean, without the poisoned client, each attack) as Markdown lines, and the
    normalised returns by rule and column."""
    t0 = time.perf_counter()
    base = run_case(env_id, shards, rounds, RULES["mean"], AttackConfig())
    clean, rand = base["true_return_mean"], base["random_return"]
    honest = [s for i, s in enumerate(shards) if i != client]
    experts = [s.meta["mean_return"] for s in shards]
    columns = ["clean", "honest", *ATTACKS]
    scores: dict[str, dict[str, float]] = {}
    lines = [f"### {env_id}, client {client} ({shards[client].meta['expertise']}) poisoned, "
             f"{rounds} rounds", "",
             f"Clients' expert returns: {', '.join(f'{e:.3f}' for e in experts)}; random policy: "
             f"{rand:.3f}; clean 5-client run with plain mean: {clean:.3f}.", "",
             "| rule | clean | 4 honest clients only | "
             + " | ".join(f"{k} (s = {s:g})" for k, s in ATTACKS.items()) + " |",
             "|---|---|---|" + "---|" * len(ATTACKS)]
    for name, robust in RULES.items():
        row = [base if name == "mean" else run_case(env_id, shards, rounds, robust, AttackConfig()),
               run_case(env_id, honest, rounds, robust, AttackConfig())]
        row += [run_case(env_id, shards, rounds, robust,
                         AttackConfig(kind=kind, clients=(client,), strength=s))
                for kind, s in ATTACKS.items()]
        values = [r["true_return_mean"] for r in row]
        scores[name] = {c: normalised(v, rand, clean) for c, v in zip(columns, values, strict=True)}
        lines.append(f"| {name} | " + " | ".join(
            f"{v:.3f} ({scores[name][c]:.3f})" for c, v in zip(columns, values, strict=True)) + " |")
    worst = {name: min(ATTACKS, key=scores[name].__getitem__) for name in RULES}
    lines += ["", "Worst attack per rule (normalised): " + "; ".join(
        f"{name} {scores[name][k]:.3f} ({k})" for name, k in worst.items())
        + ". Within 5% of the clean run (>= 0.95) under every attack: "
        + (", ".join(n for n in RULES if scores[n][worst[n]] >= 0.95) or "none") + ".",
        "", f"{time.perf_counter() - t0:.0f} s for this table.", ""]
    return lines, scores


def strength_table(env_id: str, shards: Sequence[Shard], rounds: int, client: int) -> list[str]:
    """Normalised return of the mean, mean+clip and median for every strength of :data:`SWEEP`."""
    t0 = time.perf_counter()
    base = run_case(env_id, shards, rounds, RULES["mean"], AttackConfig())
    clean, rand = base["true_return_mean"], base["random_return"]
    lines = [f"### Attack strength, {env_id}, client {client} poisoned, {rounds} rounds", "",
             "Normalised return (0 = random policy, 1 = clean plain-mean run).", "",
             "| attack | s | mean | mean+clip | median |", "|---|---|---|---|---|"]
    for kind, strengths in SWEEP.items():
        for st in strengths:
            attack = AttackConfig(kind=kind, clients=(client,), strength=st)
            cells = [normalised(run_case(env_id, shards, rounds, RULES[r], attack)["true_return_mean"],
                                rand, clean) for r in ("mean", "mean+clip", "median")]
            lines.append(f"| {kind} | {st:g} | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
    lines += ["", f"{time.perf_counter() - t0:.0f} s for this table.", ""]
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench poison")
    p.add_argument("--envs", nargs="+", default=list(LEVELS), choices=list(LEVELS))
    p.add_argument("--clients", type=int, nargs="+", default=None,
                   help="which client is poisoned, one table each (default: 2 and 0 on the "
                   "gridworld, 2 on FrozenLake)")
    p.add_argument("--rounds", type=int, default=None, help="default: 40 gridworld, 25 FrozenLake")
    p.add_argument("--no-sweep", action="store_true", help="skip the attack-strength table")
    p.add_argument("--docs", default="docs", help="where robust-aggregation.md goes")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    lines: list[str] = ["## Results", ""]
    with tempfile.TemporaryDirectory() as tmp:
        for env_id in args.envs:
            shards = five_client_shards(env_id, Path(tmp) / env_id.replace("/", "_"))
            for client in args.clients or CLIENTS[env_id]:
                table, _ = env_table(env_id, shards, args.rounds or ROUNDS[env_id], client)
                print("\n".join(table), flush=True)
                lines += table
            if env_id == GRIDWORLD_ID and not args.no_sweep:
                sweep = strength_table(env_id, shards, args.rounds or ROUNDS[env_id], 2)
                print("\n".join(sweep), flush=True)
                lines += sweep
    command = ("fml bench poison " + " ".join(argv or [])).strip()
    doc = Path(args.docs) / "robust-aggregation.md"
    doc.parent.mkdir(parents=True, exist_ok=True)
    measured = [f"Measured {time.strftime('%Y-%m-%d')} at commit `{short_commit()}` by `{command}` on "
                f"2 CPU cores (single-threaded torch); {time.perf_counter() - t0:.0f} s in all.", ""]
    doc.write_text(INTRO.format(clip=CLIP_FACTOR, **ATTACKS) + "\n" + "\n".join(measured + lines))
    print(f"wrote {doc}")
    return 0
