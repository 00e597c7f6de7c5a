"""``fml bench paper --executor ray``: the cells of a tier as Ray tasks, one core each.

    fml bench paper --tier cpu --executor ray                        # a local Ray, every core
    fml bench paper --tier cpu --executor ray --ray-cpus 2           # a local Ray of 2 CPUs
    fml bench paper --tier paper --executor ray --address HOST:6379  # a running Ray cluster

The same cells as the local executor (:func:`fmlirl.bench.paper.cells.run_cells`): every cell
not yet on disk runs as one task (``num_cpus=1``, one torch thread) through the same
:func:`~fmlirl.bench.paper.cells.run_cell` / :func:`~fmlirl.bench.paper.cells.run_transfer`, in a
scratch directory of the worker; the driver writes each record and the cell's run files (the
learned reward, metrics.jsonl, summary.json) into the cells directory when the task returns, so
the cells directory only ever holds whole cells and a rerun resumes from it. A transfer cell runs
once its source run is on disk; the driver sends it the source's learned reward.

What crosses between driver and workers is plain data only: the tier's name and variant
(rebuilt in the worker with :func:`~fmlirl.bench.paper.tiers.resolve_tier`), the cell's fields,
the command string, the JSON text of records and the bytes of files. Workers need the
repository's code and the tier's demonstrations (``data/``, ``data/paper/``) at the driver's
working directory path, which they change into: a shared filesystem or identical checkouts on
every node.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from fmlirl.bench.paper.cells import blocked_transfer, read_cell, write_cell
from fmlirl.bench.paper.tiers import Cell
from fmlirl.bench.provenance import code_state
from fmlirl.common.config import ConfigError
from fmlirl.common.files import write_atomic

Files = dict[str, bytes]
"""Paths relative to the cells directory -> contents."""
SOURCE = "__source__.json"
"""The key of a transfer's source record among a task's inputs."""


def _collect(root: Path, sub: Path) -> Files:
    base = root / sub
    if not base.is_dir():
        return {}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(base.rglob("*")) if p.is_file()}


def execute_cell(tier_name: str, overrides: Sequence[str], extra_methods: Sequence[str],
                 cell_fields: dict[str, Any], command: str, cwd: str, inputs: Files,
                 commit: dict[str, Any]) -> tuple[str, Files]:
    """Run one cell in a scratch cells directory (what a Ray task calls); returns the record as
    JSON text and the run files it wrote, relative to the cells directory. ``inputs`` are files
    to place there first (a transfer's source reward); ``commit`` is the driver's code state,
    recorded as the cell's (the worker runs the driver's checkout)."""
    import torch  # in the Ray worker: a task imports what it needs where it runs

    from fmlirl.bench.paper.cells import run_cell, run_transfer  # (the same)
    from fmlirl.bench.paper.tiers import resolve_tier  # (the same)

    torch.set_num_threads(1)  # as the local executor: one core per cell, the same numerics
    if os.path.isdir(cwd):
        os.chdir(cwd)
    tier = resolve_tier(tier_name, overrides, extra_methods)
    cell = Cell(**cell_fields)
    inputs = dict(inputs)
    source_text = inputs.pop(SOURCE, None)
    source = json.loads(source_text.decode()) if source_text is not None else None
    with tempfile.TemporaryDirectory(prefix="fmlirl-cell-") as tmp:
        root = Path(tmp)
        for rel, data in inputs.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data)
        if cell.kind == "run":
            record = run_cell(tier, cell, root, command)
        else:
            record = run_transfer(tier, cell, root, command, source)
        record["commit"] = commit
        files = (_collect(root, Path(cell.task.replace("/", "_")) / "work" / cell.name)
                 if cell.kind == "run" else {})
    return json.dumps(record), files


def run_cells_ray(tier_name: str, overrides: Sequence[str], extra_methods: Sequence[str],
                  cells: Sequence[Cell], cells_dir: Path, command: str, progress: bool = True,
                  address: str | None = None, num_cpus: int | None = None,
                  on_cell: Callable[[Cell, dict[str, Any]], None] | None = None) -> dict[str, int]:
    """Every missing cell of ``cells`` as a Ray task; returns how many ran and were kept.

    Starts a local Ray (``num_cpus`` CPUs, default all) unless ``address`` names a cluster, and
    shuts down what it started."""
    try:
        import ray  # optional extra: ray
    except ImportError as e:
        raise ConfigError(f"--executor ray needs Ray ({e}); install the extra: "
                          "pip install 'fmlirl[ray]'") from None
    from tqdm import tqdm  # beside ray's import: this function alone needs it

    commit = code_state()
    ran = kept = blocked = 0
    todo: list[Cell] = []
    for cell in dict.fromkeys(cells):
        if read_cell(cell.path(cells_dir)) is not None:
            kept += 1
        elif (why := blocked_transfer(cell, cells_dir)) is not None:
            print(f"fml bench paper: skipped {why}", file=sys.stderr, flush=True)
            blocked += 1
        else:
            todo.append(cell)
    if not todo:
        return {"ran": 0, "kept": kept, "blocked": blocked}
    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
        if address:
            kwargs["address"] = address
        elif num_cpus:
            kwargs["num_cpus"] = num_cpus
        ray.init(**kwargs)
    task = ray.remote(num_cpus=1, max_retries=1)(execute_cell)
    cwd = os.getcwd()
    bar = tqdm(total=len(todo), desc="cells (ray)", unit="cell", disable=not progress)
    pending: dict[Any, Cell] = {}
    waiting = list(todo)

    def submit_ready() -> None:
        for cell in list(waiting):
            inputs: Files = {}
            if cell.kind == "transfer" and cell.method != "true_reward":
                source_cell = cell.source()
                if source_cell in waiting or source_cell in pending.values():
                    continue  # its source is not on disk yet
                source = read_cell(source_cell.path(cells_dir))
                if source is not None:
                    inputs[SOURCE] = json.dumps(source).encode()
                    rel = source["reward_file"]
                    if (cells_dir / rel).is_file():
                        inputs[rel] = (cells_dir / rel).read_bytes()
            waiting.remove(cell)
            ref = task.remote(tier_name, list(overrides), list(extra_methods), asdict(cell),
                              command, cwd, inputs, commit)
            pending[ref] = cell

    t0 = time.perf_counter()
    try:
        submit_ready()
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                cell = pending.pop(ref)
                text, files = ray.get(ref)
                for rel, data in files.items():
                    write_atomic(cells_dir / rel, data)
                record = json.loads(text)
                write_cell(cell.path(cells_dir), record)
                ran += 1
                bar.update(1)
                bar.set_postfix_str(f"{cell.task} {cell.name}")
                if on_cell is not None:
                    on_cell(cell, record)
            submit_ready()
        if waiting:
            raise ConfigError(f"{len(waiting)} transfer cells have no source run: "
                              + ", ".join(c.name for c in waiting[:5]))
    finally:
        bar.close()
        if started:
            ray.shutdown()
    if progress:
        print(f"ray: {ran} cells in {time.perf_counter() - t0:.0f} s", flush=True)
    return {"ran": ran, "kept": kept, "blocked": blocked}
