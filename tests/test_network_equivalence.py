"""fml-server + 3 fml-client processes over real gRPC reproduce ``simulate`` to 1e-6.

The processes talk the secure setup, as deployed: mutual TLS with certificates from
``fml credentials init`` and a token per client, checked on every call.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import torch

from fmlirl.common.aggregation import AggregateMode
from fmlirl.common.credentials import init_deployment
from fmlirl.common.shards import load_shard
from fmlirl.common.tensors import load_tensors
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.federation import RunSpec, simulate
from fmlirl.irl.learner import space_spec

ROOT = Path(__file__).resolve().parents[1]
GRID = "fmlirl/Gridworld-v0"
PENDULUM = "Pendulum-v1"
TINY_SAC = ["--irl.env-steps", "200", "--irl.agent-trajectories", "2", "--sac.hidden", "16,16",
            "--sac.start-steps", "100", "--irl.eval-episodes", "1"]
TINY_LEARNER = {"irl": {"env_steps": 200, "agent_trajectories": 2, "eval_episodes": 1},
                "sac": {"hidden": (16, 16), "start_steps": 100}}


def shards_of(env_id: str) -> list[Path]:
    paths = sorted((ROOT / "data" / env_id).glob("*.npz"))
    assert len(paths) == 3
    return paths


class Cluster:
    """Server and client processes of one test; everything is killed on exit."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []
        self.env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        self.env = {k: v for k, v in self.env.items() if not k.startswith("FMLIRL_")}
        self.creds = tmp / "credentials"
        init_deployment(self.creds, [f"client{i}" for i in range(3)], ["127.0.0.1"])

    def _spawn(self, args: Sequence[str], name: str) -> subprocess.Popen[bytes]:
        with (self.tmp / f"{name}.out").open("ab") as out, (self.tmp / f"{name}.err").open("ab") as err:
            p = subprocess.Popen([sys.executable, "-m", *args], stdout=out, stderr=err, env=self.env,
                                 cwd=ROOT)
        self.procs.append(p)
        return p

    def server(self, run_dir: Path, flags: Sequence[str], port: int = 0,
               timeout_s: float = 30) -> tuple[subprocess.Popen[bytes], int]:
        (run_dir / "port").unlink(missing_ok=True)
        p = self._spawn(["fmlirl.server.main", "--run-dir", str(run_dir), "--port", str(port),
                         "--credentials-dir", str(self.creds / "server"), *flags], "server")
        end = time.monotonic() + timeout_s
        while not (run_dir / "port").is_file():
            assert p.poll() is None, self.log("server")
            assert time.monotonic() < end, "server did not start"
            time.sleep(0.05)
        return p, int((run_dir / "port").read_text())

    def client(self, shard: Path, port: int, index: int, name: str | None = None,
               seed: int | None = None) -> subprocess.Popen[bytes]:
        extra = [] if seed is None else ["--seed", str(seed)]
        return self._spawn(["fmlirl.client.main", "--data", str(shard), "--server",
                            f"127.0.0.1:{port}", "--index", str(index), "--client-id",
                            f"client{index}", "--credentials", str(self.creds / f"client{index}"),
                            "--give-up-s", "60", *extra], name or f"client{index}")

    def log(self, name: str, tail: int | None = 3000) -> str:
        """A process's stderr: its last ``tail`` characters (for failure messages), or all."""
        path = self.tmp / f"{name}.err"
        text = path.read_text() if path.is_file() else ""
        return text if tail is None else text[-tail:]

    def wait_all(self, procs: Sequence[subprocess.Popen[bytes]], timeout_s: float) -> list[int]:
        end = time.monotonic() + timeout_s
        codes = []
        for p in procs:
            codes.append(p.wait(timeout=max(0.1, end - time.monotonic())))
        return codes

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait(timeout=10)


@contextmanager
def cluster(tmp: Path) -> Iterator[Cluster]:
    c = Cluster(tmp)
    try:
        yield c
    finally:
        c.kill_all()


def run_network(tmp: Path, env_id: str, flags: Sequence[str], timeout_s: float = 60,
                seed: int = 0) -> Path:
    """One full networked run with 3 clients; returns its run directory."""
    run_dir = tmp / "run"
    run_dir.mkdir()
    with cluster(tmp) as c:
        server, port = c.server(run_dir, ["--env", env_id, "--min-clients", "3", "--seed", str(seed),
                                          "--final-grace-s", "20", *flags])
        clients = [c.client(s, port, i, seed=seed) for i, s in enumerate(shards_of(env_id))]
        codes = c.wait_all([*clients, server], timeout_s)
        assert codes == [0, 0, 0, 0], "\n".join(c.log(n) for n in ("server", "client0", "client1",
                                                                   "client2"))
    return run_dir


def rows(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def check_wire_record(run_dir: Path, groups: dict[str, set[str]]) -> None:
    """The server received only the declared groups and learner metrics, and counted bytes."""
    for row in rows(run_dir):
        received = row["received"]
        assert {g: set(ts) for g, ts in received["groups"].items()} == groups
        assert all(k.startswith(("irl/", "sac/")) for k in received["metric_keys"])
        assert set(row["bytes_in"]) == set(groups) and all(b > 0 for b in row["bytes_in"].values())
        if row["round"] > 1:
            assert set(row["bytes_out"]) == set(groups)
        assert row["missing"] == [] and row["updates"] == 3


def simulated(tmp: Path, env_id: str, rounds: int, local_steps: int,
              learner: dict[str, Any] | None = None, seed: int = 0) -> tuple[dict[str, Any], Path]:
    spec_env = space_spec(env_id)
    spec = RunSpec(env_id, [load_shard(p, spec_env) for p in shards_of(env_id)], rounds, local_steps,
                   AggregateMode.DUAL, seed=seed,
                   learner=LearnerConfig.model_validate(learner or {}))
    out = tmp / "sim"
    return simulate(spec, out, progress=False), out


def max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def test_gridworld_network_equals_simulate(tmp_path: Path) -> None:
    run_dir = run_network(tmp_path, GRID, ["--rounds", "3", "--local-steps", "2"], seed=3)
    sim, out = simulated(tmp_path, GRID, 3, 2, seed=3)
    assert max_diff(load_tensors(run_dir / "reward.safetensors"),
                    load_tensors(out / "reward.safetensors")) <= 1e-6
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("true_return_mean", "random_return"):
        assert summary[key] == pytest.approx(sim[key], abs=1e-6)
    assert summary["true_return_per_client"] == pytest.approx(sim["true_return_per_client"], abs=1e-6)
    assert summary["expert_return_per_client"] == sim["expert_return_per_client"]
    assert {k for k in sim if k != "clients"} <= set(summary)
    net_rows = rows(run_dir)
    assert [r["round"] for r in net_rows] == [1, 2, 3]
    sim_rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    for n, s in zip(net_rows, sim_rows, strict=True):
        assert n["true_return_mean"] == pytest.approx(s["true_return_mean"], abs=1e-6)
        assert n["irl/reward_gap_mean"] == pytest.approx(s["irl/reward_gap_mean"], abs=1e-6)
    check_wire_record(run_dir, {"reward": {"theta"}, "critic": {"q"}})


def test_pendulum_network_equals_simulate(tmp_path: Path) -> None:
    run_dir = run_network(tmp_path, PENDULUM, ["--rounds", "2", "--local-steps", "1", *TINY_SAC],
                          timeout_s=90)
    sim, out = simulated(tmp_path, PENDULUM, 2, 1, TINY_LEARNER)
    assert max_diff(load_tensors(run_dir / "reward.safetensors"),
                    load_tensors(out / "reward.safetensors")) <= 1e-6
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["true_return_per_client"] == pytest.approx(sim["true_return_per_client"], abs=1e-4)
    assert summary["env_steps"] == sim["env_steps"]
    row = rows(run_dir)[0]
    assert set(row["received"]["groups"]) == {"reward", "critic", "actor"}
    assert all(k.startswith(("irl/", "sac/")) for k in row["received"]["metric_keys"])
    assert set(row["bytes_in"]) == {"reward", "critic", "actor"}
    assert all(b > 0 for b in row["bytes_in"].values())
    assert set(rows(run_dir)[1]["bytes_out"]) == {"reward", "critic", "actor"}
