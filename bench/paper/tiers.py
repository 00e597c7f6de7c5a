"""What each tier of ``fml bench paper`` runs, as data: tasks and budgets, methods, the cells of
every experiment (Section V: Table I/II, Figures 2-4, and a reward transfer).

A *cell* is one federation run (task, clients N, trajectory length L, method, seed, M, T) or one
reward transfer. :mod:`.cells` runs and stores them, :mod:`.cost` estimates them, :mod:`.report`
reads them; this module imports none of those.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from fmlirl.common.aggregation import AggregateMode, groups_for_mode
from fmlirl.common.config import ConfigError
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.factory import is_finite as _is_finite
from fmlirl.irl.presets import FIRL_EXPERT_RESAMPLE, preset_values

CELL_VERSION = 1
is_finite: Callable[[str], bool] = functools.cache(_is_finite)  # it builds the env to look
TRANSFER_SEED = 500_000  # fresh SAC of a transfer: seed TRANSFER_SEED + run seed, apart from learning's

# method -> (irl.method, aggregation); baselines are trained per client without communication,
# except the naive federated baselines: FedAvg of behaviour cloning (the policy averaged every T
# local steps) and FedAvg of GAIL (discriminator, SAC critic and policy averaged).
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
    "fedavg_bc": ("bc", AggregateMode.DUAL),
    "fedavg_gail": ("gail", AggregateMode.DUAL),
}
LABELS = {"fmlirl": "F-ML-IRL", "mlirl_alone": "ML-IRL (alone)", "centralized": "Centralized ML-IRL",
          "bc": "BC", "gail": "GAIL", "firl_fkl": "f-IRL (FKL)", "firl_rkl": "f-IRL (RKL)",
          "firl_js": "f-IRL (JS)", "q_only": "q_only", "reward_only": "reward_only",
          "fedavg_bc": "FedAvg BC", "fedavg_gail": "FedAvg GAIL",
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
    centralized_total: bool = False
    """Centralized ML-IRL spends the federation's total budget: N times the env steps and the
    agent trajectories per local step (the same M T reward steps), so that it and F-ML-IRL
    compare like with like (the cpu tier's centralized cells spent one client's budget)."""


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
    transfer_clients: tuple[int, ...] = ()
    """Further client counts N whose F-ML-IRL and centralized rewards are transferred too (at
    the long length; every source is transferred at Table I's first N)."""
    note: str = ""
    fig2_methods: tuple[str, ...] = ("fmlirl", "mlirl_alone")

    def fig3_rounds(self, local_steps: int) -> int:
        """Figure 3's M at T = ``local_steps``: the T task's M T over T, rounded down (at least 1)."""
        t = self.task(self.fig3_t_task)
        return max(1, t.rounds * t.local_steps // local_steps)

    def fig3_uneven(self) -> list[int]:
        """Figure 3's T at which M T is not the T task's (M T not a multiple of T)."""
        t = self.task(self.fig3_t_task)
        return [k for k in self.fig3_ts if self.fig3_rounds(k) * k != t.rounds * t.local_steps]

    def task(self, env_id: str) -> TaskBudget:
        for t in self.tasks:
            if t.env_id == env_id:
                return t
        raise ConfigError(f"tier {self.name} has no task {env_id!r} (it has "
                          f"{[t.env_id for t in self.tasks]})")


def _learner(irl: dict[str, Any], sac: dict[str, Any]) -> LearnerConfig:
    return LearnerConfig.model_validate({"irl": irl, "sac": sac})


def from_preset(preset: str, env_id: str, irl: dict[str, Any] | None = None, **budget: Any) -> TaskBudget:
    """The task's budget in a preset of :mod:`fmlirl.irl.presets` (what ``fml simulate
    --preset P`` runs), with the tier's trajectory lengths, transfer and seeds; ``irl`` overrides
    settings of the preset's upper level."""
    v = preset_values(preset, env_id)
    return TaskBudget(env_id, v["rounds"], v["local_steps"], _learner({**v["irl"], **(irl or {})}, v["sac"]),
                      eval_every=v["eval_every"], **budget)


_LOG_D = {"gail_reward": "log D"}
"""GAIL's reward of the quick tier: the reference's 0.2 log D(s), as the cpu preset's (what the
committed cells ran; irl.gail_reward's default is -log(1 - D), which does not pay an agent to end
an episode)."""


_FINITE = LearnerConfig()  # exact gradient (10), the finite learner's defaults
BASELINES = ("fmlirl", "mlirl_alone", "centralized", "bc", "gail", "firl_fkl")
FEDERATED_BASELINES = ("fedavg_bc", "fedavg_gail")  # the naive federations (mujoco tier)
# Every tier's f-IRL resamples expert trajectories into its covariance (the presets' setting).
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
                 "firl_expert_resample": FIRL_EXPERT_RESAMPLE, **_LOG_D},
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
             "returns, no env steps) with a constant reward step (σ = 0: docs/theorem1.md); "
             "Pendulum-v1 runs a smoke-test budget only."),
    # Hours of one core: three continuous tasks that learn here, HalfCheetah at a reduced budget;
    # the cpu preset of `fml simulate` (irl/presets.py).
    "cpu": Tier(
        name="cpu", data_root="data/paper",
        tasks=(
            # the constant step its committed cells ran (the cpu preset now decays it, σ = 0.5)
            from_preset("cpu", "Pendulum-v1", {"reward_lr_decay": 0.0}, short=50, long=200,
                        transfer_steps=40_000),
            from_preset("cpu", "Reacher-v5", short=20, long=50, transfer_steps=16_000),
            from_preset("cpu", "HalfCheetah-v5", short=200, long=1000, transfer_steps=40_000,
                        seeds=(0, 1)),
        ),
        seeds=(0, 1, 2), clients=(3, 5), methods=BASELINES,
        fig2_task="Reacher-v5", fig2_clients=(3, 5, 10),
        fig3_length_task="Reacher-v5", fig3_lengths=(10, 20, 30, 50),
        fig3_t_task="Reacher-v5", fig3_ts=(1, 5, 10, 25),
        fig4_tasks=("Pendulum-v1", "Reacher-v5"),
        transfer_tasks=("Pendulum-v1", "Reacher-v5"),
        note="64x64 SAC, Adam reward steps at a constant lr 1e-3 (no σ), 30-50 discriminator "
             "steps per local step; "
             "Pendulum-v1 at the budget of docs/pendulum-results.md (40k SAC steps per client), "
             "Reacher-v5 at 16k, HalfCheetah-v5 at 40k (the paper: 5M); " + _FIRL_NOTE + "; GAIL's "
             "SAC reward 0.2 log D(s), the reference's (none of these tasks ends early)."),
    # The paper's numbers (Section V and its Table I of hyper-parameters), the paper preset; not
    # expected to finish on this machine (see --dry-run).
    "paper": Tier(
        name="paper", data_root="data/paper",
        tasks=tuple(from_preset("paper", env, short=200, long=1000, transfer_steps=1_000_000)
                    for env in ("Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "Walker2d-v5")),
        seeds=(0, 1, 2), clients=(3, 5), methods=BASELINES,
        fig2_task="Hopper-v5", fig2_clients=(3, 5, 10, 30),
        fig3_length_task="Walker2d-v5", fig3_lengths=(200, 400, 600, 800, 1000),
        fig3_t_task="Ant-v5", fig3_ts=(5, 10, 20, 50),
        fig4_tasks=("Ant-v5", "Walker2d-v5"),
        transfer_tasks=("Hopper-v5",),
        note="M = 200, T = 5, 5,000 env steps per local step, 10 agent trajectories, 256x256 "
             "SAC (batch 100), 64x64 reward (Adam at the reference's constant lr 1e-4, no σ), "
             "one trajectory of 200 or 1000 steps per client; "
             + _FIRL_NOTE + "; GAIL's SAC reward 0.2 (-log(1 - D(s))), which does not pay an agent "
             "to end an episode early (the reference's 0.2 log D(s) does)."),
    # About 23 hours of one core (`--dry-run`): Table I and Figure 2 on Hopper-v5 and Walker2d-v5
    # with the experts `fml experts --levels 5` made here (data/paper/<env>/); run one process
    # per core on disjoint cells (--tasks, --seeds, --methods), resumable from the committed cells.
    "mujoco": Tier(
        name="mujoco", data_root="data/paper",
        tasks=tuple(TaskBudget(env, 8, 5, _learner(
            {"env_steps": 5000, "agent_trajectories": 5, "reward_lr": 1e-3, "eval_episodes": 5,
             "firl_expert_resample": FIRL_EXPERT_RESAMPLE},
            {"hidden": (64, 64), "batch_size": 100, "start_steps": 5000}),
            short=200, long=1000, eval_every=2, transfer_steps=200_000, centralized_total=True)
            for env in ("Hopper-v5", "Walker2d-v5")),
        seeds=(0, 1, 2), clients=(3,), methods=(*BASELINES, *FEDERATED_BASELINES),
        fig2_task="Hopper-v5", fig2_clients=(3, 5, 10),
        fig2_methods=("fmlirl", "centralized", "mlirl_alone", *FEDERATED_BASELINES),
        fig3_length_task="Hopper-v5", fig3_lengths=(200, 1000),
        fig3_t_task="Hopper-v5", fig3_ts=(5,),
        fig4_tasks=("Hopper-v5",), transfer_tasks=("Hopper-v5",), transfer_clients=(3, 5, 10),
        note="M = 8, T = 5, 5,000 env steps per local step (200k per client, the paper's 5M / 25), "
             "5 agent trajectories (the paper: 10), 64x64 SAC, batch 100, 5,000 random start steps "
             "(the paper: 256x256, 10,000), 64x64 reward at Adam's constant lr 1e-3 (σ = 0: no "
             "decaying step; the paper's reference lr 1e-4 is sized for 1,000 reward steps, this "
             "tier has 40); the references' discriminator steps (f-IRL 1,200 per local step, "
             "GAIL env steps / 10 = 500); centralized ML-IRL spends the federation's total budget "
             "(N x env steps and agent trajectories per local step); " + _FIRL_NOTE + "; GAIL's SAC "
             "reward 0.2 (-log(1 - D(s))). Its experiments are table1 and fig2 (--exp table1 fig2); "
             "fig3, fig4 and transfer are single points here."),
}


# -- the cells of each experiment ------------------------------------------------------------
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
              methods: Sequence[str] | None = None, clients: Sequence[int] | None = None,
              lengths: Sequence[int] | None = None) -> list[Cell]:
    """The cells ``exp`` reads, in run order (a transfer after its source run); with
    ``methods``, only theirs (a transfer cell counts as its source's method); with ``clients``
    or ``lengths``, only the cells of those N or L."""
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
                 for n in tier.fig2_clients for m in tier.fig2_methods
                 for s in seeds_for(t.env_id)]
    elif exp == "fig3":
        n = tier.clients[0]
        if wanted(tier.fig3_length_task):
            t = tier.task(tier.fig3_length_task)
            cells += [Cell(t.env_id, n, length, "fmlirl", s, t.rounds, t.local_steps)
                      for length in tier.fig3_lengths for s in seeds_for(t.env_id)]
        if wanted(tier.fig3_t_task):
            t = tier.task(tier.fig3_t_task)
            # M * T local steps held fixed across T where T divides it (Tier.fig3_uneven: not)
            cells += [Cell(t.env_id, n, t.long, "fmlirl", s, tier.fig3_rounds(k), k)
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
            for n in (tier.clients[0], *(k for k in tier.transfer_clients if k != tier.clients[0])):
                sources = tier.transfer_sources if n == tier.clients[0] else \
                    [m for m in ("fmlirl", "centralized") if m in tier.transfer_sources]
                for src in sources:
                    for s in seeds_for(env_id):
                        run = Cell(env_id, n, t.long, src, s, t.rounds, t.local_steps)
                        if src != "true_reward":  # the run whose learned reward is transferred
                            cells.append(run)
                        cells.append(replace(run, kind="transfer"))
    elif exp not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {exp!r}; choose from {EXPERIMENTS} or all")
    return [c for c in cells if (not methods or c.method in methods)
            and (not clients or c.clients in clients) and (not lengths or c.length in lengths)]


def method_config(budget: TaskBudget, method: str, clients: int = 1) -> LearnerConfig:
    """The task's learner with ``irl.method`` of ``method`` (validated afresh, so f-IRL gets its
    state-only reward unless the tier sets reward_input); centralized ML-IRL of a task with
    ``centralized_total`` gets ``clients`` times the env steps and agent trajectories. A
    variant's server optimiser (``--set server_opt.kind=adam``) goes only to the methods that
    aggregate the groups it steps; the others have no server."""
    data = budget.learner.model_dump(mode="json", exclude_unset=True)
    irl = data.setdefault("irl", {})
    irl["method"] = METHODS[method][0]
    opt = budget.learner.server_opt
    if opt.active() and not set(opt.groups) & set(groups_for_mode(METHODS[method][1], opt.groups)):
        data.pop("server_opt", None)
    if method == "centralized" and budget.centralized_total and not is_finite(budget.env_id):
        full = budget.learner.irl
        irl["env_steps"] = full.env_steps * clients
        irl["agent_trajectories"] = full.agent_trajectories * clients
    return LearnerConfig.model_validate(data)


TASK_FIELDS = ("rounds", "local_steps", "eval_every")
"""The task budget fields a variant may set (``--set task.rounds=16``): M, T and how often to
evaluate; every other ``SECTION.FIELD`` is a LearnerConfig setting."""


def with_overrides(tier: Tier, overrides: Sequence[str]) -> Tier:
    """``tier`` with each ``KEY=VALUE`` applied to every task, validated, and named in the tier's
    note: ``task.rounds`` / ``task.local_steps`` / ``task.eval_every`` (a positive integer) set
    the task's budget, any other dotted LearnerConfig field (the value JSON or a bare string) its
    learner. A cell's name carries M and T, so cells of another budget never mix with the tier's."""
    tasks = []
    for t in tier.tasks:
        data = t.learner.model_dump(mode="json", exclude_unset=True)
        budget: dict[str, int] = {}
        for item in overrides:
            key, sep, raw = item.partition("=")
            parts = key.strip().split(".")
            if not sep or len(parts) != 2 or not all(parts):
                raise ConfigError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. irl.reward_lr=1e-4")
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                value = raw
            if parts[0] == "task":
                if parts[1] not in TASK_FIELDS:
                    raise ConfigError(f"--set {item!r}: a task's budget fields are {', '.join(TASK_FIELDS)}")
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ConfigError(f"--set {item!r}: {key.strip()} takes a positive integer")
                budget[parts[1]] = value
                continue
            data.setdefault(parts[0], {})[parts[1]] = value
        try:
            learner = LearnerConfig.model_validate(data)
        except ValidationError as e:
            raise ConfigError(f"--set {' '.join(overrides)} for {t.env_id}: {e}") from None
        tasks.append(replace(t, learner=learner, rounds=budget.get("rounds", t.rounds),
                             local_steps=budget.get("local_steps", t.local_steps),
                             eval_every=budget.get("eval_every", t.eval_every)))
    return replace(tier, tasks=tuple(tasks),
                   note=f"{tier.note} Variant: {', '.join(overrides)} on every task.")


def resolve_tier(name: str, overrides: Sequence[str] = (), extra_methods: Sequence[str] = ()) -> Tier:
    """Tier ``name`` with a variant's ``--set`` overrides and ``--extra-methods`` applied: what
    the command line describes, rebuilt the same way wherever a cell runs (a Ray worker too)."""
    tier = TIERS[name]
    if overrides:
        tier = with_overrides(tier, overrides)
    extra = [m for m in dict.fromkeys(extra_methods) if m not in tier.methods]
    if extra:
        tier = replace(tier, methods=(*tier.methods, *extra),
                       note=f"{tier.note} Variant: Table I adds {', '.join(extra)}.")
    return tier
