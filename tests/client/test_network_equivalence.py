"""fml-server + 3 fml-client processes over real gRPC reproduce ``simulate`` to 1e-6.

The processes talk the secure setup, as deployed: mutual TLS with certificates from
``fml credentials init`` and a token per client, checked on every call.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
import torch

from fmlirl.common.shards import load_shard
from fmlirl.common.tensors import load_tensors
from fmlirl.irl.config import RunSettings
from fmlirl.irl.federation import simulate
from fmlirl.irl.learner import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID

if TYPE_CHECKING:
    from tests.conftest import Cluster

PENDULUM = "Pendulum-v1"
TINY_SAC = ["--irl.env-steps", "200", "--irl.agent-trajectories", "2", "--sac.hidden", "16,16",
            "--sac.start-steps", "100", "--irl.eval-episodes", "1"]
TINY_LEARNER = {"irl": {"env_steps": 200, "agent_trajectories": 2, "eval_episodes": 1},
                "sac": {"hidden": (16, 16), "start_steps": 100}}
Rows = Callable[[Path], list[dict[str, Any]]]
pytestmark = pytest.mark.multiprocess


def check_wire_record(rows: list[dict[str, Any]], groups: dict[str, set[str]]) -> None:
    """The server received only the declared groups and learner metrics, and counted bytes."""
    for row in rows:
        received = row["received"]
        assert {g: set(ts) for g, ts in received["groups"].items()} == groups
        assert all(k.startswith(("irl/", "sac/")) for k in received["metric_keys"])
        assert set(row["bytes_in"]) == set(groups) and all(b > 0 for b in row["bytes_in"].values())
        if row["round"] > 1:
            assert set(row["bytes_out"]) == set(groups)
        assert row["missing"] == [] and row["updates"] == 3


def simulated(tmp: Path, shards: list[Path], env_id: str, rounds: int, local_steps: int,
              learner: dict[str, Any] | None = None, seed: int = 0) -> tuple[dict[str, Any], Path]:
    """``fml simulate`` with the settings the server was given (the same preset fills the rest)."""
    spec_env = space_spec(env_id)
    settings = RunSettings.model_validate({"env": env_id, "rounds": rounds,
                                           "local_steps": local_steps, "seed": seed, **(learner or {})})
    out = tmp / "sim"
    return simulate(settings, [load_shard(p, spec_env) for p in shards], out, progress=False).summary, out


def max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def test_gridworld_network_equals_simulate(tmp_path: Path, cluster: Cluster, read_rows: Rows,
                                          bundled: Callable[[str], list[Path]]) -> None:
    shards = bundled(GRID)
    run_dir = cluster.run(GRID, shards, ["--rounds", "3", "--local-steps", "2"], seed=3)
    sim, out = simulated(tmp_path, shards, GRID, 3, 2, seed=3)
    assert max_diff(load_tensors(run_dir / "reward.safetensors"),
                    load_tensors(out / "reward.safetensors")) <= 1e-6
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("true_return_mean", "random_return"):
        assert summary[key] == pytest.approx(sim[key], abs=1e-6)
    assert summary["true_return_per_client"] == pytest.approx(sim["true_return_per_client"], abs=1e-6)
    assert summary["expert_return_per_client"] == sim["expert_return_per_client"]
    assert {k for k in sim if k != "clients"} <= set(summary)
    net_rows = read_rows(run_dir)
    assert [r["round"] for r in net_rows] == [1, 2, 3]
    sim_rows = read_rows(out)
    for n, s in zip(net_rows, sim_rows, strict=True):
        assert n["true_return_mean"] == pytest.approx(s["true_return_mean"], abs=1e-6)
        assert n["irl/reward_gap_mean"] == pytest.approx(s["irl/reward_gap_mean"], abs=1e-6)
    check_wire_record(net_rows, {"reward": {"theta"}, "critic": {"q"}})


def test_pendulum_network_equals_simulate(tmp_path: Path, cluster: Cluster, read_rows: Rows,
                                          bundled: Callable[[str], list[Path]]) -> None:
    shards = bundled(PENDULUM)
    run_dir = cluster.run(PENDULUM, shards, ["--rounds", "2", "--local-steps", "1", *TINY_SAC],
                          timeout_s=90)
    sim, out = simulated(tmp_path, shards, PENDULUM, 2, 1, TINY_LEARNER)
    assert max_diff(load_tensors(run_dir / "reward.safetensors"),
                    load_tensors(out / "reward.safetensors")) <= 1e-6
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["true_return_per_client"] == pytest.approx(sim["true_return_per_client"], abs=1e-4)
    assert summary["env_steps"] == sim["env_steps"]
    net_rows = read_rows(run_dir)
    row = net_rows[0]
    assert set(row["received"]["groups"]) == {"reward", "critic", "actor"}
    assert all(k.startswith(("irl/", "sac/")) for k in row["received"]["metric_keys"])
    assert set(row["bytes_in"]) == {"reward", "critic", "actor"}
    assert all(b > 0 for b in row["bytes_in"].values())
    assert set(net_rows[1]["bytes_out"]) == {"reward", "critic", "actor"}
