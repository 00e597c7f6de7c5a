"""Hostile input against a live mutual-TLS server in this process, one test per defect class:
refusals whose reasons stay bounded whatever a peer sends, finite numbers only, the announced
chunk size enforced, undecodable messages refused with INVALID_ARGUMENT and logged, and stalled or
unauthenticated streams that hold nothing while honest clients finish a run."""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest
from google.protobuf.descriptor import Descriptor, FieldDescriptor
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmlirl.client.security import ClientSecurity
from fmlirl.client.session import Session, run_client
from fmlirl.common.credentials import init_deployment
from fmlirl.common.grpc_options import channel_options
from fmlirl.common.shards import load_shard
from fmlirl.common.wire import chunk_payload, serialize_groups
from fmlirl.irl.factory import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server import gate
from fmlirl.server.auth import resolve_security
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.gate import MAX_DETAIL
from fmlirl.server.service import SERVICE_NAME, start_server
from fmlirl.server.settings import ServerSettings
from tests.server.conftest import Grid, Recorder, client_sec, code_of, join_req

SPACE = space_spec(GRID)
HONEST = ["client0", "client1", "client2"]
STALLERS = [f"stall{i}" for i in range(8)]
Code = grpc.StatusCode
MB = "x" * (1 << 20)


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("creds")
    init_deployment(out, [*HONEST, *STALLERS], ["localhost", "127.0.0.1"])
    return out


class Live:
    """A coordinator behind a mutual-TLS server; stubs that dial it as a registered client."""

    def __init__(self, tmp: Path, creds: Path, **kw: Any) -> None:
        self.settings = ServerSettings.model_validate(
            {"run_dir": str(tmp / "run"), "rounds": 2, "local_steps": 1, "min_clients": 3,
             "round_deadline_s": 60, "credentials_dir": str(creds / "server"), **kw})
        self.creds = creds
        self.c = Coordinator(self.settings, SPACE)
        self.server, self.port = start_server(self.c, self.settings.learner_json(), "127.0.0.1", 0,
                                              security=resolve_security(self.settings))
        self.target = f"127.0.0.1:{self.port}"

    def sec(self, cid: str, **over: Any) -> ClientSecurity:
        return client_sec(self.creds, cid, **over)

    def channel(self, cid: str, **over: Any) -> grpc.Channel:
        creds = self.sec(cid, **over).channel_credentials()
        assert creds is not None
        return grpc.secure_channel(self.target, creds, channel_options())

    def stub(self, cid: str) -> tuple[pb_grpc.FederationStub, Any]:
        return pb_grpc.FederationStub(self.channel(cid)), self.sec(cid).metadata()

    def close(self) -> None:
        self.server.stop(grace=None).wait(10)


@pytest.fixture
def live(tmp_path: Path, creds: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[Live, Recorder]]:
    rec = Recorder()
    monkeypatch.setattr(gate, "log", rec)
    # These tests send one malformed request after another from the same clients and look at each
    # answer; the penalty box that would refuse such a client has tests of its own.
    monkeypatch.setattr(gate, "JUNK_STRIKES", 10**9)
    srv = Live(tmp_path, creds)
    try:
        yield srv, rec
    finally:
        srv.close()


def strict_json(text: str) -> Any:
    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not JSON")
    return json.loads(text, parse_constant=refuse)


# ---------------------------------------------------------------------------------------------
# 1. Every echoed string is bounded.

def test_refusals_stay_bounded_whatever_a_peer_sends(live: tuple[Live, Recorder]) -> None:
    srv, rec = live
    stub, md = srv.stub("client0")
    sid = stub.Join(join_req("client0"), timeout=10, metadata=md).session_id
    srv.c.open_round()
    chunk = chunk_payload(b"abc")[0]
    space_mb = pb.SpaceSpec(kind=MB, obs_dim=SPACE.obs_dim, act_dim=SPACE.act_dim)
    cases: list[tuple[str, Callable[[], Any], grpc.StatusCode]] = [
        ("Join client_id", lambda: stub.Join(join_req(MB), timeout=10, metadata=md),
         Code.PERMISSION_DENIED),
        ("Join env_id", lambda: stub.Join(join_req("client0", env_id=MB), timeout=10, metadata=md),
         Code.FAILED_PRECONDITION),
        ("Join space.kind", lambda: stub.Join(join_req("client0", space=space_mb), timeout=10,
                                              metadata=md), Code.FAILED_PRECONDITION),
        ("Heartbeat session", lambda: stub.Heartbeat(pb.HeartbeatRequest(session_id=MB), timeout=10,
                                                     metadata=md), Code.NOT_FOUND),
        ("Heartbeat metric name", lambda: stub.Heartbeat(pb.HeartbeatRequest(
            session_id=sid, metrics={MB: 1.0}), timeout=10, metadata=md), Code.INVALID_ARGUMENT),
        ("WaitRound session", lambda: stub.WaitRound(pb.WaitRoundRequest(session_id=MB, round=1),
                                                     timeout=10, metadata=md), Code.NOT_FOUND),
        ("PushUpdate session", lambda: stub.PushUpdate(pb.UpdateChunk(session_id=MB, round=1,
                                                                      nonce="n"), timeout=10,
                                                       metadata=md), Code.NOT_FOUND),
        ("PushUpdate nonce", lambda: stub.PushUpdate(pb.UpdateChunk(session_id=sid, round=1,
                                                                    nonce=MB, chunk=chunk),
                                                     timeout=10, metadata=md), Code.INVALID_ARGUMENT),
        ("PushUpdate chunk digest", lambda: stub.PushUpdate(pb.UpdateChunk(
            session_id=sid, round=1, nonce="n1", num_local_steps=1, chunk=pb.PayloadChunk(
                index=0, total=1, total_size=3, sha256=MB.encode(), data=b"abc")),
            timeout=10, metadata=md), Code.INVALID_ARGUMENT),
        ("PushUpdate metric name", lambda: stub.PushUpdate(pb.UpdateChunk(
            session_id=sid, round=1, nonce="n2", num_local_steps=1, metrics={MB[:4000]: 1.0},
            chunk=chunk_payload(b"abc")[0]), timeout=10, metadata=md), Code.INVALID_ARGUMENT),
    ]
    for what, call, want in cases:
        code, details = code_of(call)
        assert code == want, (what, code, details[:200])
        assert len(details) <= MAX_DETAIL, what
    logged = rec.refused()
    assert len(logged) == len(cases)  # each refusal logged once
    for kw in logged:
        for v in kw.values():
            assert v is None or len(str(v)) <= MAX_DETAIL, kw
    assert sorted(srv.c.state.roster) == ["client0"]
    assert srv.c.round is not None and not srv.c.round.arrived


@given(st.text(min_size=0, max_size=3000), st.sampled_from(["env_id", "client_id", "kind"]))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_any_join_string_gives_a_bounded_answer(live: tuple[Live, Recorder], text: str,
                                                field: str) -> None:
    srv, _ = live
    stub, md = srv.stub("client1")
    req = (join_req("client1", space=pb.SpaceSpec(kind=text, obs_dim=SPACE.obs_dim,
                                                  act_dim=SPACE.act_dim)) if field == "kind"
           else join_req("client1", **{field: text}))
    try:
        stub.Join(req, timeout=10, metadata=md)
    except grpc.RpcError as e:
        assert e.code() in (Code.PERMISSION_DENIED, Code.FAILED_PRECONDITION,  # type: ignore[attr-defined]
                            Code.INVALID_ARGUMENT), e
        assert len(e.details() or "") <= MAX_DETAIL  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------------------------
# 2. Every number a peer sends is finite.

def double_fields(d: Descriptor, prefix: str = "") -> set[str]:
    out: set[str] = set()
    for f in d.fields:
        name = f"{prefix}{f.name}"
        if f.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
            out.add(name)
        elif f.type == FieldDescriptor.TYPE_MESSAGE:
            out |= double_fields(f.message_type, f"{name}.")
    return out


def test_the_floats_peers_send_are_the_checked_ones() -> None:
    """Every float a client can send; a new one must join the finiteness test below."""
    sent = set()
    for m in pb.DESCRIPTOR.services_by_name["Federation"].methods:
        sent |= {f"{m.input_type.name}.{f}" for f in double_fields(m.input_type)}
    assert sent == {"JoinRequest.expert_return", "UpdateChunk.metrics.value",
                    "HeartbeatRequest.metrics.value"}


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, float("-nan")])
def test_non_finite_numbers_refused(live: tuple[Live, Recorder], bad: float) -> None:
    srv, rec = live
    stub, md = srv.stub("client0")
    code, details = code_of(lambda: stub.Join(join_req("client0", expert_return=bad), timeout=10,
                                                metadata=md))
    assert code == Code.INVALID_ARGUMENT and "expert_return" in details
    assert not srv.c.state.roster
    sid = stub.Join(join_req("client0", expert_return=123.5), timeout=10, metadata=md).session_id
    code, _ = code_of(lambda: stub.Heartbeat(pb.HeartbeatRequest(session_id=sid,
                                                                   metrics={"eval/x": bad}),
                                               timeout=10, metadata=md))
    assert code == Code.INVALID_ARGUMENT
    srv.c.open_round()
    code, _ = code_of(lambda: stub.PushUpdate(pb.UpdateChunk(
        session_id=sid, round=1, nonce="n", num_local_steps=1, metrics={"irl/x": bad},
        chunk=chunk_payload(b"abc")[0]), timeout=10, metadata=md))
    assert code == Code.INVALID_ARGUMENT
    srv.c.close_round()
    state = strict_json((Path(srv.settings.run_dir) / "state.json").read_text())
    assert state["roster"]["client0"]["expert_return"] == 123.5
    assert len(rec.refused()) == 3


# ---------------------------------------------------------------------------------------------
# 3. The announced chunk size is the size accepted.

def test_announced_chunk_size_is_enforced(tmp_path: Path, creds: Path, grid: Grid) -> None:
    srv = Live(tmp_path, creds, chunk_size=1024, min_clients=1)
    try:
        stub, md = srv.stub("client0")
        reply = stub.Join(join_req("client0"), timeout=10, metadata=md)
        assert reply.chunk_size == 1024
        srv.c.open_round()
        groups = grid.groups()

        def push(chunk: pb.PayloadChunk, nonce: str) -> pb.PushReply:
            return stub.PushUpdate(pb.UpdateChunk(session_id=reply.session_id, round=1, nonce=nonce,
                                                  chunk=chunk, num_local_steps=1), timeout=10,
                                   metadata=md)

        payload = serialize_groups(groups)
        assert len(payload) > 2 * 1024
        for size in (1025, 2048, 1 << 20):
            (first, *_) = chunk_payload(payload, size)
            code, details = code_of(lambda first=first, size=size: push(first, f"big{size}"))
            assert code == Code.INVALID_ARGUMENT and "1024" in details, (size, details)
        # A declared size beyond what the run's groups can serialize to: refused before buffering.
        huge = pb.PayloadChunk(index=0, total=1 << 16, total_size=1 << 28, sha256=b"\0" * 32,
                               data=b"x" * 1024)
        code, details = code_of(lambda: push(huge, "huge"))
        assert code == Code.INVALID_ARGUMENT and "exceeds the limit" in details
        assert srv.c.round is not None and not srv.c.round.uploads
        last = None
        for ch in chunk_payload(payload, 1024):
            last = push(ch, "ok")
        assert last is not None and last.complete and 0 in srv.c.round.arrived
    finally:
        srv.close()


# ---------------------------------------------------------------------------------------------
# 4. Bytes that are not the method's message: INVALID_ARGUMENT, logged.

GARBAGE = [b"\xff\xff\xff\xff", b"\x0a\xff\xff\xff\x0f", b"\x0a\x05ab", b"\x07", b"\x80" * 11,
           pb.JoinRequest(client_id="client0", env_id=GRID).SerializeToString()[:-2]]


def test_undecodable_requests_refused_and_logged(live: tuple[Live, Recorder],
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    srv, rec = live
    monkeypatch.setattr(gate, "REFUSAL_BURST", 1000)  # every line, not the first few a window
    channel = srv.channel("client0")
    md = srv.sec("client0").metadata()
    n = 0
    for method in ("Join", "WaitRound", "PushUpdate", "Heartbeat", "Leave"):
        raw = channel.unary_unary(f"/{SERVICE_NAME}/{method}")
        for blob in GARBAGE:
            try:
                raw(blob, timeout=10, metadata=md)
            except grpc.RpcError as e:
                # A blob can happen to parse as the message (then the coordinator refuses it).
                assert e.code() in (Code.INVALID_ARGUMENT, Code.NOT_FOUND,  # type: ignore[attr-defined]
                                    Code.FAILED_PRECONDITION, Code.PERMISSION_DENIED), (method, blob, e)
                n += 1
    logged = rec.refused()
    assert len(logged) == n
    assert sum("that are not a" in kw["reason"] for kw in logged) >= 5 * 4
    assert not srv.c.state.roster


def test_a_client_that_keeps_sending_junk_is_refused_unread_for_a_while(
        live: tuple[Live, Recorder], monkeypatch: pytest.MonkeyPatch) -> None:
    srv, rec = live
    monkeypatch.setattr(gate, "JUNK_STRIKES", 4)
    monkeypatch.setattr(gate, "JUNK_BOX_S", 1.5)
    monkeypatch.setattr(gate, "JUNK_HOLD_S", 0.5)
    stub0, md0 = srv.stub("client0")
    stub1, md1 = srv.stub("client1")
    junk = srv.channel("client0").unary_unary(f"/{SERVICE_NAME}/Heartbeat")
    for _ in range(4):
        code, _ = code_of(lambda: junk(b"\x07", timeout=10, metadata=md0))
        assert code == grpc.StatusCode.INVALID_ARGUMENT
    # Boxed: even a valid Join is held, then refused unread (the roster stays empty) ...
    t0 = time.monotonic()
    code, details = code_of(lambda: stub0.Join(join_req("client0"), timeout=10, metadata=md0))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "too many malformed" in details
    assert time.monotonic() - t0 >= 0.45, details
    assert "client0" not in srv.c.state.roster
    assert [kw["source"] for ev, kw in rec.events if ev == "penalty box"] == ["client0"]
    # ... other clients are not ...
    assert stub1.Join(join_req("client1"), timeout=10, metadata=md1).accepted
    # ... and once the box time is over, the client is served again.
    time.sleep(1.6)
    assert stub0.Join(join_req("client0"), timeout=10, metadata=md0).accepted


def test_a_boxed_client_is_held_and_cannot_hold_more_than_its_calls(
        live: tuple[Live, Recorder], monkeypatch: pytest.MonkeyPatch) -> None:
    """The tarpit: a boxed client's calls are held JUNK_HOLD_S before their refusal, so one that
    retries at once costs a held call per JUNK_HOLD_S; at most max_calls_per_peer of them are held
    (more are refused at once), and other clients are served meanwhile."""
    srv, _ = live
    monkeypatch.setattr(gate, "JUNK_STRIKES", 3)
    monkeypatch.setattr(gate, "JUNK_BOX_S", 30.0)
    monkeypatch.setattr(gate, "JUNK_HOLD_S", 2.0)
    md0 = srv.sec("client0").metadata()
    junk = srv.channel("client0").unary_unary(f"/{SERVICE_NAME}/PushUpdate")
    for _ in range(3):
        code, _ = code_of(lambda: junk(b"\x07", timeout=10, metadata=md0))
        assert code == Code.INVALID_ARGUMENT
    limit = srv.settings.max_calls_per_peer
    t0 = time.monotonic()
    held = [junk.future(b"\x07", timeout=10, metadata=md0) for _ in range(limit)]
    time.sleep(0.5)  # all of them are in the server, held
    # One more is refused at once, naming the limit ...
    code, details = code_of(lambda: junk(b"\x07", timeout=10, metadata=md0))
    assert code == Code.RESOURCE_EXHAUSTED and f"limit {limit}" in details, details
    assert time.monotonic() - t0 < 1.5
    # ... other clients are answered meanwhile ...
    stub1, md1 = srv.stub("client1")
    t1 = time.monotonic()
    assert stub1.Join(join_req("client1"), timeout=10, metadata=md1).accepted
    assert time.monotonic() - t1 < 1.0
    # ... and the held ones are refused after the hold, naming it and the box time left.
    for f in held:
        with pytest.raises(grpc.RpcError) as e:
            f.result()
        assert e.value.code() == Code.RESOURCE_EXHAUSTED  # type: ignore[attr-defined]
        assert "held 2 s" in (e.value.details() or ""), e.value.details()  # type: ignore[attr-defined]
    assert time.monotonic() - t0 >= 1.95
    assert not srv.c.state.roster.get("client0")


@given(st.binary(max_size=200))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_bytes_never_answer_internal(live: tuple[Live, Recorder], blob: bytes) -> None:
    srv, _ = live
    raw = srv.channel("client1").unary_unary(f"/{SERVICE_NAME}/PushUpdate")
    try:
        raw(blob, timeout=10, metadata=srv.sec("client1").metadata())
    except grpc.RpcError as e:
        assert e.code() in (Code.INVALID_ARGUMENT, Code.NOT_FOUND)  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------------------------
# 5. Stalled and unauthenticated streams hold nothing that honest clients need.

async def _hold(target: str, sec: ClientSecurity, n: int, token: bool,
                release: threading.Event, codes: list[grpc.StatusCode | None]) -> None:
    creds = sec.channel_credentials()
    assert creds is not None
    async with grpc.aio.secure_channel(target, creds, channel_options()) as ch:
        md = sec.metadata() if token else None
        calls = [ch.stream_stream(f"/{SERVICE_NAME}/Heartbeat")(metadata=md) for _ in range(n)]
        while not release.is_set():
            await asyncio.sleep(0.05)
        for c in calls:
            if c.done():
                codes.append(await c.code())
            else:
                codes.append(None)
                c.cancel()


def test_stalled_and_unauthenticated_streams_while_honest_clients_finish(
        tmp_path: Path, creds: Path, grid: Grid, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = Recorder()
    monkeypatch.setattr(gate, "log", rec)
    srv = Live(tmp_path, creds, first_message_timeout_s=120, max_calls_per_peer=16,
               heartbeat_interval_s=0.5, liveness_timeout_s=6)
    release = threading.Event()
    codes: dict[str, list[grpc.StatusCode | None]] = {"stalled": [], "no token": []}
    # 8 registered identities x 40 streams that never send a message, and 320 streams with a
    # CA-signed certificate and no token: 640 in all, ten times the thread pool of the old server.
    holders = [threading.Thread(target=asyncio.run, args=(_hold(
        srv.target, srv.sec(cid), 40, True, release, codes["stalled"]),)) for cid in STALLERS]
    holders += [threading.Thread(target=asyncio.run, args=(_hold(
        srv.target, srv.sec(cid, token=None), 40, False, release, codes["no token"]),))
        for cid in STALLERS]
    for t in holders:
        t.start()
    coord = threading.Thread(target=srv.c.run, daemon=True)
    try:
        deadline = time.monotonic() + 30
        while sum(srv.server.service.peers.open.values()) < 8 * 16 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sum(srv.server.service.peers.open.values()) == 8 * 16  # each staller at its limit
        coord.start()
        shard = load_shard(grid.shard, SPACE)
        rcs: list[int] = []
        sessions = [Session(srv.target, cid, shard, SPACE, i, security=srv.sec(cid))
                    for i, cid in enumerate(HONEST)]
        clients = [threading.Thread(target=lambda s=s: rcs.append(run_client(s, GRID)))
                   for s in sessions]
        for t in clients:
            t.start()
        health = health_pb2_grpc.HealthStub(srv.channel("client0"))
        waits = []
        while any(t.is_alive() for t in clients):
            t0 = time.monotonic()
            assert health.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME),
                                timeout=5).status == health_pb2.HealthCheckResponse.SERVING
            waits.append(time.monotonic() - t0)
            time.sleep(0.05)
            assert time.monotonic() - deadline < 120, "honest clients did not finish"
        assert rcs == [0, 0, 0]
        assert max(waits) < 1.0, max(waits)
        coord.join(30)
        summary = strict_json((Path(srv.settings.run_dir) / "summary.json").read_text())
        assert summary["rounds"] == 2
        # The stalled streams were still held when the run ended.
        assert sum(srv.server.service.peers.open.values()) == 8 * 16
    finally:
        release.set()
        for t in holders:
            t.join(30)
        for s in locals().get("sessions", []):
            s.close()
        srv.close()
    # Beyond its limit a staller is refused (RESOURCE_EXHAUSTED); streams beyond a connection's
    # HTTP/2 limit may be reset by the transport (REFUSED_STREAM, UNAVAILABLE to the caller):
    # whether that happens depends on how grpc's core packs the 40 streams onto connections, so
    # it is allowed, not required (the fresh-clone CI saw none).
    assert codes["stalled"].count(None) == 8 * 16
    assert Code.RESOURCE_EXHAUSTED in codes["stalled"]
    assert set(codes["stalled"]) <= {None, Code.RESOURCE_EXHAUSTED, Code.UNAVAILABLE}
    assert set(codes["no token"]) <= {Code.UNAUTHENTICATED, Code.UNAVAILABLE}
    assert codes["no token"].count(Code.UNAUTHENTICATED) >= 8 * 32 * 0.5
    refused = rec.refused()  # every refusal logged, or counted once its source's burst is logged
    assert sum(kw["code"] == "UNAUTHENTICATED" for kw in refused) + rec.unlogged(
        "UNAUTHENTICATED") == codes["no token"].count(Code.UNAUTHENTICATED)
