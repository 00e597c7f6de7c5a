"""Faults: a client or the server killed mid-run, malformed updates, and >4 MB groups on the wire;
the modes, the health service and the server's settings."""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import grpc
import pytest
import torch

from fmlirl.common.shards import load_shard
from fmlirl.common.wire import PROTOCOL_VERSION, chunk_groups, group_spec
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.factory import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server.checkpoint import read_state
from fmlirl.server.coordinator import Code, Coordinator, RefusedError, expected_groups
from fmlirl.server.service import start_server
from fmlirl.server.settings import ServerSettings

if TYPE_CHECKING:
    from tests.conftest import Cluster
    from tests.server.conftest import Grid

Rows = Callable[[Path], list[dict[str, Any]]]
Shards = Callable[[str], list[Path]]
Wait = Callable[[Callable[[], Any], float, str], Any]


def round_done(run_dir: Path) -> int:
    state = read_state(run_dir)
    return state.round_done if state is not None else 0


def training_in(log: Path, round_: int) -> bool:
    if not log.is_file():
        return False
    return any(f'"round": {round_},' in line and '"training"' in line
               for line in log.read_text().splitlines())


# ---------------------------------------------------------------------------------------------
# Processes killed.

@pytest.mark.multiprocess
def test_client_killed_mid_round_then_rejoins(tmp_path: Path, cluster: Cluster, bundled: Shards,
                                              read_rows: Rows, wait_for: Wait) -> None:
    c = cluster
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    server, port = c.server(run_dir, ["--rounds", "4", "--local-steps", "400", "--min-clients",
                                      "3", "--round-deadline-s", "5", "--final-grace-s", "10"])
    shards = bundled(GRID)
    clients = [c.client(s, port, i) for i, s in enumerate(shards)]
    wait_for(lambda: training_in(tmp_path / "client2.err", 2), 40, "client 2 in round 2")
    clients[2].send_signal(signal.SIGKILL)
    clients[2].wait(timeout=10)
    wait_for(lambda: round_done(run_dir) >= 2, 30, "round 2 closed at its deadline")
    again = c.client(shards[2], port, 2, name="client2-again")
    codes = c.wait_all([clients[0], clients[1], again, server], 60)
    assert codes == [0, 0, 0, 0], c.log("server") + c.log("client2-again")
    history = read_rows(run_dir)
    assert [r["round"] for r in history] == [1, 2, 3, 4]
    assert history[1]["missing"] == [2] and history[1]["updates"] == 2
    later = [r for r in history[2:] if r["updates"] == 3 and 2 in {c["client"] for c in r["clients"]}]
    assert later, [(r["round"], r["missing"]) for r in history]
    summary = json.loads((run_dir / "summary.json").read_text())
    # Only the killed round is certain to miss it (a slow restart may also miss round 3).
    assert summary["missing_updates"] == sum(len(r["missing"]) for r in history) >= 1
    assert all(r["missing"] in ([], [2]) for r in history) and summary["rounds_completed"] == 4


@pytest.mark.multiprocess
def test_server_killed_and_resumed(tmp_path: Path, cluster: Cluster, bundled: Shards,
                                   read_rows: Rows, wait_for: Wait) -> None:
    c = cluster
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    flags = ["--rounds", "5", "--local-steps", "200", "--min-clients", "3",
             "--round-deadline-s", "20", "--final-grace-s", "10"]
    server, port = c.server(run_dir, flags)
    clients = [c.client(s, port, i) for i, s in enumerate(bundled(GRID))]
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
    history = read_rows(run_dir)
    assert [r["round"] for r in history] == [1, 2, 3, 4, 5]
    assert all(r["updates"] == 3 and "true_return_mean" in r for r in history)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds_completed"] == 5 and len(summary["true_return_per_client"]) == 3
    assert None not in summary["true_return_per_client"]


# ---------------------------------------------------------------------------------------------
# Malformed updates against the Coordinator.

@pytest.fixture
def coord(tmp_path: Path, grid: Grid) -> Iterator[tuple[Coordinator, str, str]]:
    c = Coordinator(grid.settings(tmp_path), grid.space)
    a = c.join("a", PROTOCOL_VERSION, 5, GRID, grid.sp, 0).session_id
    b = c.join("b", PROTOCOL_VERSION, 5, GRID, grid.sp, 1).session_id
    c.open_round()
    yield c, a, b


def test_malformed_updates_rejected_and_global_unchanged(coord: tuple[Coordinator, str, str],
                                                          grid: Grid) -> None:
    c, a, b = coord
    good = grid.groups()
    nan = grid.shifted(good, 0.0)
    nan["critic"]["q"][0, 0] = float("nan")
    spec = json.dumps(c.state.spec)  # the learner's shapes, fixed before any update arrived
    assert c.state.spec == {"reward": [["theta", "float64", [4]]], "critic": [["q", "float64", [64, 5]]]}
    with pytest.raises(RefusedError, match="1 NaN") as e:
        grid.push_all(c, a, 1, "n-nan", nan)
    assert e.value.code is Code.INVALID_ARGUMENT and json.dumps(c.state.spec) == spec
    assert grid.push_all(c, a, 1, "n1", good).complete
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
            grid.push_all(c, sid, r, nonce, groups)
        assert e.value.code is code, match
    with pytest.raises(RefusedError, match="after 2 local steps"):
        grid.push_all(c, b, 1, "n9", good, steps=2)
    dup = grid.push_all(c, a, 1, "n1", good)  # a retried upload of a counted nonce
    assert dup.duplicate and dup.complete
    assert c.round is not None and sorted(c.round.arrived) == [0]
    assert not c.round_complete()
    assert grid.push_all(c, b, 1, "n10", grid.shifted(good, 2.0)).complete
    assert c.round_complete()
    c.close_round()
    for g, ts in good.items():  # exactly the mean of the two valid updates
        for n, t in ts.items():
            assert torch.allclose(c.global_groups[g][n], t + 1.0, atol=1e-12)
    before = {g: {n: t.clone() for n, t in ts.items()} for g, ts in c.global_groups.items()}
    c.open_round()
    with pytest.raises(RefusedError, match="stale round 1"):
        grid.push_all(c, a, 1, "n11", good)
    inf = grid.shifted(good, 0.0)
    inf["reward"]["theta"][0] = float("inf")
    with pytest.raises(RefusedError, match="1 Inf"):
        grid.push_all(c, a, 2, "n12", inf)
    c.round.deadline = 0.0  # type: ignore[union-attr]
    c.close_round()  # no valid update: the global model stays
    for g, ts in before.items():
        for n, t in ts.items():
            assert torch.equal(c.global_groups[g][n], t)


def test_joins_validated_and_centralized_refused(tmp_path: Path, grid: Grid) -> None:
    c = Coordinator(grid.settings(tmp_path), grid.space)
    with pytest.raises(RefusedError, match="protocol version") as e:
        c.join("a", PROTOCOL_VERSION + 1, 5, GRID, grid.sp)
    assert e.value.code is Code.FAILED_PRECONDITION
    with pytest.raises(RefusedError, match="the run is"):
        c.join("a", PROTOCOL_VERSION, 5, "Pendulum-v1", ("continuous", 3, 1))
    first = c.join("a", PROTOCOL_VERSION, 5, GRID, grid.sp)
    assert c.join("a", PROTOCOL_VERSION, 5, GRID, grid.sp) == first  # idempotent
    with pytest.raises(RefusedError, match="belongs to client 'a'"):
        c.join("b", PROTOCOL_VERSION, 5, GRID, grid.sp, requested_index=first.index)
    assert c.join("b", PROTOCOL_VERSION, 5, GRID, grid.sp).index == 1
    with pytest.raises(ValueError, match="not a federation"):
        Coordinator(grid.settings(tmp_path, aggregate="centralized"), grid.space)


def test_join_takes_the_lowest_free_index_and_keeps_one_session_a_client(tmp_path: Path,
                                                                          grid: Grid) -> None:
    """Indexes and sessions are kept in maps, not found by scanning the roster per join: the
    same answers as a scan (the lowest free index, around requested ones; a client's live
    session again), also after a restart from the checkpoint, and a client that leaves and joins
    again a thousand times holds one session, its old ones refused as unknown."""
    c = Coordinator(grid.settings(tmp_path), grid.space)

    def join(cid: str, c: Coordinator = c, **kw: Any) -> Any:
        return c.join(cid, PROTOCOL_VERSION, 5, GRID, grid.sp, **kw)

    assert join("x", requested_index=2).index == 2
    assert [join(n).index for n in "abcd"] == [0, 1, 3, 4]  # around the requested 2
    assert join("y", requested_index=9).index == 9
    assert [join(n).index for n in "efgh"] == [5, 6, 7, 8]
    assert join("i").index == 10
    with pytest.raises(RefusedError, match="belongs to client 'y'"):
        join("z", requested_index=9)
    assert join("c").index == 3  # a known client keeps its index
    sid = join("a").session_id
    assert join("a").session_id == sid  # its live session
    for _ in range(1000):
        c.leave(sid)
        with pytest.raises(RefusedError, match="unknown session") as e:
            c.heartbeat(sid, 1, 0, {})
        assert e.value.code is Code.NOT_FOUND and c.session_owner(sid) is None
        again = join("a")
        assert again.index == 0 and again.session_id != sid
        sid = again.session_id
    assert len(c.sessions) == len(c.state.roster) == 11
    assert c.session_owner(sid) == "a"
    c._checkpoint()  # what a round's close saves: the roster, read back by a restarted server
    restarted = Coordinator(grid.settings(tmp_path), grid.space)
    assert join("j", c=restarted).index == 11
    assert join("e", c=restarted).index == 5
    with pytest.raises(RefusedError, match="belongs to client 'x'"):
        join("k", c=restarted, requested_index=2)


# ---------------------------------------------------------------------------------------------
# Over gRPC: refusals as statuses, and a >4 MB group through the chunked paths.

@pytest.fixture
def served(tmp_path: Path, grid: Grid) -> Iterator[tuple[Coordinator, grpc.Channel, int]]:
    from fmlirl.common.grpc_options import channel_options

    s = grid.settings(tmp_path, min_clients=1, round_deadline_s=60)
    c = Coordinator(s, grid.space)
    server, port = start_server(c, s.learner_json(), "127.0.0.1", 0)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=channel_options())
    try:
        yield c, channel, port
    finally:
        channel.close()
        server.stop(grace=None).wait(10)


def test_refusals_over_grpc(served: tuple[Coordinator, grpc.Channel, int], grid: Grid) -> None:
    c, channel, _ = served
    stub = pb_grpc.FederationStub(channel)
    reply = stub.Join(pb.JoinRequest(client_id="x", protocol_version=PROTOCOL_VERSION, shard_size=5,
                                     env_id=GRID, space=pb.SpaceSpec(kind=grid.sp[0], obs_dim=grid.sp[1],
                                                                     act_dim=grid.sp[2])), timeout=10)
    assert reply.accepted and reply.client_index == 0 and reply.groups == ["reward", "critic"]
    assert LearnerConfig.model_validate_json(reply.learner_config_json) == LearnerConfig()
    c.open_round()
    nan = grid.groups()
    nan["reward"]["theta"][1] = float("nan")
    cases = [(nan, 1, grpc.StatusCode.INVALID_ARGUMENT, "NaN"),
             (grid.groups(), 7, grpc.StatusCode.FAILED_PRECONDITION, "future round 7")]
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


def test_big_group_round_trips_through_server_and_client(tmp_path: Path, bundled: Shards) -> None:
    """A >4 MB reward group (Pendulum, 1024x1024 reward MLP) through the chunked push and fetch."""
    from fmlirl.client.session import Session

    pend = "Pendulum-v1"
    space = space_spec(pend)
    s = ServerSettings.model_validate({"run_dir": str(tmp_path / "run"), "env": pend, "rounds": 3,
                                       "local_steps": 1, "min_clients": 1,
                                       "irl": {"reward_hidden": [1024, 1024]}})
    c = Coordinator(s, space)
    server, port = start_server(c, s.learner_json(), "127.0.0.1", 0)
    shard = load_shard(bundled(pend)[0], space)
    session = Session(f"127.0.0.1:{port}", "big", shard, space, 0)
    try:
        session.join()
        g = torch.Generator().manual_seed(0)
        spec = expected_groups(pend, LearnerConfig.model_validate_json(s.learner_json()))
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
# Modes, health, settings.

def test_mode_none_aggregates_nothing(tmp_path: Path, grid: Grid) -> None:
    c = Coordinator(grid.settings(tmp_path, aggregate="none", min_clients=1), grid.space)
    assert c.names == ()
    sid = c.join("a", PROTOCOL_VERSION, 5, GRID, grid.sp).session_id
    c.open_round()
    with pytest.raises(RefusedError, match="the run aggregates"):
        grid.push_all(c, sid, 1, "x", grid.groups())
    assert grid.push_all(c, sid, 1, "y", {}).complete
    row = c.close_round()
    assert c.global_groups == {} and row["updates"] == 1 and row["received"]["groups"] == {}


def test_health_serving(served: tuple[Coordinator, grpc.Channel, int]) -> None:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    status = health_pb2_grpc.HealthStub(served[1]).Check(
        health_pb2.HealthCheckRequest(service="fmlirl.v1.Federation"), timeout=10)
    assert status.status == health_pb2.HealthCheckResponse.SERVING


def test_server_settings_from_flags_toml_and_env(tmp_path: Path, grid: Grid) -> None:
    from fmlirl.common.config import load_settings
    from fmlirl.server.main import build_parser

    toml = tmp_path / "run.toml"
    toml.write_text('rounds = 4\n[irl]\nenv_steps = 7\n[sac]\nbatch_size = 16\n')
    args = build_parser().parse_args(["--config", str(toml), "--sac.batch-size", "32",
                                      "--port", "0", "--aggregate", "q_only"])
    s = load_settings(ServerSettings, args, args.config, environ={"FMLIRL_MIN_CLIENTS": "2"})
    assert (s.rounds, s.min_clients, s.irl.env_steps, s.sac.batch_size) == (4, 2, 7, 32)
    sent = LearnerConfig.model_validate_json(s.learner_json())
    assert sent.sac.batch_size == 32 and sent.irl.env_steps == 7
    assert Coordinator(grid.settings(tmp_path, aggregate="q_only"), grid.space).names == ("critic",)


# ---------------------------------------------------------------------------------------------
# Metrics and timed heartbeats.

def test_non_finite_or_long_metrics_refused(coord: tuple[Coordinator, str, str], grid: Grid) -> None:
    c, a, _ = coord
    good = grid.groups()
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
