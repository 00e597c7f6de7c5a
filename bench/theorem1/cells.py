"""Running and storing the cells of ``fml bench theorem1``.

A cell runs :func:`fmlirl.irl.federation.simulate` (the learners, local steps, aggregation and
Theorem 1 diagnostics of every other front) with every round evaluated, and keeps the per-round
series of Theorem 1's quantities. One JSON file per cell, written atomically when it finishes;
a rerun keeps every cell whose file has at least the rounds asked for and the same settings,
so an interrupted run resumes. ``jobs`` processes run disjoint cells.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from fmlirl.bench.provenance import code_state
from fmlirl.bench.theorem1.plan import BUNDLED, Cell, horizon
from fmlirl.common.files import write_atomic
from fmlirl.common.shards import Shard, bundled_shards, load_shard
from fmlirl.irl.config import FiniteConfig, LearnerConfig, RunSettings
from fmlirl.irl.experts import finite_level_shard, finite_levels
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import simulate
from fmlirl.irl.mdp import make_mdp

SERIES = {
    "gap": "fed/local_policy_gap",
    "gap_max": "fed/local_policy_gap_max",
    "grad_norm": "fed/grad_L_norm",
    "lag": "fed/log_policy_distance",
    "true_return": "true_return_mean",
}
"""Per-round series a cell keeps, and the metric of ``simulate``'s rows each is read from."""


def demonstrations(cell: Cell, trajectories: int) -> list[Shard]:
    """The clients' shards: client i holds ``trajectories`` demonstrations of length
    L(gamma) by the expert of level i mod 3 (the soft-optimal policy of beta x true reward
    under the cell's gamma), drawn with seed (draw, i); or the bundled shards."""
    if cell.draw == BUNDLED:
        spec = space_spec(cell.env)
        shards = [load_shard(p, spec) for p in bundled_shards(cell.env)]
        if len(shards) != cell.clients:
            raise ValueError(f"{cell.env} has {len(shards)} bundled shards, the cell wants "
                             f"{cell.clients}")
        return shards
    mdp = make_mdp(cell.env)
    levels = finite_levels(cell.env)
    shards = []
    for i in range(cell.clients):
        level = i % len(levels)
        name, beta = levels[level]
        rng = np.random.default_rng([cell.draw, i])
        shards.append(finite_level_shard(mdp, level, name, beta, cell.gamma, trajectories,
                                         horizon(cell.gamma), rng,
                                         f"draw {cell.draw}, client {i}"))
    return shards


def settings_of(cell: Cell, rounds: int) -> RunSettings:
    """The run: exact gradient (10), alpha_0 = the finite learner's default step size, Theorem
    1's decay sigma, every round evaluated."""
    learner = LearnerConfig(finite=FiniteConfig(gamma=cell.gamma, step_decay=cell.sigma,
                                                gradient="exact"))
    return RunSettings.of(learner, env=cell.env, rounds=rounds, local_steps=cell.local_steps,
                          aggregate=cell.mode, eval_every=1, seed=max(cell.draw, 0))


def spec_of(cell: Cell, trajectories: int) -> dict[str, Any]:
    """What a stored cell must match to be kept (besides having enough rounds)."""
    return {"learner": settings_of(cell, 1).learner().model_dump(mode="json"),
            "trajectories": None if cell.draw == BUNDLED else trajectories,
            "horizon": None if cell.draw == BUNDLED else horizon(cell.gamma)}


def run_cell(cell: Cell, rounds: int, trajectories: int) -> dict[str, Any]:
    """Run one cell; its record (what the cell file holds)."""
    t0 = time.perf_counter()
    shards = demonstrations(cell, trajectories)
    summary, history = simulate(settings_of(cell, rounds), shards, progress=False)
    series = {name: [float(h[key]) for h in history] for name, key in SERIES.items()}
    experts = [e for e in summary["expert_return_per_client"] if e is not None]
    state = code_state()
    return {
        "cell": {**cell.__dict__, "name": cell.name},
        "rounds": rounds,
        "spec": spec_of(cell, trajectories),
        "random_return": summary["random_return"],
        "best_expert_return": max(experts),
        "expert_returns": experts,
        "series": series,
        "wall_seconds": time.perf_counter() - t0,
        "commit": state["sha"], "dirty": state["dirty"],
    }


def cell_path(cells_dir: Path, cell: Cell) -> Path:
    return cells_dir / f"{cell.name}.json"


def load_cell(cells_dir: Path, cell: Cell, rounds: int, trajectories: int) -> dict[str, Any] | None:
    """The stored record if it has at least ``rounds`` rounds of these settings, else None."""
    path = cell_path(cells_dir, cell)
    if not path.exists():
        return None
    try:
        record: dict[str, Any] = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if record.get("rounds", 0) < rounds or record.get("spec") != spec_of(cell, trajectories):
        return None
    return record


def _work(cell: Cell, rounds: int, trajectories: int, cells_dir: str) -> tuple[Cell, float]:
    record = run_cell(cell, rounds, trajectories)
    write_atomic(cell_path(Path(cells_dir), cell), json.dumps(record) + "\n")
    return cell, record["wall_seconds"]


def cost(cell: Cell, rounds: int) -> float:
    """Relative work of a cell, to start the longest first."""
    learners = cell.clients if cell.mode == "dual" else 1
    per_step = 10.0 if cell.env.startswith("FrozenLake") else 1.0
    return rounds * (cell.local_steps * learners * per_step + 3 * cell.clients)


def run_cells(cells: dict[Cell, int], cells_dir: Path, trajectories: int, jobs: int = 1,
              log: Callable[[str], None] | None = print) -> dict[Cell, dict[str, Any]]:
    """Every cell's record: stored ones kept, missing ones run (``jobs`` processes), then all
    read back from their files."""
    cells_dir.mkdir(parents=True, exist_ok=True)
    todo = sorted((c for c, m in cells.items() if load_cell(cells_dir, c, m, trajectories) is None),
                  key=lambda c: -cost(c, cells[c]))
    if log is not None:
        log(f"theorem1: {len(cells)} cells, {len(cells) - len(todo)} stored, {len(todo)} to run "
            f"({jobs} process{'es' if jobs > 1 else ''}), in {cells_dir}")
    t0 = time.perf_counter()

    def done(k: int, cell: Cell, wall: float) -> None:
        if log is not None:
            log(f"[{k}/{len(todo)}] {cell.name}: M = {cells[cell]}, {wall:.1f} s "
                f"({time.perf_counter() - t0:.0f} s in all)")

    if jobs <= 1 or len(todo) <= 1:
        for k, cell in enumerate(todo, 1):
            done(k, *_work(cell, cells[cell], trajectories, str(cells_dir)))
    else:
        # One BLAS thread per process: the matrices are 64 x 64, the cores go to the processes.
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(_work, c, cells[c], trajectories, str(cells_dir)) for c in todo]
            for k, future in enumerate(as_completed(futures), 1):
                done(k, *future.result())
    records = {}
    for cell, rounds in cells.items():
        record = load_cell(cells_dir, cell, rounds, trajectories)
        if record is None:
            raise RuntimeError(f"cell {cell.name} missing from {cells_dir} after its run")
        records[cell] = record
    return records
