"""What an ``fml experts`` run costs per step on each locomotion task, measured side by side.

    python scripts/expert_cost.py [ENV ...]   (default Hopper-v5 Walker2d-v5 Ant-v5 Humanoid-v5)

For every task, twice: 3,000 training steps of the experts' SAC (128x128, batch 128, one update
per step, after 1,000 random steps; one torch thread), then 2,000 steps of acting and stepping
the env (an evaluation's cost). Prints ms per step; compare the tasks by their ratios to Hopper
(measured in the same run), not by the absolute numbers, when the machine is shared.
"""

from __future__ import annotations

import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from fmlirl.irl.sac import SAC, SACConfig, train_sac

TRAIN_FROM, TRAIN_TO, ACT_STEPS = 1000, 4000, 2000


def probe(env_id: str) -> tuple[float, float]:
    marks: dict[int, float] = {}

    def mark(step: int, sac: SAC) -> None:
        if step in (TRAIN_FROM, TRAIN_TO):
            marks[step] = time.perf_counter()

    config = SACConfig(hidden=(128, 128), batch_size=128, start_steps=TRAIN_FROM)
    sac, _ = train_sac(env_id, TRAIN_TO, config, 0, progress=False, callback=mark)
    train_ms = (marks[TRAIN_TO] - marks[TRAIN_FROM]) / (TRAIN_TO - TRAIN_FROM) * 1e3
    env = gym.make(env_id)
    obs = np.ravel(env.reset(seed=1)[0])
    t0 = time.perf_counter()
    for _ in range(ACT_STEPS):
        obs, _, terminated, truncated, _ = env.step(sac.to_env(sac.act(obs)))
        obs = np.ravel(env.reset()[0] if terminated or truncated else obs)
    return train_ms, (time.perf_counter() - t0) / ACT_STEPS * 1e3


def main(envs: list[str]) -> None:
    torch.set_num_threads(1)
    out: dict[str, list[tuple[float, float]]] = {}
    for _ in range(2):
        for env_id in envs:
            train_ms, act_ms = probe(env_id)
            out.setdefault(env_id, []).append((train_ms, act_ms))
            print(f"{env_id}: train {train_ms:.3f} ms/step, act + env step {act_ms:.3f} ms/step",
                  flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:] or ["Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5"])
