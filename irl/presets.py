"""Named presets: per-task settings of a run (M, T, evaluation spacing, learner) in one place.

A preset fills in every setting the user did not give (``fml simulate``, ``fml-server``, a TOML
file or ``FMLIRL_*`` variables all override it, field by field). ``cpu``, the default, sizes a
run to finish in minutes on a laptop CPU and still learn: for Pendulum-v1 the settings of
docs/pendulum-results.md (0.95 of the best expert in about three minutes), for Reacher-v5 and
HalfCheetah-v5 those of the cpu tier of ``fml bench paper``, a reduced budget of the same shape
for other continuous tasks, and the exact finite-MDP learner. ``paper`` is the paper's
Section V (M = 200, T = 5, 5,000 env steps per local step, 256x256 SAC). ``none`` applies
nothing: every field keeps its documented default (the reference code's hyper-parameters).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, Literal, get_args

from fmlirl.irl.mdp import GRIDWORLD_ID, is_finite_env

PresetValues = dict[str, Any]
"""Run fields (``rounds``, ``local_steps``, ``eval_every``) and learner sections (``irl``,
``sac``, ``finite``) as nested dicts, as a TOML file would give them."""

FIRL_EXPERT_RESAMPLE = 10
"""Expert trajectories f-IRL resamples into its covariance (the reference code's 10; 0 is Ni et
al.'s estimator as written, much weaker: docs/results/cpu/findings.md)."""


def _continuous(rounds: int, local_steps: int, eval_every: int, irl: Mapping[str, Any],
                sac: Mapping[str, Any]) -> PresetValues:
    return {"rounds": rounds, "local_steps": local_steps, "eval_every": eval_every,
            "irl": dict(irl), "sac": dict(sac)}


_SMALL_SAC = {"hidden": (64, 64), "batch_size": 100}
_LOG_D = "log D"
"""GAIL's SAC reward in the cpu preset: the reference's 0.2 log D(s), what the committed cpu-tier
cells ran (none of its tasks ends early); irl.gail_reward's own default is -log(1 - D)."""
_HALF_CHEETAH = _continuous(8, 5, 4, {
    "env_steps": 1000, "agent_trajectories": 3, "reward_lr": 1e-3, "eval_episodes": 3,
    "disc_steps": 50, "firl_expert_resample": FIRL_EXPERT_RESAMPLE, "gail_reward": _LOG_D},
    {**_SMALL_SAC, "start_steps": 2000})

CPU: dict[str, PresetValues] = {
    GRIDWORLD_ID: {"rounds": 40, "local_steps": 5},
    "FrozenLake8x8-v1": {"rounds": 25, "local_steps": 5},
    # 500 SAC steps and 5 agent trajectories per local step; small nets learn this task fastest
    # here, and the reward moves at lr 1e-3 (the reference's 1e-4 is sized for hundreds of
    # reward steps; this run has 80), decaying as eq. (12) says: the k-th step at 1e-3 / k^0.5.
    # At a constant step the reward keeps moving once the agent imitates and seed 2 collapsed
    # late (0.18); with the decay all of seeds 0-9 end at 0.93-0.96 (docs/pendulum-seeds.md).
    "Pendulum-v1": _continuous(16, 5, 2, {
        "env_steps": 500, "agent_trajectories": 5, "reward_lr": 1e-3, "reward_lr_decay": 0.5,
        "eval_episodes": 5,
        "disc_steps": 30, "firl_expert_resample": FIRL_EXPERT_RESAMPLE, "gail_reward": _LOG_D},
        {**_SMALL_SAC, "start_steps": 1000}),
    "Reacher-v5": _continuous(8, 5, 2, {
        "env_steps": 400, "agent_trajectories": 10, "reward_lr": 1e-3, "eval_episodes": 10,
        "disc_steps": 30, "firl_expert_resample": FIRL_EXPERT_RESAMPLE, "gail_reward": _LOG_D},
        {**_SMALL_SAC, "start_steps": 1000}),
    "HalfCheetah-v5": _HALF_CHEETAH,
}
CPU_FINITE: PresetValues = {"rounds": 40, "local_steps": 5}
CPU_CONTINUOUS: PresetValues = _HALF_CHEETAH
"""The ``cpu`` preset of a task it does not name: HalfCheetah-v5's budget."""

PAPER_CONTINUOUS: PresetValues = _continuous(200, 5, 10, {
    "env_steps": 5000, "agent_trajectories": 10, "eval_episodes": 10,
    "firl_expert_resample": FIRL_EXPERT_RESAMPLE},
    {"hidden": (256, 256), "batch_size": 100, "start_steps": 10_000})
"""The paper's Section V and its Table I of hyper-parameters, every continuous task."""

Preset = Literal["cpu", "paper", "none"]
PRESETS: tuple[str, ...] = get_args(Preset)
DEFAULT_PRESET: Preset = "cpu"


@functools.cache
def _finite(env_id: str) -> bool | None:
    """Whether ``env_id`` is a finite MDP; None if gymnasium does not know it (the settings'
    later checks say so with the env's own error)."""
    try:
        return is_finite_env(env_id)
    except Exception:  # an unknown or broken id: no preset values, the run's checks report it
        return None


def preset_values(name: str, env_id: str) -> PresetValues:
    """The settings preset ``name`` gives a run on ``env_id`` (a fresh copy, nested dicts)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    if name == "none":
        return {}
    if name == "cpu" and env_id in CPU:
        values = CPU[env_id]
    else:
        finite = _finite(env_id)
        if finite is None:
            return {}
        if name == "cpu":
            values = CPU_FINITE if finite else CPU_CONTINUOUS
        else:  # the paper has no finite-MDP experiments: the exact learner, cpu's M and T
            values = CPU.get(env_id, CPU_FINITE) if finite else PAPER_CONTINUOUS
    return {k: dict(v) if isinstance(v, dict) else v for k, v in values.items()}


@functools.cache
def preset_paths() -> frozenset[tuple[str, ...]]:
    """Every setting some preset fills in (``("rounds",)``, ``("irl", "env_steps")``, ...): their
    ``--help`` says the preset sets them."""
    every = [*CPU.values(), CPU_FINITE, CPU_CONTINUOUS, PAPER_CONTINUOUS]
    return frozenset((k, *((f,) if isinstance(v, dict) else ())) for values in every
                     for k, v in values.items() for f in (v if isinstance(v, dict) else [""]))


LEARNER_SECTIONS = ("finite", "irl", "sac", "dp", "server_opt", "robust", "compression")
"""The sections whose flags ``--help`` leaves to ``--help-all`` (fml simulate, fml-server)."""


def describe() -> list[str]:
    """Every preset, one line per task it names, for ``--help``."""
    lines = [f"cpu, {task}: {_flat(values)}" for task, values in CPU.items()]
    lines += [f"cpu, other continuous tasks: as HalfCheetah-v5; other finite MDPs: {_flat(CPU_FINITE)}",
              f"paper, every continuous task: {_flat(PAPER_CONTINUOUS)}; finite MDPs: as cpu",
              "none: every field keeps its own default"]
    return lines


def epilog() -> str:
    """The presets as the epilog of ``fml simulate --help`` and ``fml-server --help``."""
    return (f"presets (--preset, default {DEFAULT_PRESET}) set every setting not given, per task:\n"
            + "\n".join(f"  {line}" for line in describe())
            + "\n\nthe learner and aggregation settings ("
            + ", ".join("--" + s.replace("_", "-") + ".*" for s in LEARNER_SECTIONS)
            + ") are listed by --help-all")


def _flat(values: PresetValues) -> str:
    """``values`` as the flags that would set them."""
    def show(v: Any) -> str:
        return ",".join(map(str, v)) if isinstance(v, tuple) else f"{v:g}" if isinstance(v, float) \
            else str(v)

    parts = []
    for key, value in values.items():
        items = value.items() if isinstance(value, dict) else [("", value)]
        for k, v in items:
            name = f"{key}.{k}" if k else key
            parts.append(f"--{name.replace('_', '-')} {show(v)}")
    return " ".join(parts)
