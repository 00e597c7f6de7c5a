"""fml-server + 3 fml-client processes over real gRPC reproduce ``simulate`` to 1e-6, also with
the settings only a networked run exercises: weighting by demonstration count, ``eval_every > 1``,
client sampling (``clients_per_round``) with more clients joining mid-run than ``min_clients``.

The processes talk the secure setup, as deployed: mutual TLS with certificates from
``fml credentials init`` and a token per client, checked on every call.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
import torch

from fmlirl.common.shards import load_shard, save_shard
from fmlirl.common.tensors import load_tensors
from fmlirl.irl.config import RunSettings
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import simulate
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
        # Bytes on the wire: every group's share of the request messages, above its encoded and
        # its raw bytes, and the ratio to the raw parameters of one copy per update.
        win, raw = row["wire_bytes_in"], row["raw_bytes"]
        assert set(win) == set(groups) and sum(win.values()) > sum(row["bytes_in"].values())
        for g in groups:
            assert win[g] > row["bytes_in"][g] > raw[g] * row["updates"] > 0
            assert row["wire_ratio_in"][g] == pytest.approx(win[g] / (raw[g] * row["updates"]),
                                                            abs=1e-6)
        if row["round"] > 1:
            assert set(row["bytes_out"]) == set(groups)
            assert set(row["wire_ratio_out"]) == set(groups)
            assert all(r > 1 for r in row["wire_ratio_out"].values())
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


# ---------------------------------------------------------------------------------------------
# Run settings over the network.

def unequal_shards(tmp: Path, shards: list[Path]) -> list[Path]:
    """The bundled gridworld shards cut to 1, 2 and 3 demonstrations."""
    out = []
    space = space_spec(GRID)
    for i, p in enumerate(shards):
        s = load_shard(p, space)
        k = i + 1
        assert s.num_trajectories >= k
        steps = int(s.lengths[:k].max())
        cut = dataclasses.replace(
            s, observations=s.observations[:k, :steps], actions=s.actions[:k, :steps],
            lengths=s.lengths[:k],
            terminals=None if s.terminals is None else s.terminals[:k, :steps],
            rewards=None if s.rewards is None else s.rewards[:k, :steps])
        path = tmp / f"shard{i}.npz"
        save_shard(path, cut)
        out.append(path)
    return out


def test_weighting_by_demos_and_eval_every_equal_simulate(
        tmp_path: Path, cluster: Cluster, read_rows: Rows, bundled: Callable[[str], list[Path]]) -> None:
    shards = unequal_shards(tmp_path, bundled(GRID))
    flags = ["--rounds", "5", "--local-steps", "2", "--weighting", "demos", "--eval-every", "2"]
    run_dir = cluster.run(GRID, shards, flags, seed=1)
    sim, out = simulated(tmp_path, shards, GRID, 5, 2, {"weighting": "demos", "eval_every": 2},
                         seed=1)
    assert max_diff(load_tensors(run_dir / "reward.safetensors"),
                    load_tensors(out / "reward.safetensors")) <= 1e-6
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["true_return_per_client"] == pytest.approx(sim["true_return_per_client"], abs=1e-6)
    net, ref = read_rows(run_dir), read_rows(out)
    assert [r["round"] for r in net] == [1, 2, 3, 4, 5]
    # Evaluated after rounds 2, 4 and the last, exactly where simulate evaluates.
    evaluated = [r["round"] for r in net if "true_return_mean" in r]
    assert evaluated == [r["round"] for r in ref if "true_return_mean" in r] == [2, 4, 5]
    for n, s in zip(net, ref, strict=True):
        if "true_return_mean" in s:
            assert n["true_return_mean"] == pytest.approx(s["true_return_mean"], abs=1e-6)
    # Weighting by demonstrations is not uniform: the same run with 1/N weights ends elsewhere.
    _, uni = simulated(tmp_path / "uniform", shards, GRID, 5, 2, {"eval_every": 2}, seed=1)
    assert max_diff(load_tensors(run_dir / "reward.safetensors"),
                    load_tensors(uni / "reward.safetensors")) > 1e-4


def test_sampling_with_clients_joining_mid_run(tmp_path: Path, cluster: Cluster, read_rows: Rows,
                                               bundled: Callable[[str], list[Path]]) -> None:
    shards = bundled(GRID)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    rounds = 300  # enough for the late clients' processes to start and join well before the end
    server, port = cluster.server(run_dir, ["--env", GRID, "--rounds", str(rounds),
                                            "--local-steps", "1", "--min-clients", "1",
                                            "--clients-per-round", "2", "--seed", "4",
                                            "--final-grace-s", "20"])
    first = cluster.client(shards[0], port, 0, seed=4)
    # The others join once round 2 has closed: more clients than min_clients, mid-run.
    end = time.monotonic() + 60
    while not (run_dir / "state.json").is_file() or json.loads(
            (run_dir / "state.json").read_text())["round_done"] < 2:
        assert time.monotonic() < end and server.poll() is None, cluster.log("server")
        time.sleep(0.05)
    late = [cluster.client(shards[i], port, i, seed=4) for i in (1, 2)]
    codes = cluster.wait_all([first, *late, server], 120)
    assert codes == [0, 0, 0, 0], "\n".join(cluster.log(n) for n in ("server", "client0",
                                                                       "client1", "client2"))
    rows = read_rows(run_dir)
    assert [r["round"] for r in rows] == list(range(1, rounds + 1))
    for r in rows:
        assert r["missing"] == [] and r["updates"] == len(r["selected"])
    assert rows[0]["selected"] == [0] and rows[1]["selected"] == [0]
    joined = next(i for i, r in enumerate(rows) if len(r["selected"]) == 2)
    assert joined < rounds - 50, "the late clients joined too late to test sampling"
    sampled = [r["selected"] for r in rows[joined + 20:]]
    assert all(len(s) == 2 for s in sampled)  # once all three are live: 2 of 3 sampled
    assert len({tuple(s) for s in sampled}) == 3  # every pair is drawn
    for r in rows[-3:]:  # the server's draw: seeded by (seed, round), over the live clients
        rng = np.random.default_rng([4, r["round"]])
        assert sorted(int(i) for i in rng.choice([0, 1, 2], size=2, replace=False)) == r["selected"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert len(summary["true_return_per_client"]) == 3


def test_compressed_updates_network_equals_simulate(tmp_path: Path, cluster: Cluster,
                                                    read_rows: Rows,
                                                    bundled: Callable[[str], list[Path]]) -> None:
    """Each group under its own codec (int8 reward and critic, float16 actor): the clients code,
    the server decodes against the round's model, and the result is simulate's to 1e-6 (round 1
    codes the values, round 2 the deltas); the wire carries a quarter (int8) and a half (float16)
    of the raw bytes, plus the names and headers (a large share of these 16x16 networks)."""
    shards = bundled(PENDULUM)
    codecs = {"reward": "int8", "critic": "int8", "actor": "float16"}
    flags = [f for g, c in codecs.items() for f in (f"--compression.{g}", c)]
    run_dir = cluster.run(PENDULUM, shards, ["--rounds", "2", "--local-steps", "1", *TINY_SAC,
                                             *flags], timeout_s=90)
    sim, out = simulated(tmp_path, shards, PENDULUM, 2, 1, {**TINY_LEARNER,
                                                             "compression": codecs})
    assert max_diff(load_tensors(run_dir / "reward.safetensors"),
                    load_tensors(out / "reward.safetensors")) <= 1e-6
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["true_return_per_client"] == pytest.approx(sim["true_return_per_client"], abs=1e-4)
    # Compression changed the run: uncompressed, the same seeds end elsewhere.
    _, plain = simulated(tmp_path / "plain", shards, PENDULUM, 2, 1, TINY_LEARNER)
    assert max_diff(load_tensors(out / "reward.safetensors"),
                    load_tensors(plain / "reward.safetensors")) > 1e-6
    for row in read_rows(run_dir):
        ratio = row["wire_ratio_in"]
        assert 0.25 < ratio["critic"] < 0.36 and 0.25 < ratio["reward"] < 0.36
        assert 0.50 < ratio["actor"] < 0.70
        assert set(row["received"]["groups"]["reward"]) == set(
            load_tensors(out / "reward.safetensors")) | {"#int8-scales"}


@pytest.mark.parametrize("rounds", [1, 2])
def test_secure_aggregation_network_equals_simulate(tmp_path: Path, cluster: Cluster,
                                                    read_rows: Rows,
                                                    bundled: Callable[[str], list[Path]],
                                                    rounds: int) -> None:
    """``--privacy.secure-aggregation``: fml-server and 3 fml-client processes (mutual TLS) mask
    every group (reward, critic, actor) and the server decodes only their sum; the final reward
    is simulate's under secure aggregation to 1e-6. Against the plain run: after one round the
    aggregate is the plain mean to the fixed-point resolution (2^-24 a coordinate, plus the
    float32 rounding of the result); a second round's SAC steps from the rounded model amplify
    that (measured: 3.0e-6 after 2 rounds of 1 local step).
    """
    shards = bundled(PENDULUM)
    run_dir = cluster.run(PENDULUM, shards, ["--rounds", str(rounds), "--local-steps", "1",
                                             *TINY_SAC, "--privacy.secure-aggregation"],
                          timeout_s=90)
    secure = {**TINY_LEARNER, "privacy": {"secure_aggregation": True}}
    sim, out = simulated(tmp_path, shards, PENDULUM, rounds, 1, secure)
    net = load_tensors(run_dir / "reward.safetensors")
    assert max_diff(net, load_tensors(out / "reward.safetensors")) <= 1e-6
    _, plain = simulated(tmp_path / "plain", shards, PENDULUM, rounds, 1, TINY_LEARNER)
    assert 0 < max_diff(net, load_tensors(plain / "reward.safetensors")) <= (
        2 ** -23 if rounds == 1 else 1e-5)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["true_return_per_client"] == pytest.approx(sim["true_return_per_client"], abs=1e-4)
    rows = read_rows(run_dir)
    assert len(rows) == rounds
    for row in rows:
        assert row["secagg"]["survivors"] == [0, 1, 2] and row["updates"] == 3
        assert {g: set(ts) for g, ts in row["received"]["groups"].items()} == {
            g: {"#masked"} for g in ("reward", "critic", "actor")}
