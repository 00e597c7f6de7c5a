"""The gate every call of the Federation service passes before anything per call is committed
to it (:mod:`fmlirl.server.service` runs it), and its bookkeeping:

1. **who** (:class:`~fmlirl.server.auth.Authenticator`): the TLS certificate and the bearer token
   are checked as the call starts, before its request message is read, so a peer without valid
   credentials is refused at once and holds nothing; so is a client in the
   :class:`PenaltyBox` (it kept sending malformed requests);
2. **how many** (:class:`PeerCalls`): one client (one address when authentication is off) may
   have ``max_calls_per_peer`` calls open at once, and one connection
   ``max_streams_per_connection`` HTTP/2 streams; more are refused with RESOURCE_EXHAUSTED;
3. **the request**: it must arrive within ``first_message_timeout_s`` (DEADLINE_EXCEEDED
   otherwise), and it is decoded: bytes that are not the method's message are refused with
   INVALID_ARGUMENT.

Every refusal is logged, with its peer, and its reason is cut to :data:`MAX_DETAIL`
characters in the status and the log alike; per source (client, or host when unauthenticated)
and code, the first :data:`REFUSAL_BURST` of every :data:`REFUSAL_WINDOW_S` one line each and
the rest counted in one line (:class:`RefusalLog`), so junk sent as fast as a peer can costs
the log a few lines, not one per request. Everything here is used on the event loop only
(:class:`Tally` is also read from another thread).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import grpc

from fmlirl.common.logs import get_logger
from fmlirl.server.settings import ServerSettings

log = get_logger("fmlirl.server")
MAX_DETAIL = 512
"""Characters of a refusal's reason in its status and its log line (a reason may quote what a
peer sent; gRPC's metadata limit is 8 KiB)."""
REFUSAL_BURST = 5
"""Refusals logged in full per source and status code in each REFUSAL_WINDOW_S."""
REFUSAL_WINDOW_S = 30.0
REFUSAL_SOURCES = 4096
"""Sources whose refusals are counted apart; beyond, refusals are counted under ``*``."""
JUNK_STRIKES = 10
"""Requests refused as malformed (INVALID_ARGUMENT) from one source within JUNK_WINDOW_S that put
it in the penalty box ..."""
JUNK_WINDOW_S = 10.0
JUNK_BOX_S = 30.0
"""... for this long: its calls are refused unread, each after being held for ..."""
JUNK_HOLD_S = 10.0
"""... this long (or the box time left, if less): a source that retries each refusal then costs
the server a held call every JUNK_HOLD_S, not a call per attempt. At most max_calls_per_peer
calls of a source are held; more are refused at once."""


def bounded(text: str, limit: int = MAX_DETAIL) -> str:
    """``text`` cut to ``limit`` characters (marked), for a status or a log line."""
    return text if len(text) <= limit else text[: limit - 14] + " ...(cut here)"


class GateError(Exception):
    """A call the gate refuses; becomes the status ``code`` with ``reason``."""

    def __init__(self, code: grpc.StatusCode, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason


@dataclass(frozen=True)
class Limits:
    """What one peer and the whole server may hold (from :class:`ServerSettings`)."""

    calls_per_peer: int
    streams_per_connection: int
    first_message_s: float
    payload_sends: int
    upload_slots: int

    @classmethod
    def of(cls, s: ServerSettings) -> Limits:
        return cls(s.max_calls_per_peer, s.max_streams_per_connection, s.first_message_timeout_s,
                   s.max_payload_sends, s.upload_slots)


class PeerCalls:
    """Open calls per peer, bounded (used on the event loop only)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.open: dict[str, int] = {}

    def enter(self, peer: str) -> None:
        n = self.open.get(peer, 0)
        if n >= self.limit:
            raise GateError(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{n} calls of this peer are open "
                          f"(limit {self.limit}); retry when one has ended")
        self.open[peer] = n + 1

    def leave(self, peer: str) -> None:
        n = self.open.pop(peer, 1) - 1
        if n > 0:
            self.open[peer] = n


def source_of(identity: str | None, peer: str) -> str:
    """Whom a refusal is counted against: the authenticated client, else the peer's host (every
    connection of one host has its own port)."""
    if identity is not None:
        return identity
    host, sep, port = peer.rpartition(":")
    return host if sep and port.isdigit() else peer


class RefusalLog:
    """Log lines of refusals, bounded: per source and status code, the first
    :data:`REFUSAL_BURST` of each :data:`REFUSAL_WINDOW_S` are logged one by one, the others
    counted and reported in one ``refusals not logged`` line when their window ends (at the next
    refusal, at :meth:`sweep`, or at :meth:`flush`). A peer sending junk as fast as it can costs
    the log a few lines a second, not one per request. Used on the event loop only."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._windows: dict[tuple[str, str], list[float]] = {}
        """(source, code) -> [window start, lines logged, refusals not logged]."""

    def refused(self, identity: str | None, peer: str, code: str, **fields: Any) -> None:
        now = self.clock()
        key = (source_of(identity, peer), code)
        if key not in self._windows and len(self._windows) >= REFUSAL_SOURCES:
            self.sweep()
            if len(self._windows) >= REFUSAL_SOURCES:
                key = ("*", code)
        w = self._windows.get(key)
        if w is not None and now - w[0] >= REFUSAL_WINDOW_S:
            self._report(key, w)
            w = None
        if w is None:
            w = self._windows[key] = [now, 0, 0]
        if w[1] < REFUSAL_BURST:
            w[1] += 1
            log.warning("refused", code=code, peer=bounded(peer, 128), identity=identity, **fields)
        else:
            w[2] += 1

    @property
    def held(self) -> int:
        """Windows held (at most :data:`REFUSAL_SOURCES` and one per code for ``*``)."""
        return len(self._windows)

    def sweep(self) -> None:
        """Report and forget every window that has ended."""
        now = self.clock()
        for key in [k for k, w in self._windows.items() if now - w[0] >= REFUSAL_WINDOW_S]:
            self._report(key, self._windows.pop(key))

    def flush(self) -> None:
        """Report every count not yet reported (the server is stopping)."""
        for key, w in list(self._windows.items()):
            self._report(key, w)
        self._windows.clear()

    @staticmethod
    def _report(key: tuple[str, str], w: list[float]) -> None:
        if w[2]:
            log.warning("refusals not logged", source=bounded(key[0], 128), code=key[1],
                        count=int(w[2]), window_s=REFUSAL_WINDOW_S)
            w[2] = 0


class PenaltyBox:
    """Sources (see :func:`source_of`) that keep sending malformed requests, refused at the gate
    for a while: :data:`JUNK_STRIKES` INVALID_ARGUMENT refusals within :data:`JUNK_WINDOW_S` box
    a source for :data:`JUNK_BOX_S`, during which its calls are refused as they start
    (RESOURCE_EXHAUSTED, naming the time left) without reading or decoding their request. At most
    :data:`REFUSAL_SOURCES` sources are tracked; beyond, a new source is not tracked until old
    ones have expired. Used on the event loop only."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._sources: dict[str, list[float]] = {}
        """source -> [window start, strikes, boxed until]."""

    def boxed(self, source: str) -> float:
        """Seconds ``source`` stays in the box (0: it is not)."""
        s = self._sources.get(source)
        return max(0.0, s[2] - self.clock()) if s is not None else 0.0

    def strike(self, source: str) -> None:
        now = self.clock()
        s = self._sources.get(source)
        if s is None or (now - s[0] >= JUNK_WINDOW_S and now >= s[2]):
            if s is None and len(self._sources) >= REFUSAL_SOURCES:
                self._expire(now)
                if len(self._sources) >= REFUSAL_SOURCES:
                    return
            s = self._sources[source] = [now, 0.0, 0.0]
        s[1] += 1
        if s[1] >= JUNK_STRIKES and now >= s[2]:
            s[2] = now + JUNK_BOX_S
            log.warning("penalty box", source=bounded(source, 128), strikes=int(s[1]),
                        window_s=JUNK_WINDOW_S, boxed_s=JUNK_BOX_S)
            s[0], s[1] = now + JUNK_BOX_S, 0.0  # a new window once out of the box

    @property
    def held(self) -> int:
        """Sources tracked."""
        return len(self._sources)

    def _expire(self, now: float) -> None:
        for k in [k for k, s in self._sources.items() if now - s[0] >= JUNK_WINDOW_S
                  and now >= s[2]]:
            del self._sources[k]


class Tally:
    """Counts by key, bumped on the event loop and read from another thread (the operators'
    view); the keys are few (method x status code)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[tuple[str, str], int] = {}

    def add(self, key: tuple[str, str]) -> None:
        with self._lock:
            self._counts[key] = self._counts.get(key, 0) + 1

    def snapshot(self) -> dict[tuple[str, str], int]:
        with self._lock:
            return dict(self._counts)
