"""The paper's evaluation (Section V: Table I/II, Figures 2-4) and a reward transfer, as cells.

    fml bench paper --tier quick|cpu|paper --exp table1|fig2|fig3|fig4|transfer|all
                    [--tasks ...] [--seeds ...] [--cells-dir DIR] [--out DIR] [--dry-run]

A *cell* is one federation run (task, clients N, trajectory length L, method, seed, M, T) or one
reward transfer; each finished cell is one JSON file under ``--cells-dir``, written atomically,
and skipped on a rerun, so a command is resumable and experiments share their runs (Table I's
F-ML-IRL cell at (3, long) is also Figure 4's dual cell). The reports
(:mod:`fmlirl.irl.bench_paper_report`) are computed from the cell files alone.

Data: client i of a setting (N, L) holds ONE trajectory (the paper's "single expert trajectory"
per client): trajectory i // n_levels of level (i mod n_levels) + 1's pool, cut to its first L
steps. The quick tier reads the bundled ``data/<env>/*.npz`` (3 levels, in file order); the cpu
and paper tiers read ``data/paper/<env>/level{k}_*.npz``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from fmlirl.common.aggregation import AggregateMode
from fmlirl.common.config import ConfigError
from fmlirl.common.shards import Shard, load_shard
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.learner import is_finite as _is_finite
from fmlirl.irl.learner import space_spec

CELL_VERSION = 1
is_finite: Callable[[str], bool] = functools.cache(_is_finite)  # it builds the env to look
TRANSFER_SEED = 500_000  # fresh SAC of a transfer: seed TRANSFER_SEED + run seed, apart from learning's

# method -> (irl.method, aggregation); baselines are trained per client without communication.
METHODS: dict[str, tuple[str, AggregateMode]] = {
    "fmlirl": ("mlirl", AggregateMode.DUAL),
    "mlirl_alone": ("mlirl", AggregateMode.NONE),
    "centralized": ("mlirl", AggregateMode.CENTRALIZED),
    "bc": ("bc", AggregateMode.NONE),
    "gail": ("gail", AggregateMode.NONE),
    "firl_fkl": ("fkl", AggregateMode.NONE),
    "firl_rkl": ("rkl", AggregateMode.NONE),
    "firl_js": ("js", AggregateMode.NONE),
    "q_only": ("mlirl", AggregateMode.Q_ONLY),
    "reward_only": ("mlirl", AggregateMode.REWARD_ONLY),
}
LABELS = {"fmlirl": "F-ML-IRL", "mlirl_alone": "ML-IRL (alone)", "centralized": "Centralized ML-IRL",
          "bc": "BC", "gail": "GAIL", "firl_fkl": "f-IRL (FKL)", "firl_rkl": "f-IRL (RKL)",
          "firl_js": "f-IRL (JS)", "q_only": "q_only", "reward_only": "reward_only",
          "true_reward": "SAC on the true reward"}
EXPERIMENTS = ("table1", "fig2", "fig3", "fig4", "transfer")


# -- tiers ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskBudget:
    """One task's budgets in a tier: M, T, the learner (env steps per local step, agent
    trajectories, SAC and reward sizes, evaluation episodes), the short and long trajectory
    lengths, how often to evaluate, and the reward transfer's SAC steps."""

    env_id: str
    rounds: int
    local_steps: int
    learner: LearnerConfig
    short: int
    long: int
    eval_every: int = 1
    transfer_steps: int = 0
    seeds: tuple[int, ...] | None = None  # default: the tier's


@dataclass(frozen=True)
class Tier:
    """Everything a tier runs, as data: tasks and budgets, Table I settings, seeds, methods, and
    each figure's sweep."""

    name: str
    data_root: str  # "data" (bundled 3-level shards) or "data/paper" (level{k}_*.npz pools)
    tasks: tuple[TaskBudget, ...]
    seeds: tuple[int, ...]
    clients: tuple[int, ...]  # Table I client counts, each with the short and the long length
    methods: tuple[str, ...]
    fig2_task: str
    fig2_clients: tuple[int, ...]
    fig3_length_task: str
    fig3_lengths: tuple[int, ...]
    fig3_t_task: str
    fig3_ts: tuple[int, ...]
    fig4_tasks: tuple[str, ...]
    transfer_tasks: tuple[str, ...]
    transfer_sources: tuple[str, ...] = ("fmlirl", "centralized", "mlirl_alone", "gail", "true_reward")
    note: str = ""

    def task(self, env_id: str) -> TaskBudget:
        for t in self.tasks:
            if t.env_id == env_id:
                return t
        raise ConfigError(f"tier {self.name} has no task {env_id!r} (it has "
                          f"{[t.env_id for t in self.tasks]})")


def _learner(irl: dict[str, Any], sac: dict[str, Any]) -> LearnerConfig:
    return LearnerConfig.model_validate({"irl": irl, "sac": sac})


_FINITE = LearnerConfig()  # exact gradient (10), the finite learner's defaults
BASELINES = ("fmlirl", "mlirl_alone", "centralized", "bc", "gail", "firl_fkl")
# Expert trajectories f-IRL resamples into its covariance in every tier (the reference code's 10;
# the config default 0 is Ni et al.'s estimator as written, much weaker: docs/results/cpu/findings.md).
FIRL_EXPERT_RESAMPLE = 10
_FIRL_NOTE = (f"f-IRL pools {FIRL_EXPERT_RESAMPLE} resampled expert trajectories into its covariance, "
              "as the reference code does")

TIERS: dict[str, Tier] = {
    # Minutes, a CI smoke test: tiny budgets, so the numbers say that the pipeline runs, not how
    # well the methods learn (Pendulum gets 2 local steps of 150 SAC steps per client).
    "quick": Tier(
        name="quick", data_root="data",
        tasks=(
            TaskBudget("fmlirl/Gridworld-v0", 10, 5, _FINITE, short=20, long=60),
            TaskBudget("FrozenLake8x8-v1", 6, 5, _FINITE, short=100, long=600),
            TaskBudget("Pendulum-v1", 2, 1, _learner(
                {"env_steps": 150, "agent_trajectories": 2, "reward_lr": 1e-3, "eval_episodes": 1,
                 "disc_steps": 5, "disc_batch": 64, "bc_steps": 20,
                 "firl_expert_resample": FIRL_EXPERT_RESAMPLE},
                {"hidden": (32, 32), "batch_size": 64, "start_steps": 100}),
                short=50, long=200, transfer_steps=300),
        ),
        seeds=(0, 1), clients=(3, 5), methods=BASELINES,
        fig2_task="fmlirl/Gridworld-v0", fig2_clients=(3, 6, 9),
        fig3_length_task="fmlirl/Gridworld-v0", fig3_lengths=(10, 20, 40, 60),
        fig3_t_task="fmlirl/Gridworld-v0", fig3_ts=(1, 5, 10),
        fig4_tasks=("fmlirl/Gridworld-v0", "FrozenLake8x8-v1", "Pendulum-v1"),
        transfer_tasks=("Pendulum-v1",),
        note="finite MDPs learn exactly (model known, exact gradient (10), exact discounted "
             "returns, no env steps); Pendulum-v1 runs a smoke-test budget only."),
    # Hours of one core: three continuous tasks that learn here, HalfCheetah at a reduced budget.
    "cpu": Tier(
        name="cpu", data_root="data/paper",
        tasks=(
            TaskBudget("Pendulum-v1", 16, 5, _learner(
                {"env_steps": 500, "agent_trajectories": 5, "reward_lr": 1e-3, "eval_episodes": 5,
                 "disc_steps": 30, "firl_expert_resample": FIRL_EXPERT_RESAMPLE},
                {"hidden": (64, 64), "batch_size": 100, "start_steps": 1000}),
                short=50, long=200, eval_every=2, transfer_steps=40_000),
            TaskBudget("Reacher-v5", 8, 5, _learner(
                {"env_steps": 400, "agent_trajectories": 10, "reward_lr": 1e-3, "eval_episodes": 10,
                 "disc_steps": 30, "firl_expert_resample": FIRL_EXPERT_RESAMPLE},
                {"hidden": (64, 64), "batch_size": 100, "start_steps": 1000}),
                short=20, long=50, eval_every=2, transfer_steps=16_000),
            TaskBudget("HalfCheetah-v5", 8, 5, _learner(
                {"env_steps": 1000, "agent_trajectories": 3, "reward_lr": 1e-3, "eval_episodes": 3,
                 "disc_steps": 50, "firl_expert_resample": FIRL_EXPERT_RESAMPLE},
                {"hidden": (64, 64), "batch_size": 100, "start_steps": 2000}),
                short=200, long=1000, eval_every=4, transfer_steps=40_000, seeds=(0, 1)),
        ),
        seeds=(0, 1, 2), clients=(3, 5), methods=BASELINES,
        fig2_task="Reacher-v5", fig2_clients=(3, 5, 10),
        fig3_length_task="Reacher-v5", fig3_lengths=(10, 20, 30, 50),
        fig3_t_task="Reacher-v5", fig3_ts=(1, 5, 10, 25),
        fig4_tasks=("Pendulum-v1", "Reacher-v5"),
        transfer_tasks=("Pendulum-v1", "Reacher-v5"),
        note="64x64 SAC, lr 1e-3 reward steps, 30-50 discriminator steps per local step; "
             "Pendulum-v1 at the budget of docs/pendulum-results.md (40k SAC steps per client), "
             "Reacher-v5 at 16k, HalfCheetah-v5 at 40k (the paper: 5M); " + _FIRL_NOTE + "."),
    # The paper's numbers (Section V and its Table I of hyper-parameters); not expected to finish
    # on this machine (see --dry-run).
    "paper": Tier(
        name="paper", data_root="data/paper",
        tasks=tuple(
            TaskBudget(env, 200, 5, _learner(
                {"env_steps": 5000, "agent_trajectories": 10, "eval_episodes": 10,
                 "firl_expert_resample": FIRL_EXPERT_RESAMPLE},
                {"hidden": (256, 256), "batch_size": 100, "start_steps": 10_000}),
                short=200, long=1000, eval_every=10, transfer_steps=1_000_000)
            for env in ("Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "Walker2d-v5")),
        seeds=(0, 1, 2), clients=(3, 5), methods=BASELINES,
        fig2_task="Hopper-v5", fig2_clients=(3, 5, 10, 30),
        fig3_length_task="Walker2d-v5", fig3_lengths=(200, 400, 600, 800, 1000),
        fig3_t_task="Ant-v5", fig3_ts=(5, 10, 20, 50),
        fig4_tasks=("Ant-v5", "Walker2d-v5"),
        transfer_tasks=("Hopper-v5",),
        note="M = 200, T = 5, 5,000 env steps per local step, 10 agent trajectories, 256x256 "
             "SAC (batch 100), 64x64 reward, one trajectory of 200 or 1000 steps per client; "
             + _FIRL_NOTE + "."),
}


# -- cells ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Cell:
    """One run (``kind`` "run") or one reward transfer from that run's learned reward
    (``kind`` "transfer"; method ``true_reward``: SAC on the true reward, the same budget)."""

    task: str
    clients: int
    length: int
    method: str
    seed: int
    rounds: int
    local_steps: int
    kind: str = "run"

    @property
    def name(self) -> str:
        base = (f"n{self.clients}_L{self.length}_M{self.rounds}_T{self.local_steps}_"
                f"{self.method}_s{self.seed}")
        return base if self.kind == "run" else f"{base}_transfer"

    def path(self, cells_dir: Path) -> Path:
        return cells_dir / self.task.replace("/", "_") / f"{self.name}.json"

    def source(self) -> Cell:
        """The run a transfer reads its learned reward from."""
        return replace(self, kind="run")


def _methods_for(tier: Tier, env_id: str, methods: Sequence[str]) -> list[str]:
    """Finite MDPs have only the ML-IRL family (no baselines)."""
    if is_finite(env_id):
        return [m for m in methods if METHODS[m][0] == "mlirl"]
    return list(methods)


def exp_cells(tier: Tier, exp: str, tasks: Sequence[str] | None = None,
              seeds: Sequence[int] | None = None,
              methods: Sequence[str] | None = None) -> list[Cell]:
    """The cells ``exp`` reads, in run order (a transfer after its source run); with
    ``methods``, only theirs (a transfer cell counts as its source's method)."""
    def wanted(env_id: str) -> bool:
        return not tasks or env_id in tasks

    def seeds_for(env_id: str) -> tuple[int, ...]:
        """The exact finite learner is deterministic (its seed only drives sampled gradients):
        one seed says it all."""
        budget = tier.task(env_id)
        chosen = tuple(seeds) if seeds else (budget.seeds or tier.seeds)
        exact = is_finite(env_id) and budget.learner.finite.gradient == "exact"
        return chosen[:1] if exact else chosen

    cells: list[Cell] = []
    if exp == "table1":
        for t in tier.tasks:
            if not wanted(t.env_id):
                continue
            for n in tier.clients:
                for length in (t.short, t.long):
                    for m in _methods_for(tier, t.env_id, tier.methods):
                        cells += [Cell(t.env_id, n, length, m, s, t.rounds, t.local_steps)
                                  for s in seeds_for(t.env_id)]
    elif exp == "fig2" and wanted(tier.fig2_task):
        t = tier.task(tier.fig2_task)
        cells = [Cell(t.env_id, n, t.long, m, s, t.rounds, t.local_steps)
                 for n in tier.fig2_clients for m in ("fmlirl", "mlirl_alone")
                 for s in seeds_for(t.env_id)]
    elif exp == "fig3":
        n = tier.clients[0]
        if wanted(tier.fig3_length_task):
            t = tier.task(tier.fig3_length_task)
            cells += [Cell(t.env_id, n, length, "fmlirl", s, t.rounds, t.local_steps)
                      for length in tier.fig3_lengths for s in seeds_for(t.env_id)]
        if wanted(tier.fig3_t_task):
            t = tier.task(tier.fig3_t_task)
            total = t.rounds * t.local_steps  # M * T local steps held fixed across T
            cells += [Cell(t.env_id, n, t.long, "fmlirl", s, max(1, total // k), k)
                      for k in tier.fig3_ts for s in seeds_for(t.env_id)]
    elif exp == "fig4":
        for env_id in tier.fig4_tasks:
            if wanted(env_id):
                t = tier.task(env_id)
                cells += [Cell(env_id, tier.clients[0], t.long, m, s, t.rounds, t.local_steps)
                          for m in ("fmlirl", "q_only", "reward_only") for s in seeds_for(env_id)]
    elif exp == "transfer":
        for env_id in tier.transfer_tasks:
            if not wanted(env_id):
                continue
            t = tier.task(env_id)
            for src in tier.transfer_sources:
                for s in seeds_for(env_id):
                    run = Cell(env_id, tier.clients[0], t.long, src, s, t.rounds, t.local_steps)
                    if src != "true_reward":  # the run whose learned reward is transferred
                        cells.append(run)
                    cells.append(replace(run, kind="transfer"))
    elif exp not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {exp!r}; choose from {EXPERIMENTS} or all")
    return [c for c in cells if not methods or c.method in methods]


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


def _pools(tier: Tier, env_id: str) -> list[Shard]:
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
    pools = _pools(tier, env_id)
    n = len(pools)
    return [cut_trajectory(pools[i % n], i // n, length) for i in range(clients)]


# -- running cells ----------------------------------------------------------------------------
def git_state() -> dict[str, Any]:
    """The commit (git rev-parse HEAD) and whether tracked files had changes, apart from those
    under ``docs/results/`` (benchmark outputs: a concurrent run's report rewrite is no change to
    the code that made a cell)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True).stdout

    try:
        return {"sha": git("rev-parse", "HEAD").strip(),
                "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--",
                                      ":(top)", ":(top,exclude)docs/results").strip())}
    except (OSError, subprocess.CalledProcessError):
        return {"sha": "unknown", "dirty": None}


@functools.cache
def code_state() -> dict[str, Any]:
    """:func:`git_state` as it was when this process first asked (``run_cells`` asks before its
    first cell): the code a long run executes is the code it imported, whatever is committed
    while it runs."""
    return git_state()


def write_atomic(path: Path, record: dict[str, Any]) -> None:
    """Write JSON to a temporary file in the same folder and rename it over ``path``: a crash
    leaves either no cell or a whole one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(record, f, indent=1)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_cell(path: Path) -> dict[str, Any] | None:
    """A finished cell, or None if absent or unreadable (a cell to redo)."""
    try:
        record: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if record.get("version") == CELL_VERSION and "result" in record else None


def method_config(budget: TaskBudget, method: str) -> LearnerConfig:
    """The task's learner with ``irl.method`` of ``method`` (validated afresh, so f-IRL gets its
    state-only reward unless the tier sets reward_input)."""
    data = budget.learner.model_dump(mode="json", exclude_unset=True)
    data.setdefault("irl", {})["method"] = METHODS[method][0]
    return LearnerConfig.model_validate(data)


def _common(tier: Tier, cell: Cell, command: str, t0: float) -> dict[str, Any]:
    return {"version": CELL_VERSION, "tier": tier.name, "cell": asdict(cell), "name": cell.name,
            "commit": code_state(), "command": command, "wall_seconds": time.perf_counter() - t0,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def run_cell(tier: Tier, cell: Cell, cells_dir: Path, command: str,
             progress: bool = False) -> dict[str, Any]:
    """Run one federation cell and return its record (not yet written)."""
    from fmlirl.irl.federation import RunSpec, client_seed, simulate

    t0 = time.perf_counter()
    budget = tier.task(cell.task)
    shards = client_shards(tier, cell.task, cell.clients, cell.length)
    learner = method_config(budget, cell.method)
    aggregate = METHODS[cell.method][1]
    work = cells_dir / cell.task.replace("/", "_") / "work" / cell.name
    history: list[dict[str, Any]] = []
    summary = simulate(RunSpec(cell.task, shards, cell.rounds, cell.local_steps, aggregate,
                               seed=cell.seed, eval_every=budget.eval_every, learner=learner),
                       work, progress=progress, on_round=history.append, plot=False)
    finite = is_finite(cell.task)
    pools = _pools(tier, cell.task)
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
        "expert_return_per_client": summary["expert_return_per_client"],
        "demo_return_per_client": [s.meta.get("demo_return") for s in shards],
        "expert_best_return": expert_best, "random_return": rand,
        "normalised_return": (summary["true_return_mean"] - rand) / (expert_best - rand)
        if expert_best != rand else None,
        "curve": curve,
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


def run_transfer(tier: Tier, cell: Cell, cells_dir: Path, command: str,
                 source: dict[str, Any] | None) -> dict[str, Any]:
    """A fresh SAC trained only on the learned reward of ``source`` (or, for ``true_reward``,
    on the true reward), for the task's ``transfer_steps``, evaluated on the true reward."""
    import torch

    from fmlirl.common.tensors import load_tensors
    from fmlirl.irl.continuous import EVAL_SEED, ContinuousLearner
    from fmlirl.irl.learner import make_learner
    from fmlirl.irl.sac import evaluate_rollouts, train_sac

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
        learner = make_learner(cell.task, shards, method_config(budget, cell.method), seed)
        if not isinstance(learner, ContinuousLearner):
            raise ConfigError(f"{cell.method}: no SAC on a learned reward to transfer")
        learner.set_groups({"reward": {k: v.to(torch.float32) for k, v in reward.items()}})
        learner._sac_steps(budget.transfer_steps)  # SAC steps on r_theta only, no reward step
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
    """Run every missing cell (finished ones are skipped); returns how many ran and were kept."""
    from tqdm import tqdm

    code_state()  # the commit of the code this process runs, before any cell
    ran = kept = 0
    for cell in tqdm(cells, desc=f"cells ({tier.name})", unit="cell", disable=not progress):
        path = cell.path(cells_dir)
        if read_cell(path) is not None:
            kept += 1
            continue
        if cell.kind == "run":
            record = run_cell(tier, cell, cells_dir, command, progress=progress)
        else:
            source = None if cell.method == "true_reward" else read_cell(cell.source().path(cells_dir))
            record = run_transfer(tier, cell, cells_dir, command, source)
        write_atomic(path, record)
        ran += 1
        if on_cell is not None:
            on_cell(cell, record)
    return {"ran": ran, "kept": kept}


def data_status(tier: Tier, env_id: str, clients: int, length: int) -> str:
    """Whether the task's pools hold ``clients`` clients' trajectories of ``length`` steps."""
    from fmlirl.common.shards import ShardError

    try:
        pools = _pools(tier, env_id)
        for i in range(clients):
            cut_trajectory(pools[i % len(pools)], i // len(pools), length)
    except (ConfigError, ShardError) as e:
        return f"NOT READY: {e}"
    return (f"ok ({len(pools)} levels x {min(p.num_trajectories for p in pools)} trajectories of "
            f"{pools[0].observations.shape[1]} steps under {Path(tier.data_root) / env_id})")


def with_overrides(tier: Tier, overrides: Sequence[str]) -> Tier:
    """``tier`` with each ``KEY=VALUE`` (a dotted LearnerConfig field, the value JSON or a bare
    string) applied to every task's learner, validated, and named in the tier's note."""
    tasks = []
    for t in tier.tasks:
        data = t.learner.model_dump(mode="json", exclude_unset=True)
        for item in overrides:
            key, sep, raw = item.partition("=")
            parts = key.strip().split(".")
            if not sep or len(parts) != 2 or not all(parts):
                raise ConfigError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. irl.reward_lr=1e-4")
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                value = raw
            data.setdefault(parts[0], {})[parts[1]] = value
        try:
            learner = LearnerConfig.model_validate(data)
        except ValidationError as e:
            raise ConfigError(f"--set {' '.join(overrides)} for {t.env_id}: {e}") from None
        tasks.append(replace(t, learner=learner))
    return replace(tier, tasks=tuple(tasks),
                   note=f"{tier.note} Variant: {', '.join(overrides)} on every task.")


# -- command line -----------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench paper", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tier", choices=sorted(TIERS), default="quick")
    p.add_argument("--exp", nargs="+", default=["all"], choices=[*EXPERIMENTS, "all"])
    p.add_argument("--tasks", nargs="+", help="only these env ids")
    p.add_argument("--seeds", type=int, nargs="+", help="override the tier's seeds")
    p.add_argument("--cells-dir", help="default docs/results/<tier>/cells (committed with the "
                   "reports, so that a tier run over several sessions resumes from them)")
    p.add_argument("--out", help="reports; default docs/results/<tier>")
    p.add_argument("--dry-run", action="store_true", help="list the cells and estimates only")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the reports from the cells already on disk")
    p.add_argument("--methods", nargs="+", help="only the cells of these methods (a transfer "
                   "cell counts as its source's method)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a learner setting for every task of the tier, e.g. irl.reward_lr=1e-4 "
                   "(repeatable; needs --variant)")
    p.add_argument("--extra-methods", nargs="+", default=[], choices=sorted(METHODS),
                   metavar="METHOD", help="Table I methods the tier does not list, e.g. firl_rkl "
                   "firl_js (needs --variant)")
    p.add_argument("--variant", help="name of a --set / --extra-methods experiment: its cells "
                   "and reports go to docs/results/<tier>/variants/<name>/, apart from the tier's")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    tier = TIERS[args.tier]
    if bool(args.overrides or args.extra_methods) != bool(args.variant):
        raise ConfigError("--set / --extra-methods and --variant go together (a variant's cells "
                          "must not mix with the tier's)")
    base = f"docs/results/{tier.name}"
    if args.variant:
        if not re.fullmatch(r"[a-z0-9][a-z0-9_.-]{0,63}", args.variant):
            raise ConfigError(f"--variant {args.variant!r}: use lower-case letters, digits, . _ -")
        if args.overrides:
            tier = with_overrides(tier, args.overrides)
        extra = [m for m in dict.fromkeys(args.extra_methods) if m not in tier.methods]
        if extra:
            tier = replace(tier, methods=(*tier.methods, *extra),
                           note=f"{tier.note} Variant: Table I adds {', '.join(extra)}.")
        base = f"{base}/variants/{args.variant}"
    exps = list(EXPERIMENTS) if "all" in args.exp else list(args.exp)
    cells_dir = Path(args.cells_dir or f"{base}/cells")
    out = Path(args.out or base)
    for t in args.tasks or []:
        tier.task(t)
    if args.dry_run:
        from fmlirl.irl.bench_paper_cost import dry_run

        print("\n".join(dry_run(tier, exps, args.tasks, args.seeds, cells_dir, args.methods)))
        return 0
    import torch

    from fmlirl.irl.bench_paper_report import write_reports

    def chosen(exp: str) -> list[Cell]:
        return exp_cells(tier, exp, args.tasks, args.seeds, args.methods)

    every = [c for exp in exps for c in chosen(exp)]
    if not every:
        raise ConfigError("no cells match --exp/--tasks/--methods")
    missing = [f"{env_id}: {status}" for env_id in dict.fromkeys(c.task for c in every)
               if (status := data_status(tier, env_id, max(c.clients for c in every if c.task == env_id),
                                         max(c.length for c in every if c.task == env_id))
                   ).startswith("NOT READY")]
    if missing and not args.report_only:
        raise ConfigError("demonstrations missing (run the others with --tasks):\n  " + "\n  ".join(missing))
    torch.set_num_threads(1)
    command = "fml bench paper " + shlex.join(sys.argv[3:] if argv is None else argv)
    t0 = time.perf_counter()
    counts = {"ran": 0, "kept": 0}
    for exp in [] if args.report_only else exps:
        c = run_cells(tier, chosen(exp), cells_dir, command,
                      progress=not args.no_progress)
        counts = {k: counts[k] + c[k] for k in counts}
    wall = time.perf_counter() - t0
    # Reports cover every cell of the tier on disk, not only this invocation's --tasks.
    report_seeds = sorted({*tier.seeds, *(args.seeds or [])})
    written = write_reports(tier, exps, cells_dir, out, command, wall, None, report_seeds,
                            readme=not args.variant)
    print(f"{counts['ran']} cells ran, {counts['kept']} kept, {wall:.0f} s; wrote "
          + ", ".join(str(w) for w in written))
    return 0

