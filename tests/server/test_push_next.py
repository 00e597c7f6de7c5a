"""A push that asks for the next round (``UpdateChunk.wait_next_ms``) is held as WaitRound's long
poll once its update is counted, and answered with that round's first chunk in
``PushReply.next``: a client makes one call a round fewer (docs/load.md). Over real gRPC, so the
spliced reply is what the generated stubs decode."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest

from fmlirl.client.session import Session
from fmlirl.common.grpc_options import channel_options
from fmlirl.common.shards import load_shard
from fmlirl.common.wire import PROTOCOL_VERSION, chunk_groups, group_spec
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server.coordinator import NOT_OPEN, Coordinator
from fmlirl.server.service import start_server
from tests.server.conftest import Grid


@pytest.fixture
def two(tmp_path: Path, grid: Grid) -> Iterator[tuple[Coordinator, Any, list[str], int]]:
    """A served coordinator (one upload slot, no run thread: the test opens and closes rounds)
    and two joined clients' sessions on one stub."""
    s = grid.settings(tmp_path, round_deadline_s=60, upload_slots=1)
    c = Coordinator(s, grid.space)
    server, port = start_server(c, s.learner_json(), "127.0.0.1", 0)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=channel_options())
    stub = pb_grpc.FederationStub(channel)
    sids = [stub.Join(pb.JoinRequest(
        client_id=cid, protocol_version=PROTOCOL_VERSION, shard_size=5, env_id=grid.env,
        space=pb.SpaceSpec(kind=grid.sp[0], obs_dim=grid.sp[1], act_dim=grid.sp[2])),
        timeout=10).session_id for cid in ("a", "b")]
    try:
        yield c, stub, sids, port
    finally:
        channel.close()
        server.stop(grace=None).wait(10)


def _push(stub: Any, sid: str, r: int, grid: Grid, wait_ms: int = 0) -> pb.PushReply:
    (chunk,) = chunk_groups(grid.groups())
    reply: pb.PushReply = stub.PushUpdate(pb.UpdateChunk(
        session_id=sid, round=r, nonce=f"{sid}-{r}", chunk=chunk, num_local_steps=1,
        metrics={"irl/reward_gap": 1.0}, wait_next_ms=wait_ms), timeout=30)
    return reply


def _until(cond: Any, what: str) -> None:
    end = time.monotonic() + 10
    while not cond():
        assert time.monotonic() < end, what
        time.sleep(0.01)


def test_a_push_asking_for_the_next_round_is_answered_with_its_first_chunk(
        two: tuple[Coordinator, Any, list[str], int], grid: Grid) -> None:
    c, stub, (a, b), _ = two
    c.open_round()
    held: list[pb.PushReply] = []
    t = threading.Thread(target=lambda: held.append(_push(stub, a, 1, grid, wait_ms=8000)))
    t.start()
    _until(lambda: c.round is not None and 0 in c.round.arrived, "a's update was not counted")
    # The held call has left its upload slot (there is one): b's push is taken meanwhile, and
    # without wait_next_ms it is answered at once, with no next.
    plain = _push(stub, b, 1, grid)
    assert plain.complete and not plain.HasField("next")
    assert t.is_alive() and not held  # a waits for round 2
    c.close_round()
    c.open_round()
    t.join(10)
    (reply,) = held
    assert reply.accepted and reply.complete and not reply.duplicate
    asked = stub.WaitRound(pb.WaitRoundRequest(session_id=b, round=2, chunk_index=0), timeout=10)
    nxt = reply.next
    assert nxt.ready and nxt.round == 2 and nxt.selected and not nxt.finished
    assert nxt.chunk.total >= 1 and nxt.chunk == asked.chunk  # the model WaitRound gives
    assert list(nxt.groups) == list(asked.groups) and nxt.local_steps == asked.local_steps


def test_a_push_whose_next_round_does_not_open_in_time_says_so(
        two: tuple[Coordinator, Any, list[str], int], grid: Grid) -> None:
    c, stub, (a, _), _ = two
    c.open_round()
    t0 = time.monotonic()
    reply = _push(stub, a, 1, grid, wait_ms=300)
    assert time.monotonic() - t0 >= 0.3  # held as a long poll for its time
    assert reply.complete and reply.HasField("next")
    assert not reply.next.ready and reply.next.reason == NOT_OPEN and not reply.next.HasField("chunk")
    # A repeated push (a retry after a lost answer) is a duplicate, and may wait again.
    again = _push(stub, a, 1, grid, wait_ms=1)
    assert again.complete and again.duplicate and not again.next.ready


def test_the_final_state_comes_with_the_last_round_s_push(tmp_path: Path, grid: Grid) -> None:
    s = grid.settings(tmp_path, rounds=1, min_clients=1, round_deadline_s=60)
    c = Coordinator(s, grid.space)
    server, port = start_server(c, s.learner_json(), "127.0.0.1", 0)
    session = Session(f"127.0.0.1:{port}", "a", load_shard(grid.shard, grid.space), grid.space, 0)
    asked: list[int] = []
    try:
        session.join()
        real = session.stub.WaitRound

        def counted(req: pb.WaitRoundRequest, **kw: Any) -> Any:
            asked.append(req.round)
            return real(req, **kw)

        session.stub.WaitRound = counted  # type: ignore[method-assign]
        c.open_round()
        head, _ = session.fetch(1, None)
        assert head.round == 1 and asked == [1]
        done = threading.Thread(target=lambda: (_until(lambda: c.round is not None and c.round.arrived,
                                                       "no update"), c.close_round()))
        done.start()
        groups = grid.groups()
        assert session.push(1, groups, {"irl/reward_gap": 1.0}, 1, wait_next_ms=8000)
        done.join(10)
        assert session.ahead is not None and session.ahead.finished
        final, state = session.fetch(2, group_spec(groups))
        assert final.finished and asked == [1]  # no WaitRound for the final state
        assert set(state) == set(groups)
        assert session.ahead is None
    finally:
        session.close()
        server.stop(grace=None).wait(10)
