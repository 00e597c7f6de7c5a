"""The uploads of one round being reassembled, on bytes: per nonce, the client it belongs to,
its :class:`~fmlirl.common.wire_chunks.Reassembler`, when it last received a chunk, and the
request bytes that carried it so far.

Bounded: at most ``max_uploads_in_flight`` partial uploads are buffered at once (each at most one
update's bytes); those idle past ``upload_idle_s`` are dropped to make room, and when none is,
the caller is told to retry (RESOURCE_EXHAUSTED). One upload in flight per client: a new nonce
of a client drops its abandoned one.

Plain data, no locking: the coordinator opens and drops uploads under its lock, and only pushes
(one at a time) feed a Reassembler and count its bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fmlirl.common.logs import get_logger
from fmlirl.common.wire_chunks import ChunkLike, Reassembler
from fmlirl.common.wire_limits import WireLimits
from fmlirl.server.refusals import Code, RefusedError

log = get_logger("fmlirl.server")


@dataclass
class Uploads:
    """The partial uploads of one open round, by nonce."""

    limits: WireLimits
    max_in_flight: int
    idle_s: float
    assemblers: dict[str, tuple[int, Reassembler]] = field(default_factory=dict)
    """nonce -> (the uploading client's index, its reassembler)."""
    touched: dict[str, float] = field(default_factory=dict)
    """When each partial upload last received a chunk."""
    wire_pending: dict[str, int] = field(default_factory=dict)
    """Request bytes of each upload not yet counted, by nonce (touched by pushes only, one at a
    time)."""

    def __len__(self) -> int:
        return len(self.assemblers)

    def open(self, nonce: str, index: int, now: float) -> Reassembler:
        """The reassembler of upload ``nonce`` of client ``index``, made if new (dropping that
        client's other uploads and making room); refuses a nonce another client's upload
        holds (INVALID_ARGUMENT) and a full server (RESOURCE_EXHAUSTED)."""
        if nonce not in self.assemblers:  # one upload in flight per client: drop an abandoned one
            for other in [n for n, (i, _) in self.assemblers.items() if i == index]:
                self.drop(other)
            self._make_room(now)
        owner, asm = self.assemblers.setdefault(nonce, (index, Reassembler(self.limits)))
        self.touched[nonce] = now
        if owner != index:
            raise RefusedError(Code.INVALID_ARGUMENT, "nonce belongs to another client's upload")
        return asm

    def add(self, nonce: str, asm: Reassembler, chunk: ChunkLike, wire_bytes: int) -> bool:
        """Feed one chunk to ``nonce``'s reassembler (raises :class:`WireError` from it) and
        count the request bytes that carried it (a retried chunk crossed the wire too); whether
        the payload is complete (its SHA-256 checked)."""
        done = asm.add(chunk)
        self.wire_pending[nonce] = self.wire_pending.get(nonce, 0) + wire_bytes
        return done

    def drop(self, nonce: str) -> None:
        """Forget upload ``nonce``'s buffer (its pending wire bytes stay, for its count)."""
        self.assemblers.pop(nonce, None)
        self.touched.pop(nonce, None)

    def counted(self, nonce: str) -> int:
        """The request bytes of upload ``nonce``, now counted (forgotten here)."""
        return self.wire_pending.pop(nonce, 0)

    def _make_room(self, now: float) -> None:
        """Room for one more partial upload, or RESOURCE_EXHAUSTED."""
        limit = self.max_in_flight
        if len(self.assemblers) < limit:
            return
        for n in [n for n, t in self.touched.items() if now - t > self.idle_s]:
            log.warning("partial upload dropped: idle", index=self.assemblers[n][0],
                        idle_s=round(now - self.touched[n], 1))
            self.drop(n)
        if len(self.assemblers) >= limit:
            raise RefusedError(Code.RESOURCE_EXHAUSTED, f"{limit} uploads are in flight (the "
                               "server's max_uploads_in_flight); retry shortly")
