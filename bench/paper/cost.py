"""The cost model of ``fml bench paper --dry-run``: every cell's env-step budget and estimated
wall time, from per-operation costs measured on this machine."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym

from fmlirl.bench.paper.cells import blocked_transfer, data_status, read_cell
from fmlirl.bench.paper.tiers import METHODS, Cell, Tier, exp_cells, is_finite, method_config
from fmlirl.irl.lockstep import LOCKSTEP_MAX_WIDTH

# Per-operation costs in ms, measured 2026-12-13 on this machine at 1 torch thread while another
# job used the second core (a throwaway probe timing SAC.update at batch 100, one env step
# with one actor forward, one discriminator step): noisy by 20-35%.
UPDATE_MS = {64: 1.0, 128: 1.8, 256: 3.0}  # SAC update by hidden width (batch 100)
STEP_MS = {"Pendulum-v1": 0.10, "Reacher-v5": 0.19, "HalfCheetah-v5": 0.16, "Hopper-v5": 0.22,
           "Walker2d-v5": 0.29, "Ant-v5": 0.34, "Humanoid-v5": 0.49}
DISC_MS = {"firl": 6.0, "gail": 3.5}  # residual f-IRL disc (batch 800), GAIL (batch 256, penalty)
# One exact local step with its share of the round's evaluation (fml simulate of the bundled
# shards, M = 40 / 25, T = 5), measured 2026-12-15 after the occupancy sums the state chain:
# gridworld 0.5-0.75 ms, FrozenLake8x8 1.5-2.3 ms (dual, none, centralized).
FINITE_STEP_MS = {"fmlirl/Gridworld-v0": 0.7, "FrozenLake8x8-v1": 2.0}
SETUP_S = 0.1  # per learner: envs, networks
RANDOM_EPISODES = 30  # simulate scores a random policy once per cell (not counted as eval steps)
# Relabelling, buffer sampling, Python per SAC step: 1.0 reproduces docs/pendulum-results.md's
# measured dual run (3 clients, M = 16, T = 5, 500 env steps: model 155 s, measured 152 s) and a
# cpu-tier Reacher-v5 firl_fkl cell (N = 3, L = 20: model 85 s, measured 80 s). One learner's SAC
# step measured 1.11 ms (Pendulum), 1.29 ms (Reacher), 1.33 ms (HalfCheetah) against the model's
# 1.10, 1.19, 1.16; agent trajectories step their envs in lockstep and cost less than STEP_MS
# (HalfCheetah 0.095 ms, the model 0.16): per cpu-tier HalfCheetah local step, 1.62 s measured,
# 1.64 s modelled.
# The estimates assume a free core per process: with the cores shared they run up to 2x longer
# (the Reacher fmlirl cell: model 63 s, measured 128 s next to a test run).
OVERHEAD = 1.0


LOCKSTEP_GAIN = {1: 1.0, 3: 0.67, 5: 0.64, 10: 0.62}
"""What a SAC step of N clients in lockstep costs against N alone (docs/throughput.md, 64x64,
commit 6ddfa9f); fml simulate batches nets up to LOCKSTEP_MAX_WIDTH wide."""


def lockstep_gain(learners: int) -> float:
    """LOCKSTEP_GAIN at the nearest measured client count at or below ``learners``."""
    return LOCKSTEP_GAIN[max(k for k in LOCKSTEP_GAIN if k <= max(1, learners))]


@functools.cache
def episode_length(env_id: str) -> int:
    """The task's time limit (its registered max_episode_steps), 1000 if none."""
    spec = gym.spec(env_id)
    return int(spec.max_episode_steps or 1000)


def estimate(tier: Tier, cell: Cell) -> tuple[int, float]:
    """(learning env steps, estimated seconds) of one cell from the cost model above."""
    b = tier.task(cell.task)
    if is_finite(cell.task):
        n = 1 if cell.method == "centralized" else cell.clients
        return 0, n * cell.rounds * cell.local_steps * FINITE_STEP_MS.get(cell.task, 10.0) / 1e3
    learner = b.learner if cell.kind == "transfer" else method_config(b, cell.method, cell.clients)
    irl, sac = learner.irl, learner.sac
    update = UPDATE_MS.get(max(sac.hidden), 3.0 * max(sac.hidden) / 256)
    step = STEP_MS.get(cell.task, 0.3)
    ep = episode_length(cell.task)
    if cell.kind == "transfer":
        return b.transfer_steps, (b.transfer_steps * (update + step) * OVERHEAD
                                  + irl.eval_episodes * ep * step) / 1e3
    irl_method = METHODS[cell.method][0]
    learners = 1 if cell.method == "centralized" else cell.clients
    locals_ = cell.rounds * cell.local_steps
    evals = (cell.rounds // b.eval_every + (cell.rounds % b.eval_every > 0)) * irl.eval_episodes * ep
    if irl_method == "bc":
        per_local = irl.bc_steps * 1.0
        env_steps = 0
    else:
        batch = lockstep_gain(learners) if max(sac.hidden) <= LOCKSTEP_MAX_WIDTH else 1.0
        sac_ms = irl.env_steps * (step + update * sac.updates_per_step) * OVERHEAD * batch
        agent = irl.agent_trajectories * cell.length
        disc = 0.0
        if irl_method == "gail":
            disc = (irl.disc_steps or max(1, irl.env_steps // 10)) * DISC_MS["gail"]
        elif irl_method in ("fkl", "rkl", "js"):
            disc = (irl.disc_steps or 1200) * DISC_MS["firl"]
        per_local = sac_ms + agent * step + disc
        env_steps = learners * locals_ * (irl.env_steps + agent)
    seconds = learners * (locals_ * per_local + evals * step) / 1e3
    seconds += learners * SETUP_S + RANDOM_EPISODES * ep * STEP_MS.get(cell.task, 0.3) / 2e3
    return env_steps, seconds


def hms(seconds: float) -> str:
    """Seconds as 1h02m or 3m04s."""
    h, rem = divmod(int(seconds), 3600)
    return f"{h}h{rem // 60:02d}m" if h else f"{rem // 60}m{rem % 60:02d}s"


def dry_run(tier: Tier, exps: Sequence[str], tasks: Sequence[str] | None,
            seeds: Sequence[int] | None, cells_dir: Path,
            methods: Sequence[str] | None = None, clients: Sequence[int] | None = None,
            lengths: Sequence[int] | None = None) -> list[str]:
    """Every cell (of ``methods``, default all) with its env-step budget and estimated time,
    totals per experiment, and whether each task's data is there."""
    def chosen(exp: str) -> list[Cell]:
        return exp_cells(tier, exp, tasks, seeds, methods, clients, lengths)

    lines = [f"tier {tier.name}: {tier.note}", f"cells dir {cells_dir}", ""]
    every = [c for exp in exps for c in chosen(exp)]
    for env_id in dict.fromkeys(c.task for c in every):
        mine = [c for c in every if c.task == env_id]
        need_n, need_l = max(c.clients for c in mine), max(c.length for c in mine)
        lines.append(f"data {env_id} (up to {need_n} clients, L up to {need_l}): "
                     f"{data_status(tier, env_id, need_n, need_l)}")
    lines.append("")
    seen: set[str] = set()
    grand = 0.0
    for exp in exps:
        cells = chosen(exp)
        total = steps_total = 0.0
        todo = 0
        lines.append(f"== {exp}: {len(cells)} cells")
        for c in cells:
            steps, secs = estimate(tier, c)
            done = read_cell(c.path(cells_dir)) is not None
            shared = str(c.path(cells_dir)) in seen
            seen.add(str(c.path(cells_dir)))
            blocked = not done and blocked_transfer(c, cells_dir) is not None
            if not (done or shared or blocked):
                total += secs
                todo += 1
            steps_total += steps
            state = ("done" if done else "shared" if shared
                     else "blocked: its source's reward is missing" if blocked else "todo")
            lines.append(f"  {c.task:22s} {c.kind:8s} N={c.clients:<3d} L={c.length:<5d} "
                         f"M={c.rounds:<4d} T={c.local_steps:<3d} {c.method:12s} s{c.seed}  "
                         f"env steps {steps:>12,d}  ~{hms(secs):>8s}  {state}")
        grand += total
        lines.append(f"   {exp}: {todo} cells to run, ~{hms(total)} of one core "
                     f"(learning env steps {int(steps_total):,d})")
        lines.append("")
    lines.append(f"total to run: ~{hms(grand)} of one core (cells shared between experiments "
                 "counted once)")
    return lines
