"""Update compression against final return: 3 clients, the bundled shards, every codec.

    fml bench compression [--tasks T ...] [--codecs C ...] [--seeds S ...] [--docs DIR]
                          [--report-only]

One cell per (task, codec, seed): ``fml simulate``'s federation (dual aggregation, the ``cpu``
preset, the bundled 3-client shards) with every group's updates under the codec
(:mod:`fmlirl.common.compression`; the in-process run aggregates exactly the bits a networked
server decodes, tests/client/test_network_equivalence.py). A cell is a JSON file under
``RESULTS/compression/cells/``, written when it finishes and skipped when present, so runs
resume and several processes can share the cells (one per core, disjoint ``--tasks`` or
``--seeds``). Every run then rewrites the compression section of ``DOCS/communication.md``
(between :data:`BEGIN` and :data:`END`; appended when absent) and ``DOCS/compression.png`` (the
plot) from all cells present.

Bytes per update are those of the serialized update (``GroupSet``) of each group, exact for any
update of the run (the encoded size depends only on names, dtypes and shapes); the return is the
final true return, mean over clients, normalised between the random policy (0) and the best
client's expert (1).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from fmlirl.bench.provenance import code_state, short_commit
from fmlirl.common.compression import Codec, encode_groups_for_wire
from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.common.wire import serialize_groups
from fmlirl.irl.config import RunSettings
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import build_learners, simulate
from fmlirl.irl.mdp import GRIDWORLD_ID

TASKS: dict[str, dict[str, Any]] = {
    # The finite MDPs with the exact gradient (10): deterministic, so any change of the return is
    # the codec's; and with the sampled gradient (11), whose noise is what a codec competes with.
    "gridworld-exact": {"env": GRIDWORLD_ID},
    "gridworld-sampled": {"env": GRIDWORLD_ID, "finite": {"gradient": "sampled"}},
    "frozenlake-exact": {"env": "FrozenLake8x8-v1"},
    "frozenlake-sampled": {"env": "FrozenLake8x8-v1", "finite": {"gradient": "sampled"}},
    "pendulum": {"env": "Pendulum-v1"},
}
CODECS: tuple[Codec, ...] = ("none", "float16", "int8")
SEEDS = (0, 1, 2)
DETERMINISTIC = ("gridworld-exact", "frozenlake-exact")
"""Tasks whose runs do not depend on the seed: one seed is run."""
GOAL_RATIO = 2.0
GOAL_LOSS = 0.01
BEGIN = "<!-- begin: fml bench compression -->"
END = "<!-- end: fml bench compression -->"


def settings_of(task: str, codec: Codec, seed: int) -> RunSettings:
    """The cell's run: the task's ``cpu`` preset, dual aggregation, every group under ``codec``."""
    return RunSettings.model_validate({
        **TASKS[task], "seed": seed, "aggregate": "dual",
        "compression": {"reward": codec, "critic": codec, "actor": codec}})


def update_bytes(settings: RunSettings, shards: Sequence[Any]) -> dict[str, int]:
    """Serialized bytes of one update's groups under the run's codecs (any update of the run
    has these sizes: they depend on names, dtypes and shapes only)."""
    learner = build_learners(settings, shards[:1])[0]
    groups = learner.get_groups(learner.group_names)
    coded = encode_groups_for_wire(groups, settings.compression, groups)
    return {g: len(serialize_groups({g: ts})) for g, ts in coded.items()}


def cell_path(results: Path, task: str, codec: str, seed: int) -> Path:
    return results / "compression" / "cells" / f"{task}-{codec}-s{seed}.json"


def run_cell(task: str, codec: Codec, seed: int, path: Path) -> dict[str, Any]:
    settings = settings_of(task, codec, seed)
    spec = space_spec(settings.env)
    shards = [load_shard(p, spec) for p in bundled_shards(settings.env)]
    t0 = time.perf_counter()
    summary, history = simulate(settings, shards, progress=False)
    cell = {"task": task, "codec": codec, "seed": seed, "env": settings.env,
            "true_return_mean": summary["true_return_mean"],
            "random_return": summary["random_return"],
            "expert_return_per_client": summary["expert_return_per_client"],
            "curve": [[h["round"], h["true_return_mean"]] for h in history
                      if "true_return_mean" in h],
            "bytes_per_update": update_bytes(settings, shards),
            "wall_seconds": round(time.perf_counter() - t0, 1),
            "commit": code_state()["sha"], "dirty": code_state()["dirty"],
            "settings": json.loads(settings.model_dump_json())}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(cell, indent=1) + "\n")
    tmp.replace(path)
    return cell


def normalised(cell: dict[str, Any]) -> float:
    best = max(e for e in cell["expert_return_per_client"] if e is not None)
    return (cell["true_return_mean"] - cell["random_return"]) / (best - cell["random_return"])


def load_cells(results: Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for p in sorted((results / "compression" / "cells").glob("*.json")):
        c = json.loads(p.read_text())
        out.setdefault((c["task"], c["codec"]), []).append(c)
    return out


def _fmt(x: float) -> str:
    return f"{x:.4g}"


Points = dict[str, list[tuple[str, float, float, float]]]
"""Per task: (codec, fewer bytes, normalised return, its std) of each codec present."""


def table(cells: dict[tuple[str, str], list[dict[str, Any]]]) -> tuple[list[str], Points]:
    """The Markdown table of ``cells`` and the plot's points."""
    lines = ["| task | codec | bytes per update (reward / critic / actor) | fewer bytes | "
             "true return (mean ± std over seeds) | normalised | return lost | seeds | "
             "goal met |", "|---|---|---|---|---|---|---|---|---|"]
    points: Points = {}
    for task in TASKS:
        base = cells.get((task, "none"))
        for codec in CODECS:
            runs = cells.get((task, codec))
            if not runs:
                continue
            sizes = runs[0]["bytes_per_update"]
            total = sum(sizes.values())
            ratio = (sum(base[0]["bytes_per_update"].values()) / total) if base else math.nan
            rets = [r["true_return_mean"] for r in runs]
            norms = [normalised(r) for r in runs]
            norm = float(np.mean(norms))
            # "Return lost" is in units of the normalised return (the expert-random gap).
            lost = (float(np.mean([normalised(r) for r in base])) - norm) if base else math.nan
            met = ("" if codec == "none" else
                   "yes" if ratio >= GOAL_RATIO and lost <= GOAL_LOSS else "no")
            size_txt = " / ".join(f"{sizes[g]:,}" for g in ("reward", "critic", "actor") if g in sizes)
            lines.append(f"| {task} | {codec} | {size_txt} | {ratio:.2f}x | "
                         f"{_fmt(float(np.mean(rets)))} ± {_fmt(float(np.std(rets)))} | "
                         f"{norm:.4f} ± {float(np.std(norms)):.4f} | "
                         f"{'' if codec == 'none' else f'{lost:+.4f}'} | "
                         f"{','.join(str(r['seed']) for r in runs)} | {met} |")
            points.setdefault(task, []).append((codec, ratio, norm, float(np.std(norms))))
    return lines, points


def report_lines(results: Path) -> list[str]:
    """The table of every cell under ``results`` (nothing written)."""
    return table(load_cells(results))[0]


def report(docs: Path, results: Path, command: str) -> list[str]:
    """The section (header, table, plot link) of every cell under ``results``; writes the plot
    into ``docs``."""
    cells = load_cells(results)
    lines, points = table(cells)
    _plot(points, docs / "compression.png")
    commits = sorted({c["commit"][:7] + ("+dirty" if c["dirty"] else "")
                      for runs in cells.values() for c in runs})
    wall = sum(c["wall_seconds"] for runs in cells.values() for c in runs)
    head = ["## Measured: bytes against return", "",
            f"Written by `{command}` at commit `{short_commit()}`; cells from commit(s) "
            f"{', '.join(f'`{c}`' for c in commits)}, {wall:.0f} s of one core in all. 3 clients "
            "(the bundled shards, best expert first), dual aggregation, the `cpu` preset of each "
            "task; every group's updates under the codec. *Fewer bytes*: the uncompressed "
            "update's bytes over the codec's; *return lost*: the uncompressed run's normalised "
            f"return minus the codec's (goal: at least {GOAL_RATIO:g}x fewer bytes, at most "
            f"{GOAL_LOSS:g} lost).", ""]
    return head + lines + ["", "![compression](compression.png)", ""]


def _plot(points: Points, path: Path) -> None:
    if not points:
        return
    fig, ax = plt.subplots(figsize=(6.8, 4.2))
    markers = {"none": "o", "float16": "s", "int8": "^"}
    for i, (task, pts) in enumerate(points.items()):
        color = f"C{i}"
        xs = [p[1] for p in pts]
        ys = [p[2] for p in pts]
        ax.plot(xs, ys, color=color, lw=0.8, alpha=0.6)
        for codec, x, y, s in pts:
            ax.errorbar([x], [y], yerr=[s], color=color, marker=markers.get(codec, "x"), ms=6,
                        capsize=2, lw=0.8, label=task if codec == "none" else None)
    for codec, m in markers.items():
        ax.plot([], [], color="gray", marker=m, ls="", label=codec)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("fewer bytes per update than uncompressed (x)")
    ax.set_ylabel("final normalised return (mean ± std over seeds)")
    ax.set_title("Update compression, 3 clients, dual aggregation")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench compression")
    p.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS))
    p.add_argument("--codecs", nargs="+", choices=list(CODECS), default=list(CODECS))
    p.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    p.add_argument("--docs", default="docs", help="where the table and plot go")
    p.add_argument("--results", default="results", help="where the cells go")
    p.add_argument("--report-only", action="store_true", help="rewrite the table and plot only")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # small nets: one thread is fastest, and it avoids oversubscription
    code_state()  # the code this process imported: asked now, before edits made while it runs
    docs, results = Path(args.docs), Path(args.results)
    command = "fml bench compression " + " ".join(argv or [])
    if not args.report_only:
        todo = [(t, c, s) for t in args.tasks for c in args.codecs
                for s in (args.seeds[:1] if t in DETERMINISTIC else args.seeds)]
        for k, (task, codec, seed) in enumerate(todo, 1):
            path = cell_path(results, task, codec, seed)
            if path.is_file():
                print(f"[{k}/{len(todo)}] {task} {codec} seed {seed}: done before", flush=True)
                continue
            cell = run_cell(task, codec, seed, path)
            print(f"[{k}/{len(todo)}] {task} {codec} seed {seed}: true return "
                  f"{cell['true_return_mean']:.4g} ({normalised(cell):.4f} normalised), "
                  f"{sum(cell['bytes_per_update'].values()):,} bytes per update, "
                  f"{cell['wall_seconds']:.0f} s", flush=True)
    lines = report(docs, results, command.strip())
    out = docs / "communication.md"
    write_section(out, lines)
    print("\n".join(lines))
    print(f"wrote {out}")
    return 0


def write_section(path: Path, lines: Sequence[str], begin: str = BEGIN, end: str = END) -> None:
    """Replace the text between the markers ``begin`` and ``end`` (this benchmark's by default)
    of ``path`` with ``lines`` (append the block when the markers are absent; create the file
    when it is)."""
    block = "\n".join([begin, *lines, end])
    text = path.read_text() if path.is_file() else ""
    if begin in text and end in text:
        before, rest = text.split(begin, 1)
        after = rest.split(end, 1)[1]
        text = before + block + after
    else:
        text = (text.rstrip("\n") + "\n\n" if text else "") + block + "\n"
    path.write_text(text)


def section(path: Path, begin: str = BEGIN, end: str = END) -> str:
    """The block :func:`write_section` wrote into ``path`` between ``begin`` and ``end``
    (markers excluded)."""
    text = path.read_text()
    return text.split(begin, 1)[1].split(end, 1)[0].strip("\n")

