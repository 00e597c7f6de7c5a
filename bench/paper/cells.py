"""Running and storing the cells of ``fml bench paper``: each finished cell is one JSON file under
the cells directory, written atomically and skipped on a rerun, so a command is resumable and
experiments share their runs (Table I's F-ML-IRL cell at (3, long) is also Figure 4's dual cell).

Data: client i of a setting (N, L) holds ONE trajectory (the paper's "single expert trajectory"
per client): trajectory i // n_levels of level (i mod n_levels) + 1's pool, cut to its first L
steps. The quick tier reads the bundled ``data/<env>/*.npz`` (3 levels, in file order); the cpu
and paper tiers read ``data/paper/<env>/level{k}_*.npz`` (paths relative to the working
directory: the benchmark runs from the repository root).
"""

from __future__ import annotations

import json
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from fmlirl.bench.paper.tiers import (
    CELL_VERSION,
    METHODS,
    TRANSFER_SEED,
    Cell,
    Tier,
    is_finite,
    method_config,
)
from fmlirl.bench.provenance import code_state
from fmlirl.common.aggregation import AggregateMode
from fmlirl.common.config import ConfigError
from fmlirl.common.files import write_atomic
from fmlirl.common.shards import Shard, ShardError, load_shard
from fmlirl.common.tensors import load_tensors
from fmlirl.irl.config import RunSettings
from fmlirl.irl.continuous import EVAL_SEED, ContinuousLearner
from fmlirl.irl.factory import client_seed, make_learner, space_spec
from fmlirl.irl.federation import simulate
from fmlirl.irl.records import DIAGNOSTIC_KEYS
from fmlirl.irl.sac import evaluate_rollouts, train_sac


# -- data -------------------------------------------------------------------------------------
def level_paths(tier: Tier, env_id: str) -> list[Path]:
    """The level pools of ``env_id``, best first."""
    root = Path(tier.data_root) / env_id
    if tier.data_root == "data":
        paths = sorted(root.glob("*.npz"))
    else:
        found = [(int(m.group(1)), p) for p in root.glob("level*_*.npz")
                 if (m := re.match(r"level(\d+)_", p.name))]
        paths = [p for _, p in sorted(found)]
    if not paths:
        raise ConfigError(f"no demonstration pools under {root}/ (expected "
                          f"{'*.npz' if tier.data_root == 'data' else 'level{k}_*.npz'})")
    return paths


_POOLS: dict[tuple[str, str], list[Shard]] = {}


def level_pools(tier: Tier, env_id: str) -> list[Shard]:
    """The level pools of ``env_id``, loaded and checked (once per process), best first."""
    key = (tier.data_root, env_id)
    if key not in _POOLS:
        spec = space_spec(env_id)
        _POOLS[key] = [load_shard(p, spec) for p in level_paths(tier, env_id)]
    return _POOLS[key]


def cut_trajectory(pool: Shard, index: int, length: int) -> Shard:
    """Trajectory ``index`` of ``pool``, its first ``length`` steps, as a one-trajectory shard."""
    if index >= pool.num_trajectories:
        raise ConfigError(f"{pool.path}: a client needs trajectory {index}, the pool holds "
                          f"{pool.num_trajectories}")
    if length > pool.observations.shape[1]:
        raise ConfigError(f"{pool.path}: length {length} exceeds the pool's "
                          f"{pool.observations.shape[1]} steps")
    sl = (slice(index, index + 1), slice(0, length))
    lengths = np.minimum(pool.lengths[index: index + 1], length)
    demo = float(pool.rewards[sl].sum()) if pool.rewards is not None else None
    meta = {**pool.meta, "trajectory": index, "length": length, "demo_return": demo}
    return Shard(pool.observations[sl], pool.actions[sl], lengths, meta,
                 pool.terminals[sl] if pool.terminals is not None else None,
                 pool.rewards[sl] if pool.rewards is not None else None, path=pool.path)


def client_shards(tier: Tier, env_id: str, clients: int, length: int) -> list[Shard]:
    """Client i: trajectory i // n_levels of level (i mod n_levels) + 1, first ``length`` steps."""
    pools = level_pools(tier, env_id)
    n = len(pools)
    return [cut_trajectory(pools[i % n], i // n, length) for i in range(clients)]



def write_cell(path: Path, record: dict[str, Any]) -> None:
    """Write a cell record atomically: a crash leaves either no cell or a whole one."""
    write_atomic(path, json.dumps(record, indent=1) + "\n")


def read_cell(path: Path) -> dict[str, Any] | None:
    """A finished cell, or None if absent or unreadable (a cell to redo)."""
    try:
        record: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if record.get("version") == CELL_VERSION and "result" in record else None



# -- running cells ----------------------------------------------------------------------------
def _common(tier: Tier, cell: Cell, command: str, t0: float) -> dict[str, Any]:
    return {"version": CELL_VERSION, "tier": tier.name, "cell": asdict(cell), "name": cell.name,
            "commit": code_state(), "command": command, "wall_seconds": time.perf_counter() - t0,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def run_cell(tier: Tier, cell: Cell, cells_dir: Path, command: str,
             progress: bool = False) -> dict[str, Any]:
    """Run one federation cell and return its record (not yet written)."""
    t0 = time.perf_counter()
    budget = tier.task(cell.task)
    shards = client_shards(tier, cell.task, cell.clients, cell.length)
    learner = method_config(budget, cell.method, cell.clients)
    aggregate = METHODS[cell.method][1]
    work = cells_dir / cell.task.replace("/", "_") / "work" / cell.name
    settings = RunSettings.of(learner, env=cell.task, rounds=cell.rounds,
                              local_steps=cell.local_steps, aggregate=aggregate, seed=cell.seed,
                              eval_every=budget.eval_every)
    summary, history = simulate(settings, shards, work, progress=progress)
    finite = is_finite(cell.task)
    pools = level_pools(tier, cell.task)
    expert_best = max(float(p.meta["mean_return"]) for p in pools if "mean_return" in p.meta)
    rand = float(summary["random_return"])
    last: dict[str, Any] = next((h for h in reversed(history) if "true_return_mean" in h),
                                {"clients": []})
    keys = sorted({k for c in last["clients"] for k in c if k.startswith("eval/reward_")})
    components = {k.removeprefix("eval/"): float(np.mean([c[k] for c in last["clients"] if k in c]))
                  for k in keys}
    curve = [{"round": h["round"], "true_return_mean": h["true_return_mean"],
              "per_client": [c["eval/true_return"] for c in h["clients"]]}
             for h in history if "true_return_mean" in h]
    result = {
        "true_return_mean": summary["true_return_mean"],
        "true_return_per_client": summary["true_return_per_client"],
        "true_return_components": components,
        "eval_episodes": 0 if finite else learner.irl.eval_episodes,
        "return_kind": "exact discounted return of the Boltzmann policy" if finite else
                       "undiscounted true return, deterministic (mean) action, fixed eval seeds",
        # statistics of each client's demonstrations: not released by a run under DP
        "expert_return_per_client": summary["expert_return_per_client"],
        "demo_return_per_client": [None if settings.dp.enabled else s.meta.get("demo_return")
                                   for s in shards],
        "expert_best_return": expert_best, "random_return": rand,
        "normalised_return": (summary["true_return_mean"] - rand) / (expert_best - rand)
        if expert_best != rand else None,
        "curve": curve,
        # irl/records.py's diagnostics, each round's mean over clients (before that round's reward steps)
        "diagnostics": [{"round": h["round"], **{k.removeprefix("irl/"): h[f"{k}_mean"]
                                                 for k in DIAGNOSTIC_KEYS if f"{k}_mean" in h}}
                        for h in history],
    }
    n_learners = 1 if aggregate is AggregateMode.CENTRALIZED else cell.clients
    return {**_common(tier, cell, command, t0), "result": result,
            "method": {"irl_method": learner.irl.method, "aggregate": aggregate.value},
            "seeds": {"run": cell.seed, "clients": [client_seed(cell.seed, i) for i in range(n_learners)],
                      "init": cell.seed},
            "env_steps": summary["env_steps"],
            "eval_env_steps": int(sum(c.get("eval/env_steps", 0) for h in history for c in h["clients"])),
            "eval_every": budget.eval_every,
            "learner": learner.model_dump(mode="json"),
            "data": [{"file": s.path, "level": i % len(pools) + 1, "trajectory": s.meta["trajectory"],
                      "length": s.meta["length"]} for i, s in enumerate(shards)],
            "reward_file": str((work / "reward.safetensors").relative_to(cells_dir))}


def blocked_transfer(cell: Cell, cells_dir: Path) -> str | None:
    """Why transfer ``cell`` cannot run although its source run is finished: the source's learned
    reward is not on disk (a results store that kept the cell's JSON but not its ``work/``
    directory). None when it can run, or when it is no such transfer."""
    if cell.kind != "transfer" or cell.method == "true_reward":
        return None
    source_path = cell.source().path(cells_dir)
    source = read_cell(source_path)
    if source is None or (cells_dir / source["reward_file"]).is_file():
        return None
    return (f"transfer {cell.task} {cell.name}: its source run's learned reward "
            f"{cells_dir / source['reward_file']} is missing; to rerun the source, remove "
            f"{source_path} and run `{source['command']}`")


def run_transfer(tier: Tier, cell: Cell, cells_dir: Path, command: str,
                 source: dict[str, Any] | None) -> dict[str, Any]:
    """A fresh SAC trained only on the learned reward of ``source`` (or, for ``true_reward``,
    on the true reward), for the task's ``transfer_steps``, evaluated on the true reward."""
    t0 = time.perf_counter()
    budget = tier.task(cell.task)
    if budget.transfer_steps < 1 or is_finite(cell.task):
        raise ConfigError(f"{cell.task}: no reward transfer in tier {tier.name}")
    seed = TRANSFER_SEED + cell.seed
    episodes = budget.learner.irl.eval_episodes
    if cell.method == "true_reward":
        sac, _ = train_sac(cell.task, budget.transfer_steps, budget.learner.sac, seed, progress=False)
        env_steps = budget.transfer_steps
        source_return = None
    else:
        if source is None:
            raise ConfigError(f"transfer {cell.name}: its source run has no cell")
        reward = load_tensors(cells_dir / source["reward_file"])
        if not reward:
            raise ConfigError(f"{cell.method} learns no reward to transfer")
        shards = client_shards(tier, cell.task, cell.clients, cell.length)[:1]
        learner = make_learner(cell.task, shards, method_config(budget, cell.method, cell.clients), seed)
        if not isinstance(learner, ContinuousLearner):
            raise ConfigError(f"{cell.method}: no SAC on a learned reward to transfer")
        learner.set_groups({"reward": {k: v.to(torch.float32) for k, v in reward.items()}})
        learner.train_policy(budget.transfer_steps)  # SAC steps on r_theta only, no reward step
        sac, env_steps = learner.sac, learner.env_steps
        source_return = source["result"]["true_return_mean"]
    returns, lengths, components = evaluate_rollouts(cell.task, sac, episodes, EVAL_SEED)
    result = {"true_return_mean": float(np.mean(returns)), "true_return_std": float(np.std(returns)),
              "true_return_components": components,
              "eval_episodes": episodes, "sac_steps": budget.transfer_steps,
              "source_true_return_mean": source_return,
              "reward": "true" if cell.method == "true_reward" else f"{cell.method}'s, client 0's "
                        "copy (the global reward for fmlirl)"}
    return {**_common(tier, cell, command, t0), "result": result,
            "seeds": {"run": cell.seed, "sac": seed}, "env_steps": env_steps,
            "eval_env_steps": int(sum(lengths)), "learner": budget.learner.sac.model_dump(mode="json")}


def run_cells(tier: Tier, cells: Sequence[Cell], cells_dir: Path, command: str,
              progress: bool = True,
              on_cell: Callable[[Cell, dict[str, Any]], None] | None = None) -> dict[str, int]:
    """Run every missing cell (finished ones are skipped); returns how many ran, were kept and
    were blocked (a transfer whose source's reward is missing: said on stderr, the rest run)."""
    code_state()  # the commit of the code this process runs, before any cell
    ran = kept = blocked = 0
    for cell in tqdm(cells, desc=f"cells ({tier.name})", unit="cell", disable=not progress):
        path = cell.path(cells_dir)
        if read_cell(path) is not None:
            kept += 1
            continue
        if (why := blocked_transfer(cell, cells_dir)) is not None:
            print(f"fml bench paper: skipped {why}", file=sys.stderr, flush=True)
            blocked += 1
            continue
        if cell.kind == "run":
            record = run_cell(tier, cell, cells_dir, command, progress=progress)
        else:
            source = None if cell.method == "true_reward" else read_cell(cell.source().path(cells_dir))
            record = run_transfer(tier, cell, cells_dir, command, source)
        write_cell(path, record)
        ran += 1
        if on_cell is not None:
            on_cell(cell, record)
    return {"ran": ran, "kept": kept, "blocked": blocked}


def data_status(tier: Tier, env_id: str, clients: int, length: int) -> str:
    """Whether the task's pools hold ``clients`` clients' trajectories of ``length`` steps."""
    try:
        pools = level_pools(tier, env_id)
        for i in range(clients):
            cut_trajectory(pools[i % len(pools)], i // len(pools), length)
    except (ConfigError, ShardError) as e:
        return f"NOT READY: {e}"
    return (f"ok ({len(pools)} levels x {min(p.num_trajectories for p in pools)} trajectories of "
            f"{pools[0].observations.shape[1]} steps under {Path(tier.data_root) / env_id})")


