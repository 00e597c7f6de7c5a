"""Sending the global model to many clients at once costs the server max_payload_sends copies of
a chunk, not one per waiting client: the long polls that a round's opening wakes queue for a
send slot before their reply is built (docs/load.md: 1,000 clients, 776 -> 661 MB)."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import pytest

from fmlirl.common.wire import PROTOCOL_VERSION
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.service import FederationService, Limits
from tests.server.conftest import Grid


class HeldContext:
    """A call whose replies are taken only once ``release`` is set (a slow peer's transport)."""

    def __init__(self, release: asyncio.Event, writing: list[int]) -> None:
        self.release, self.writing = release, writing
        self.written: list[bytes] = []

    async def write(self, data: bytes) -> None:
        self.writing.append(1)
        await self.release.wait()
        self.written.append(data)


@pytest.mark.parametrize("sends", [1, 3])
def test_long_polls_woken_at_once_build_at_most_payload_sends_replies(
        grid: Grid, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sends: int) -> None:
    n = 8
    c = Coordinator(grid.settings(tmp_path, min_clients=n), grid.space)
    sids = [c.join(f"c{i}", PROTOCOL_VERSION, 5, grid.env, grid.sp, i).session_id for i in range(n)]
    built: list[int] = []
    original = FederationService._chunk_field

    def counted(self: FederationService, chunk: pb.PayloadChunk) -> bytes:
        built.append(1)  # one reply carrying the chunk is being made
        return original(self, chunk)

    monkeypatch.setattr(FederationService, "_chunk_field", counted)

    async def scenario() -> tuple[list[int], list[int], list[HeldContext]]:
        limits = dataclasses.replace(Limits.of(c.settings), payload_sends=sends)
        service = FederationService(c, "{}", None, limits)
        release, writing = asyncio.Event(), []
        contexts = [HeldContext(release, writing) for _ in sids]
        polls = [asyncio.ensure_future(service.wait_round(
            pb.WaitRoundRequest(session_id=sid, round=1, wait_timeout_ms=5000), ctx, None))
            for sid, ctx in zip(sids, contexts, strict=True)]
        await asyncio.sleep(0.05)  # every poll waits for the round
        c.open_round()  # wakes them all at once
        for _ in range(500):  # until the send slots are taken (at most 5 s)...
            await asyncio.sleep(0.01)
            if len(writing) >= sends:
                break
        await asyncio.sleep(0.2)  # ...and a while more, for the other polls to go as far as they can
        held = (len(built), len(writing))
        release.set()
        await asyncio.gather(*polls)
        service.close()
        return list(held), [len(built), len(writing)], contexts

    held, done, contexts = asyncio.run(scenario())
    # While the first replies are still being sent, only as many have been built as there are
    # send slots; the other polls wait, holding no copy of the model.
    assert held == [sends, sends]
    assert done == [n, n]
    replies = [pb.RoundChunk.FromString(ctx.written[0]) for ctx in contexts]
    assert all(r.ready and r.round == 1 and r.chunk.total >= 1 for r in replies)
    assert len({ctx.written[0] for ctx in contexts}) == 1  # the same model for every client
