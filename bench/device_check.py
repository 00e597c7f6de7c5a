"""``fml bench device``: the learners on another device against the CPU, for equivalence and time.

Run on a machine with a GPU (scripts/gpu_check.sh does, under ten minutes):

    fml bench device --out DIR                 # cpu against cuda
    fml bench device --devices cpu cpu --tiny  # the same code path on a CPU-only machine (tests)

Equivalence (irl/device.py's rule: draws and the replay buffer on the CPU, networks on the
device), on a small task:
1. a SAC agent built on either device starts from the same parameters, bit for bit;
2. after ``--updates`` SAC updates on the same replay buffer with the same generators, the two
   agents' parameters differ only by float rounding (relative difference, threshold 1e-4);
3. three Pendulum learners running F-ML-IRL local steps in lockstep (the batched learner of
   ``fml simulate``) and one averaging of their groups: the global reward's relative difference
   (reported; trajectories diverge slowly once actions round differently, threshold 1e-2).

Time: three local steps of one Hopper-v5 learner with 256x256 SAC (batch 256, the paper's
networks) and 2,000 SAC steps each, on each device; the first local step before them is not
timed (allocation, kernel choice, the warm-up actions). ``--tiny`` shrinks every size.
Writes ``device-check.json`` and ``device-check.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fmlirl.common.aggregation import aggregate
from fmlirl.common.shards import Shard
from fmlirl.irl.config import ContinuousConfig, LearnerConfig
from fmlirl.irl.device import DEVICES, current_device, use_device
from fmlirl.irl.factory import federated_learner, space_spec
from fmlirl.irl.federation import run_clients_local_steps
from fmlirl.irl.sac import SAC, ReplayBuffer, SACConfig

UPDATE_TOLERANCE = 1e-4
RUN_TOLERANCE = 1e-2


def _synthetic_shard(env_id: str, seed: int, n: int, length: int) -> Shard:
    """Demonstrations of ``env_id``'s shapes (their values do not matter to equivalence or time)."""
    rng, spec = np.random.default_rng(seed), space_spec(env_id)
    return Shard(rng.normal(size=(n, length, spec.obs_dim)).astype(np.float32),
                 rng.uniform(-1, 1, size=(n, length, spec.act_dim)).astype(np.float32),
                 np.full(n, length, dtype=np.int64), {"env_id": env_id})


def _flat(state: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.cat([v.reshape(-1).double() for _, v in sorted(state.items())])  # CPU groups


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / a.abs().max().clamp(min=1e-12))


def _sac_after_updates(device: str, updates: int, hidden: tuple[int, ...]) -> tuple[Any, Any]:
    """(initial, final) flat actor+critic parameters of a SAC on ``device`` after ``updates``
    updates on a fixed random buffer (Hopper's dims)."""
    use_device(device)
    obs_dim, act_dim = 11, 3
    cfg = SACConfig(hidden=hidden, batch_size=64)
    sac = SAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), cfg, seed=3)
    init = torch.cat([_flat(sac.actor_state()), _flat(sac.critic_state())])
    buffer = ReplayBuffer(obs_dim, act_dim, 4096)
    rng = np.random.default_rng(0)
    for _ in range(2048):
        buffer.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), float(rng.normal()),
                   rng.normal(size=obs_dim), bool(rng.random() < 0.05))
    for _ in range(updates):
        sac.update(buffer.sample(cfg.batch_size, sac.generator))
    return init, torch.cat([_flat(sac.actor_state()), _flat(sac.critic_state())])


def _lockstep_run(device: str, env_steps: int) -> tuple[torch.Tensor, float]:
    """The averaged reward of three Pendulum learners after two lockstep local steps on
    ``device``, and their mean agent trajectory length (the runs' state)."""
    use_device(device)
    cfg = LearnerConfig(irl=ContinuousConfig(env_steps=env_steps, agent_trajectories=2,
                                             eval_episodes=1),
                        sac=SACConfig(hidden=(64, 64), batch_size=64, start_steps=50))
    learners = [federated_learner("Pendulum-v1", [_synthetic_shard("Pendulum-v1", i, 3, 60)],
                                  cfg, 7, i) for i in range(3)]
    metrics = run_clients_local_steps(learners, 2)
    merged = aggregate([lr.get_groups(["reward"]) for lr in learners], [1.0] * 3, ["reward"])
    return _flat(merged["reward"]), float(np.mean([m["irl/agent_length"] for m in metrics]))


def _time_local_steps(device: str, local_steps: int, env_steps: int,
                      width: int) -> dict[str, float]:
    """Seconds per local step (after one untimed) of a Hopper-v5 learner, width x width SAC."""
    use_device(device)
    cfg = LearnerConfig(irl=ContinuousConfig(env_steps=env_steps, agent_trajectories=3,
                                             eval_episodes=1),
                        sac=SACConfig(hidden=(width, width), batch_size=256, start_steps=256))
    learner = federated_learner("Hopper-v5", [_synthetic_shard("Hopper-v5", 0, 5, 200)],
                                cfg, 0, 0)
    learner.local_step()  # untimed: allocation, kernel selection, the warm-up actions
    if current_device().type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(local_steps):
        learner.local_step()
    if current_device().type == "cuda":
        torch.cuda.synchronize()
    per = (time.perf_counter() - t0) / local_steps
    return {"seconds_per_local_step": per, "ms_per_env_step": 1000 * per / env_steps}


def _device_name(device: str) -> str:
    if device != "cpu" and torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s)"


def run(devices: Sequence[str], updates: int, env_steps: int, local_steps: int,
        time_env_steps: int, hidden: tuple[int, ...], time_width: int = 256) -> dict[str, Any]:
    """The check's numbers for ``devices`` (the first is the reference)."""
    ref, other = devices
    t0 = time.perf_counter()
    init_a, final_a = _sac_after_updates(ref, updates, hidden)
    init_b, final_b = _sac_after_updates(other, updates, hidden)
    reward_a, length_a = _lockstep_run(ref, env_steps)
    reward_b, length_b = _lockstep_run(other, env_steps)
    equivalence: dict[str, Any] = {
        "init_equal": bool(torch.equal(init_a, init_b)),
        "updates": updates,
        "update_relative_diff": _relative(final_a, final_b),
        "run_reward_relative_diff": _relative(reward_a, reward_b),
        "run_agent_length": [length_a, length_b],
    }
    equivalence["passed"] = bool(equivalence["init_equal"]
                                 and equivalence["update_relative_diff"] < UPDATE_TOLERANCE
                                 and equivalence["run_reward_relative_diff"] < RUN_TOLERANCE)
    timing = {d: _time_local_steps(d, local_steps, time_env_steps, time_width)
              for d in dict.fromkeys(devices)}
    use_device("cpu")
    return {"devices": list(devices), "names": {d: _device_name(d) for d in dict.fromkeys(devices)},
            "torch": torch.__version__, "equivalence": equivalence,
            "timing": {"task": "Hopper-v5", "hidden": [time_width, time_width], "batch_size": 256,
                       "env_steps_per_local_step": time_env_steps, "local_steps": local_steps,
                       **timing},
            "wall_seconds": time.perf_counter() - t0}


def markdown(result: dict[str, Any], command: str) -> str:
    eq, tm = result["equivalence"], result["timing"]
    ref, other = result["devices"]
    lines = [f"# Device check: {other} against {ref}", "",
             f"`{command}`; torch {result['torch']}; {result['wall_seconds']:.0f} s.", "",
             "| device | name |", "|---|---|",
             *[f"| {d} | {n} |" for d, n in result["names"].items()], "",
             "## Equivalence", "",
             "| check | value | threshold |", "|---|---|---|",
             f"| initial parameters equal | {eq['init_equal']} | bit for bit |",
             f"| parameters after {eq['updates']} SAC updates, max relative difference | "
             f"{eq['update_relative_diff']:.2e} | {UPDATE_TOLERANCE:g} |",
             f"| averaged reward after 2 lockstep local steps of 3 Pendulum clients | "
             f"{eq['run_reward_relative_diff']:.2e} | {RUN_TOLERANCE:g} |",
             f"| passed | {eq['passed']} | |", "",
             f"## Time: one Hopper-v5 learner, {tm['hidden'][0]}x{tm['hidden'][1]} SAC, batch "
             f"{tm['batch_size']}, {tm['env_steps_per_local_step']} SAC steps per local step", "",
             "| device | s per local step | ms per SAC step (env step + update) |", "|---|---|---|"]
    for d in dict.fromkeys(result["devices"]):
        t = tm[d]
        lines.append(f"| {d} | {t['seconds_per_local_step']:.2f} | {t['ms_per_env_step']:.2f} |")
    if ref != other:
        ratio = tm[ref]["seconds_per_local_step"] / tm[other]["seconds_per_local_step"]
        lines += ["", f"{other} is {ratio:.2f}x the speed of {ref} on this learner."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench device", description=__doc__.splitlines()[0])
    p.add_argument("--devices", nargs=2, default=["cpu", "cuda"], metavar=("REF", "OTHER"),
                   choices=DEVICES)
    p.add_argument("--tiny", action="store_true", help="small sizes: the code path, in seconds")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads on the CPU")
    p.add_argument("--out", type=Path, default=Path("."), help="where device-check.{json,md} go")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.tiny:
        result = run(args.devices, updates=5, env_steps=60, local_steps=1, time_env_steps=260,
                     hidden=(32, 32), time_width=32)
    else:
        result = run(args.devices, updates=200, env_steps=300, local_steps=3, time_env_steps=2000,
                     hidden=(256, 256))
    command = "fml bench device " + " ".join(argv if argv is not None else [])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "device-check.json").write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
    text = markdown(result, command.strip())
    (args.out / "device-check.md").write_text(text)
    print(text)
    return 0 if result["equivalence"]["passed"] else 1
