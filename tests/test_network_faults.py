"""Faults: a client or the server killed mid-run, malformed updates, and >4 MB groups on the wire."""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest
import torch

from fmlirl.common.shards import load_shard
from fmlirl.common.wire import PROTOCOL_VERSION, chunk_groups, group_spec
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.learner import make_learner, space_spec
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server.coordinator import Code, Coordinator, RefusedError
from fmlirl.server.service import start_server
from fmlirl.server.settings import ServerSettings, learner_json
from tests.test_network_equivalence import GRID, cluster, rows, shards_of

SPACE = space_spec(GRID)
ROOT_DATA = Path(__file__).resolve().parents[1] / "data"
SP = (SPACE.kind, SPACE.obs_dim, SPACE.act_dim)


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)


def round_done(run_dir: Path) -> int:
    try:
        return int(json.loads((run_dir / "state.json").read_text())["round_done"])
    except (OSError, ValueError, KeyError):
        return 0


def training_in(log: Path, round_: int) -> bool:
    if not log.is_file():
        return False
    return any(f'"round": {round_},' in line and '"training"' in line
               for line in log.read_text().splitlines())


# ---------------------------------------------------------------------------------------------
# Processes killed.

def test_client_killed_mid_round_then_rejoins(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with cluster(tmp_path) as c:
        server, port = c.server(run_dir, ["--rounds", "4", "--local-steps", "400", "--min-clients",
                                          "3", "--round-deadline-s", "5", "--final-grace-s", "10"])
        shards = shards_of(GRID)
        clients = [c.client(s, port, i) for i, s in enumerate(shards)]
        wait_for(lambda: training_in(tmp_path / "client2.err", 2), 40, "client 2 in round 2")
        clients[2].send_signal(signal.SIGKILL)
        clients[2].wait(timeout=10)
        wait_for(lambda: round_done(run_dir) >= 2, 30, "round 2 closed at its deadline")
        again = c.client(shards[2], port, 2, name="client2-again")
        codes = c.wait_all([clients[0], clients[1], again, server], 60)
        assert codes == [0, 0, 0, 0], c.log("server") + c.log("client2-again")
    history = rows(run_dir)
    assert [r["round"] for r in history] == [1, 2, 3, 4]
    assert history[1]["missing"] == [2] and history[1]["updates"] == 2
    later = [r for r in history[2:] if r["updates"] == 3 and 2 in {c["client"] for c in r["clients"]}]
    assert later, [(r["round"], r["missing"]) for r in history]
    summary = json.loads((run_dir / "summary.json").read_text())
    # Only the killed round is certain to miss it (a slow restart may also miss round 3).
    assert summary["missing_updates"] == sum(len(r["missing"]) for r in history) >= 1
    assert all(r["missing"] in ([], [2]) for r in history) and summary["rounds_completed"] == 4


def test_server_killed_and_resumed(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    flags = ["--rounds", "5", "--local-steps", "200", "--min-clients", "3",
             "--round-deadline-s", "20", "--final-grace-s", "10"]
    with cluster(tmp_path) as c:
        server, port = c.server(run_dir, flags)
        clients = [c.client(s, port, i) for i, s in enumerate(shards_of(GRID))]
        wait_for(lambda: round_done(run_dir) >= 2, 40, "round 2")
        server.send_signal(signal.SIGKILL)
        server.wait(timeout=10)
        killed_after = round_done(run_dir)
        assert killed_after < 5
        server2, port2 = c.server(run_dir, flags, port=port)
        assert port2 == port
        codes = c.wait_all([*clients, server2], 60)
        assert codes == [0, 0, 0, 0], c.log("server") + c.log("client0")
    assert '"resumed_after": ' + str(killed_after) in c.log("server", tail=None)
    history = rows(run_dir)
    assert [r["round"] for r in history] == [1, 2, 3, 4, 5]
    assert all(r["updates"] == 3 and "true_return_mean" in r for r in history)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds_completed"] == 5 and len(summary["true_return_per_client"]) == 3
    assert None not in summary["true_return_per_client"]


# ---------------------------------------------------------------------------------------------
# Malformed updates against the Coordinator.

def settings(tmp: Path, **kw: Any) -> ServerSettings:
    return ServerSettings.model_validate({"run_dir": str(tmp / "run"), "rounds": 3, "local_steps": 1,
                                          "min_clients": 2, **kw})


def grid_groups() -> dict[str, dict[str, torch.Tensor]]:
    shard = load_shard(shards_of(GRID)[0], SPACE)
    return make_learner(GRID, [shard], LearnerConfig(), 0).get_groups(["reward", "critic"])


def push_all(c: Coordinator, sid: str, round_: int, nonce: str, groups: Any,
             steps: int = 1) -> Any:
    result = None
    for chunk in chunk_groups(groups, 4096):
        result = c.push(sid, round_, nonce, chunk, {"irl/reward_gap": 1.0}, steps)
    return result


def shifted(groups: dict[str, dict[str, torch.Tensor]], by: float) -> dict[str, dict[str, torch.Tensor]]:
    return {g: {n: t + by for n, t in ts.items()} for g, ts in groups.items()}


@pytest.fixture
def coord(tmp_path: Path) -> Iterator[tuple[Coordinator, str, str]]:
    c = Coordinator(settings(tmp_path), SPACE)
    a = c.join("a", PROTOCOL_VERSION, 5, GRID, SP, 0).session_id
    b = c.join("b", PROTOCOL_VERSION, 5, GRID, SP, 1).session_id
    c.open_round()
    yield c, a, b


def test_malformed_updates_rejected_and_global_unchanged(coord: tuple[Coordinator, str, str]) -> None:
    c, a, b = coord
    good = grid_groups()
    nan = shifted(good, 0.0)
    nan["critic"]["q"][0, 0] = float("nan")
    spec = json.dumps(c.state.spec)  # the learner's shapes, fixed before any update arrived
    assert c.state.spec == {"reward": [["theta", "float64", [4]]], "critic": [["q", "float64", [64, 5]]]}
    with pytest.raises(RefusedError, match="1 NaN") as e:
        push_all(c, a, 1, "n-nan", nan)
    assert e.value.code is Code.INVALID_ARGUMENT and json.dumps(c.state.spec) == spec
    assert push_all(c, a, 1, "n1", good).complete
    wrong = {"reward": good["reward"], "critic": {"q": torch.zeros(3, 3, dtype=torch.float64)}}
    bad_cases: list[tuple[Any, str, int, str, Code, str]] = [
        (wrong, b, 1, "n2", Code.INVALID_ARGUMENT, r"shape \[3, 3\], expected \[64, 5\]"),
        ({"reward": good["reward"]}, b, 1, "n3", Code.INVALID_ARGUMENT, "the run aggregates"),
        ({**good, "actor": {"w": torch.zeros(1)}}, b, 1, "n4", Code.INVALID_ARGUMENT, "aggregates"),
        (good, b, 0, "n5", Code.FAILED_PRECONDITION, "stale round 0"),
        (good, b, 2, "n6", Code.FAILED_PRECONDITION, "future round 2"),
        (good, a, 1, "n7", Code.FAILED_PRECONDITION, "already counted"),
        (good, "nobody", 1, "n8", Code.NOT_FOUND, "unknown session"),
    ]
    for groups, sid, r, nonce, code, match in bad_cases:
        with pytest.raises(RefusedError, match=match) as e:
            push_all(c, sid, r, nonce, groups)
        assert e.value.code is code, match
    with pytest.raises(RefusedError, match="after 2 local steps"):
        push_all(c, b, 1, "n9", good, steps=2)
    dup = push_all(c, a, 1, "n1", good)  # a retried upload of a counted nonce
    assert dup.duplicate and dup.complete
    assert c.round is not None and sorted(c.round.arrived) == [0]
    assert not c.round_complete()
    assert push_all(c, b, 1, "n10", shifted(good, 2.0)).complete
    assert c.round_complete()
    c.close_round()
    for g, ts in good.items():  # exactly the mean of the two valid updates
        for n, t in ts.items():
            assert torch.allclose(c.global_groups[g][n], t + 1.0, atol=1e-12)
    before = {g: {n: t.clone() for n, t in ts.items()} for g, ts in c.global_groups.items()}
    c.open_round()
    with pytest.raises(RefusedError, match="stale round 1"):
        push_all(c, a, 1, "n11", good)
    inf = shifted(good, 0.0)
    inf["reward"]["theta"][0] = float("inf")
    with pytest.raises(RefusedError, match="1 Inf"):
        push_all(c, a, 2, "n12", inf)
    c.round.deadline = 0.0  # type: ignore[union-attr]
    c.close_round()  # no valid update: the global model stays
    for g, ts in before.items():
        for n, t in ts.items():
            assert torch.equal(c.global_groups[g][n], t)


def test_joins_validated_and_centralized_refused(tmp_path: Path) -> None:
    c = Coordinator(settings(tmp_path), SPACE)
    with pytest.raises(RefusedError, match="protocol version") as e:
        c.join("a", PROTOCOL_VERSION + 1, 5, GRID, SP)
    assert e.value.code is Code.FAILED_PRECONDITION
    with pytest.raises(RefusedError, match="the run is"):
        c.join("a", PROTOCOL_VERSION, 5, "Pendulum-v1", ("continuous", 3, 1))
    first = c.join("a", PROTOCOL_VERSION, 5, GRID, SP)
    assert c.join("a", PROTOCOL_VERSION, 5, GRID, SP) == first  # idempotent
    with pytest.raises(RefusedError, match="belongs to client 'a'"):
        c.join("b", PROTOCOL_VERSION, 5, GRID, SP, requested_index=first.index)
    assert c.join("b", PROTOCOL_VERSION, 5, GRID, SP).index == 1
    with pytest.raises(ValueError, match="not a federation"):
        Coordinator(settings(tmp_path, aggregate="centralized"), SPACE)


# ---------------------------------------------------------------------------------------------
# Over gRPC: refusals as statuses, and a >4 MB group through the chunked paths.

@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[Coordinator, grpc.Channel, int]]:
    from fmlirl.common.grpc_options import channel_options

    s = settings(tmp_path, min_clients=1, round_deadline_s=60)
    c = Coordinator(s, SPACE)
    server, port, _ = start_server(c, learner_json(s), "127.0.0.1", 0, max_workers=4)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=channel_options())
    try:
        yield c, channel, port
    finally:
        channel.close()
        server.stop(grace=None).wait(10)


def test_refusals_over_grpc(served: tuple[Coordinator, grpc.Channel, int]) -> None:
    c, channel, _ = served
    stub = pb_grpc.FederationStub(channel)
    reply = stub.Join(pb.JoinRequest(client_id="x", protocol_version=PROTOCOL_VERSION, shard_size=5,
                                     env_id=GRID, space=pb.SpaceSpec(kind=SP[0], obs_dim=SP[1],
                                                                     act_dim=SP[2])), timeout=10)
    assert reply.accepted and reply.client_index == 0 and reply.groups == ["reward", "critic"]
    assert LearnerConfig.model_validate_json(reply.learner_config_json) == LearnerConfig()
    c.open_round()
    nan = grid_groups()
    nan["reward"]["theta"][1] = float("nan")
    cases = [(nan, 1, grpc.StatusCode.INVALID_ARGUMENT, "NaN"),
             (grid_groups(), 7, grpc.StatusCode.FAILED_PRECONDITION, "future round 7")]
    for groups, r, code, match in cases:
        (chunk,) = chunk_groups(groups)
        with pytest.raises(grpc.RpcError) as e:
            stub.PushUpdate(pb.UpdateChunk(session_id=reply.session_id, round=r, nonce=f"n{r}",
                                           chunk=chunk, num_local_steps=1), timeout=10)
        assert e.value.code() == code and match in e.value.details()  # type: ignore[attr-defined]
    with pytest.raises(grpc.RpcError) as e:
        stub.Heartbeat(pb.HeartbeatRequest(session_id="gone"), timeout=10)
    assert e.value.code() == grpc.StatusCode.NOT_FOUND  # type: ignore[attr-defined]
    assert c.round is not None and not c.round.arrived


def test_big_group_round_trips_through_server_and_client(tmp_path: Path) -> None:
    """A >4 MB reward group (Pendulum, 1024x1024 reward MLP) through the chunked push and fetch."""
    from fmlirl.client.session import Session
    from fmlirl.irl.learner import learner_spec

    pend = "Pendulum-v1"
    space = space_spec(pend)
    s = ServerSettings.model_validate({"run_dir": str(tmp_path / "run"), "env": pend, "rounds": 3,
                                       "local_steps": 1, "min_clients": 1,
                                       "irl": {"reward_hidden": [1024, 1024]}})
    c = Coordinator(s, space)
    server, port, _ = start_server(c, learner_json(s), "127.0.0.1", 0, max_workers=4)
    shard = load_shard(sorted((ROOT_DATA / pend).glob("*.npz"))[0], space)
    session = Session(f"127.0.0.1:{port}", "big", shard, space, 0)
    try:
        session.join()
        g = torch.Generator().manual_seed(0)
        spec = learner_spec(pend, LearnerConfig.model_validate_json(learner_json(s)))
        big = {grp: {n: torch.randn(sh, generator=g).to(getattr(torch, d)) for n, (d, sh) in ts.items()}
               for grp, ts in spec.items()}
        c.open_round()
        fetched: list[Any] = []
        t = threading.Thread(target=lambda: fetched.append(session.fetch(2, group_spec(big))))
        assert session.push(1, big, {"irl/reward_gap": 0.5}, 1)
        assert c.round is not None and c.round.bytes_in["reward"] > 4 * 1024 * 1024
        c.close_round()
        t.start()
        c.open_round()
        t.join(30)
        head, groups = fetched[0]
        assert head.round == 2 and head.selected
        for name, tensors in big.items():
            for n, x in tensors.items():
                assert torch.equal(groups[name][n], x)
        assert len(c.round.chunks) > 4  # type: ignore[union-attr]
    finally:
        session.close()
        server.stop(grace=None).wait(10)


# ---------------------------------------------------------------------------------------------
# Client start-up, modes, health and import hygiene.

def test_bad_shard_exits_2_before_connecting(tmp_path: Path) -> None:
    import subprocess
    import sys

    import numpy as np

    bad = tmp_path / "bad.npz"
    with np.load(shards_of(GRID)[0]) as z:
        np.savez(bad, **{k: z[k] for k in z.files if k != "lengths"})
    res = subprocess.run([sys.executable, "-m", "fmlirl.client.main", "--data", str(bad), "--server",
                          "127.0.0.1:1"], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "'lengths'" in lines[0]


def test_mode_none_aggregates_nothing(tmp_path: Path) -> None:
    c = Coordinator(settings(tmp_path, aggregate="none", min_clients=1), SPACE)
    assert c.names == ()
    sid = c.join("a", PROTOCOL_VERSION, 5, GRID, SP).session_id
    c.open_round()
    with pytest.raises(RefusedError, match="the run aggregates"):
        push_all(c, sid, 1, "x", grid_groups())
    assert push_all(c, sid, 1, "y", {}).complete
    row = c.close_round()
    assert c.global_groups == {} and row["updates"] == 1 and row["received"]["groups"] == {}


def test_health_serving(served: tuple[Coordinator, grpc.Channel, int]) -> None:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    status = health_pb2_grpc.HealthStub(served[1]).Check(
        health_pb2.HealthCheckRequest(service="fmlirl.v1.Federation"), timeout=10)
    assert status.status == health_pb2.HealthCheckResponse.SERVING


def test_server_and_client_do_not_import_each_other() -> None:
    import subprocess
    import sys

    learning = ("fmlirl.irl.federation", "fmlirl.irl.learner", "fmlirl.irl.finite",
                "fmlirl.irl.continuous")
    code = ("import sys, importlib\n"
            "first, then, forbidden = sys.argv[1].split(','), sys.argv[2].split(','), sys.argv[3]\n"
            "[importlib.import_module(m) for m in first if m]\n"
            "assert 'grpc' not in sys.modules, 'learning code imports grpc'\n"
            "[importlib.import_module(m) for m in then]\n"
            "assert not any(m.startswith(forbidden) for m in sys.modules), forbidden\n")
    for first, then, forbidden in [(learning, ("fmlirl.client.main", "fmlirl.client.session"),
                                    "fmlirl.server"),
                                   ((), ("fmlirl.server.main", "fmlirl.server.service"),
                                    "fmlirl.client")]:
        res = subprocess.run([sys.executable, "-c", code, ",".join(first), ",".join(then), forbidden],
                             capture_output=True, text=True, timeout=60, check=False)
        assert res.returncode == 0, res.stderr


def test_server_settings_from_flags_toml_and_env(tmp_path: Path) -> None:
    from fmlirl.common.config import load_settings
    from fmlirl.server.main import build_parser

    toml = tmp_path / "run.toml"
    toml.write_text('rounds = 4\n[irl]\nenv_steps = 7\n[sac]\nbatch_size = 16\n')
    args = build_parser().parse_args(["--config", str(toml), "--sac.batch-size", "32",
                                      "--port", "0", "--aggregate", "q_only"])
    s = load_settings(ServerSettings, args, args.config, environ={"FMLIRL_MIN_CLIENTS": "2"})
    assert (s.rounds, s.min_clients, s.irl.env_steps, s.sac.batch_size) == (4, 2, 7, 32)
    sent = LearnerConfig.model_validate_json(learner_json(s))
    assert sent.sac.batch_size == 32 and sent.irl.env_steps == 7
    assert Coordinator(settings(tmp_path, aggregate="q_only"), SPACE).names == ("critic",)


# ---------------------------------------------------------------------------------------------
# Metrics and timed heartbeats.

def test_non_finite_or_long_metrics_refused(coord: tuple[Coordinator, str, str]) -> None:
    c, a, _ = coord
    good = grid_groups()
    for metrics, match in [({"irl/reward_gap": float("nan")}, "is nan"),
                           ({"x" * 129: 1.0}, "metric name of 129"),
                           ({"": 1.0}, "metric name of 0")]:
        with pytest.raises(RefusedError, match=match) as e:
            for chunk in chunk_groups(good, 4096):
                c.push(a, 1, f"m-{match}", chunk, metrics, 1)
        assert e.value.code is Code.INVALID_ARGUMENT
        with pytest.raises(RefusedError, match=match):
            c.heartbeat(a, 1, 0, metrics)
    assert c.round is not None and not c.round.arrived


def test_client_drops_non_finite_metrics_before_sending() -> None:
    from fmlirl.client.session import finite_metrics

    assert finite_metrics({"a": 1.0, "b": float("inf"), "c": float("nan")}) == {"a": 1.0}


def test_pacemaker_heartbeats_during_a_long_local_step() -> None:
    from fmlirl.client.session import Pacemaker, RejoinError

    class FakeSession:
        def __init__(self) -> None:
            self.beats: list[tuple[int, int, int, int]] = []

        def heartbeat(self, round_: int, k: int, steps: int, env_steps: int,
                      give_up_s: float | None = None) -> None:
            self.beats.append((round_, k, steps, env_steps))
            if len(self.beats) == 2:
                raise RejoinError("a failed beat is only logged")

    fake = FakeSession()
    with Pacemaker(fake, 7, 3, 0.05) as pace:  # type: ignore[arg-type]
        pace.progress = (1, 500)
        time.sleep(0.4)  # one "local step" much longer than the interval
    n = len(fake.beats)
    assert n >= 4 and all(b[0] == 7 and b[2] == 3 for b in fake.beats)
    assert fake.beats[-1][1:] == (1, 3, 500)
    time.sleep(0.2)
    assert len(fake.beats) == n  # stopped with the block
