"""Expert demonstrations at several expertise levels (non-iid clients, the paper's Data 1-7).

Finite MDPs need no training: the expert of level beta is the soft-optimal policy of beta times
the true reward (a Boltzmann temperature of 1/beta), so a larger beta is a more skilled expert.
Continuous tasks: a SAC agent trained on the true reward, with checkpoints along the way; each
checkpoint is an expertise level.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fmlirl.common.shards import Shard, save_shard
from fmlirl.irl import soft
from fmlirl.irl.finite import default_gamma
from fmlirl.irl.mdp import GRIDWORLD_ID, make_mdp

# Expertise levels per finite env: (name, beta), best first; trajectory length per env.
FINITE_LEVELS: dict[str, tuple[tuple[str, float], ...]] = {
    GRIDWORLD_ID: (("expert", 50.0), ("medium", 8.0), ("novice", 3.0)),
    "FrozenLake8x8-v1": (("expert", 1000.0), ("medium", 300.0), ("novice", 100.0)),
}
FINITE_LENGTH = {GRIDWORLD_ID: 60, "FrozenLake8x8-v1": 600}


def finite_expert_shards(env_id: str, out_dir: Path, trajectories: int = 5,
                         length: int | None = None, seed: int = 0,
                         levels: Sequence[tuple[str, float]] | None = None) -> list[Path]:
    """Write one shard per expertise level; return their paths (best level first)."""
    mdp = make_mdp(env_id)
    gamma = default_gamma(env_id)
    length = length or FINITE_LENGTH.get(env_id, 100)
    levels = levels or FINITE_LEVELS.get(env_id) or (("expert", 100.0), ("medium", 20.0),
                                                     ("novice", 5.0))
    rng = np.random.default_rng(seed)
    paths = []
    for i, (name, beta) in enumerate(levels):
        policy = soft.boltzmann_policy(soft.soft_value_iteration(mdp.P, beta * mdp.R, gamma))
        states, actions = mdp.sample_trajectories(policy, trajectories, length, rng)
        meta: dict[str, Any] = {
            "env_id": env_id, "expertise": name, "level": i, "beta": beta, "gamma": gamma,
            "mean_return": soft.policy_return(mdp.P, mdp.R, policy, mdp.eta, gamma),
            "return_kind": "exact discounted return of the expert policy",
            "source": f"soft-optimal policy of {beta} x true reward, seed {seed}",
        }
        shard = Shard(states, actions, np.full(trajectories, length, dtype=np.int64), meta,
                      rewards=mdp.R[states, actions].astype(np.float32))
        path = out_dir / f"{i}_{name}.npz"
        save_shard(path, shard)
        paths.append(path)
    (out_dir / "experts.json").write_text(json.dumps(
        [json.loads(json.dumps(_meta(p))) for p in paths], indent=2) + "\n")
    return paths


def _meta(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        meta: dict[str, Any] = json.loads(str(z["meta"]))
    meta["file"] = path.name
    return meta
