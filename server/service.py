"""The gRPC layer, on grpc's asyncio server: admission, decoding and refusals; the rounds are the
:class:`Coordinator`'s.

Every call passes one gate, in this order, before anything per call is committed to it:

1. **who** (:class:`~fmlirl.server.auth.Authenticator`): the TLS certificate and the bearer token
   are checked as the call starts, before its request message is read, so a peer without valid
   credentials is refused at once and holds nothing; so is a client in the
   :class:`PenaltyBox` (it kept sending malformed requests);
2. **how many**: one client (one address when authentication is off) may have
   ``max_calls_per_peer`` calls open at once, and one connection ``max_streams_per_connection``
   HTTP/2 streams; more are refused with RESOURCE_EXHAUSTED;
3. **the request**: it must arrive within ``first_message_timeout_s`` (DEADLINE_EXCEEDED
   otherwise), and it is decoded here: bytes that are not the method's message are refused with
   INVALID_ARGUMENT;
4. **the coordinator**, which validates the fields and refuses with its own codes.

Every refusal is logged, with its peer, and its reason is cut to :data:`MAX_DETAIL`
characters in the status and the log alike; per source (client, or host when unauthenticated)
and code, the first :data:`REFUSAL_BURST` of every :data:`REFUSAL_WINDOW_S` one line each and
the rest counted in one line (:class:`RefusalLog`), so junk sent as fast as a peer can costs
the log a few lines, not one per request. No call holds a thread while it waits: a long poll
awaits a round's opening or closing (:attr:`Coordinator.listeners`), and at most
``max_payload_sends`` replies carrying a chunk of the global model are being sent at once (so N
clients fetching a round cost the server one model, not N; the chunk is serialized once).
Every call runs on the one event loop except the uploads, which one folding thread takes in
turn: the digest, decoding and checks of a Hopper-sized update (about a millisecond, most of it
in hashlib, numpy and torch with the GIL released) run there outside the coordinator's lock, so
heartbeats and long polls are answered meanwhile (docs/load.md has what it changed).

The handlers are registered raw (bytes in, bytes out) for the service in ``federation.proto``;
the generated client stubs call them unchanged.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf.message import DecodeError, Message
from grpc_health.v1 import health as grpc_health
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fmlirl.common.grpc_options import channel_options
from fmlirl.common.logs import get_logger
from fmlirl.common.wire import show
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.auth import Authenticator, AuthError, ServerSecurity
from fmlirl.server.coordinator import NOT_OPEN, Coordinator, RefusedError
from fmlirl.server.settings import ServerSettings

log = get_logger("fmlirl.server")
MAX_WAIT_S = 10.0
"""Longest a WaitRound call is held."""
MAX_DETAIL = 512
"""Characters of a refusal's reason in its status and its log line (a reason may quote what a
peer sent; gRPC's metadata limit is 8 KiB)."""
CHUNK_CACHE = 64
"""Serialized model chunks kept for WaitRound replies (of the current round's payload and final
state; at the default chunk size at most 64 MiB, cleared when full)."""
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
GRPC_PREFIX = 5
"""Bytes gRPC puts before every message (a compressed flag and the length), counted on the wire."""
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Federation"].full_name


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


class Changes:
    """An asyncio event that the coordinator's changes set, from any thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.event = asyncio.Event()

    def notify(self) -> None:
        self.loop.call_soon_threadsafe(self._fire)

    def _fire(self) -> None:
        # Waiters hold the event they took before looking at the state: set it, hand out a new one.
        self.event.set()
        self.event = asyncio.Event()


Handler = Callable[[Any, grpc.aio.ServicerContext, str | None, int], Awaitable[bytes | None]]
"""A method: the decoded request, the call, the caller's identity, the request's size in bytes
-> the reply's bytes (None when the method wrote its reply itself)."""


class FederationService:
    """The Federation service over a :class:`Coordinator` (created on the serving loop)."""

    def __init__(self, coordinator: Coordinator, learner_config_json: str,
                 authenticator: Authenticator | None, limits: Limits) -> None:
        self.c = coordinator
        self.learner_config_json = learner_config_json
        comp = coordinator.settings.compression
        self.compression_json = comp.model_dump_json() if comp.active() else ""
        priv = coordinator.settings.privacy
        self.privacy_json = priv.model_dump_json() if priv.secure_aggregation else ""
        self.auth = authenticator
        self.limits = limits
        self.loop = asyncio.get_running_loop()
        self.changes = Changes(self.loop)
        coordinator.listeners.append(self.changes.notify)
        self.peers = PeerCalls(limits.calls_per_peer)
        self.sends = asyncio.Semaphore(limits.payload_sends)
        self.upload_slots = asyncio.Semaphore(limits.upload_slots)
        self.uploading: set[str] = set()
        self._chunks: dict[int, tuple[pb.PayloadChunk, bytes]] = {}
        self.folder = ThreadPoolExecutor(1, thread_name_prefix="fmlirl-fold")
        self.refusals = RefusalLog()
        self.refused = Tally()
        """Refused calls by (method, status code), for the operators' view."""
        self.answered = Tally()
        """Calls answered, by (method, "OK")."""
        self.box = PenaltyBox()
        self.held = PeerCalls(limits.calls_per_peer)
        """Calls of boxed sources being held, per source (an unauthenticated host may have many
        connections)."""
        self._sweeper = self.loop.create_task(self._sweep_refusals())
        methods: dict[str, tuple[type[Message], Handler]] = {
            "Join": (pb.JoinRequest, self.join),
            "WaitRound": (pb.WaitRoundRequest, self.wait_round),
            "PushUpdate": (pb.UpdateChunk, self.push_update),
            "Heartbeat": (pb.HeartbeatRequest, self.heartbeat),
            "Leave": (pb.LeaveRequest, self.leave),
            "SecAgg": (pb.SecAggRequest, self.secagg),
        }
        self.handler = grpc.method_handlers_generic_handler(SERVICE_NAME, {
            name: grpc.stream_stream_rpc_method_handler(self._gate(name, req, fn))
            for name, (req, fn) in methods.items()})

    def close(self) -> None:
        if self.changes.notify in self.c.listeners:
            self.c.listeners.remove(self.changes.notify)
        self.folder.shutdown(wait=False, cancel_futures=True)
        self._sweeper.cancel()
        self.refusals.flush()

    async def aclose(self) -> None:
        """:meth:`close`, and wait for the sweeper to end (a task left pending when the loop
        stops is reported as destroyed)."""
        self.close()
        await asyncio.gather(self._sweeper, return_exceptions=True)

    def calls(self) -> dict[tuple[str, str], int]:
        """Every call by (method, status code): "OK" for those answered, else the refusal's."""
        return {**self.answered.snapshot(), **self.refused.snapshot()}

    async def _sweep_refusals(self) -> None:
        while True:  # counts of refusals not logged are reported within a window of their end
            await asyncio.sleep(REFUSAL_WINDOW_S)
            self.refusals.sweep()

    # -- the gate ---------------------------------------------------------------------------
    def _gate(self, method: str, request_type: type[Message], fn: Handler) -> Callable[..., Any]:
        async def call(request_iterator: Any, context: grpc.aio.ServicerContext) -> None:
            identity: str | None = None
            peer = context.peer()
            key: str | None = None  # whose open calls this one counts against, once entered
            try:
                if self.auth is not None:
                    try:
                        identity = self.auth.identify(context)
                    except AuthError as e:
                        raise GateError(e.code, str(e)) from None
                # Without authentication the peer is the connection (address and port).
                who = identity if identity is not None else peer
                self.peers.enter(who)
                key = who
                source = source_of(identity, peer)
                left = self.box.boxed(source)
                if left:  # held (a tarpit), then refused unread
                    held = min(left, JUNK_HOLD_S)
                    self.held.enter(source)  # at most calls_per_peer held per source
                    try:
                        await asyncio.sleep(held)
                    finally:
                        self.held.leave(source)
                    raise GateError(grpc.StatusCode.RESOURCE_EXHAUSTED, f"too many malformed "
                                    f"requests: this client's calls are held {held:.0f} s and "
                                    f"refused for {self.box.boxed(source):.0f} s more")
                if method == "PushUpdate":
                    # An upload is read only once it has one of the upload slots, one per peer: at
                    # most upload_slots chunks are held and folded at once, each folded before
                    # the next is read, and the calls waiting meanwhile are served between them.
                    if key in self.uploading:
                        raise GateError(grpc.StatusCode.RESOURCE_EXHAUSTED, "one upload call at a "
                                        "time per client; retry when the last one has answered")
                    self.uploading.add(key)
                    try:
                        async with self.upload_slots:
                            reply = await self._dispatch(method, request_type, fn, context,
                                                         identity)
                    finally:
                        self.uploading.discard(key)
                else:
                    reply = await self._dispatch(method, request_type, fn, context, identity)
                if reply is not None:
                    await context.write(reply)
                self.answered.add((method, "OK"))
            except GateError as e:
                reason = bounded(e.reason)
                self.refused.add((method, e.code.name))
                self.refusals.refused(identity, peer, e.code.name, method=method, reason=reason)
                if e.code == grpc.StatusCode.INVALID_ARGUMENT:
                    self.box.strike(source_of(identity, peer))
                await context.abort(e.code, reason)
            finally:
                if key is not None:
                    self.peers.leave(key)
        return call

    async def _read(self, context: grpc.aio.ServicerContext, method: str) -> bytes:
        try:  # a timeout scope, not wait_for: no task of its own for every call
            async with asyncio.timeout(self.limits.first_message_s):
                raw = await context.read()
        except TimeoutError:
            raise GateError(grpc.StatusCode.DEADLINE_EXCEEDED, f"no {method} request within "
                            f"{self.limits.first_message_s:g} s") from None
        if raw is grpc.aio.EOF:
            raise GateError(grpc.StatusCode.INVALID_ARGUMENT, f"{method}: no request message")
        return bytes(raw)

    async def _dispatch(self, method: str, request_type: type[Message], fn: Handler,
                        context: grpc.aio.ServicerContext, identity: str | None) -> bytes | None:
        raw = await self._read(context, method)
        try:
            request = request_type.FromString(raw)
        except DecodeError as e:
            raise GateError(grpc.StatusCode.INVALID_ARGUMENT, f"{method}: {len(raw)} bytes that "
                            f"are not a {request_type.__name__}: {e}") from None
        size = len(raw)
        del raw  # decoded: an update's bytes are not held twice while it waits to be folded
        return await fn(request, context, identity, size)

    def _owner_check(self, identity: str | None, session_id: str) -> None:
        if identity is None:
            return
        owner = self.c.session_owner(session_id)
        if owner is not None and owner != identity:
            raise GateError(grpc.StatusCode.PERMISSION_DENIED, f"authenticated as {identity!r}; the "
                          "session belongs to another client")

    @staticmethod
    def _run(fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except RefusedError as e:
            raise GateError(getattr(grpc.StatusCode, e.code.value), str(e)) from None

    # -- the methods ------------------------------------------------------------------------
    async def join(self, r: pb.JoinRequest, context: grpc.aio.ServicerContext,
                   identity: str | None, size: int = 0) -> bytes:
        if identity is not None and r.client_id != identity:
            raise GateError(grpc.StatusCode.PERMISSION_DENIED, f"authenticated as {identity!r}, "
                          f"cannot join as {show(r.client_id)}")
        res = self._run(lambda: self.c.join(
            r.client_id, r.protocol_version, r.shard_size, r.env_id,
            (r.space.kind, r.space.obs_dim, r.space.act_dim),
            r.requested_index if r.HasField("requested_index") else None,
            r.expert_return if r.HasField("expert_return") else None))
        s = self.c.settings
        return pb.JoinReply(accepted=True, session_id=res.session_id, current_round=res.next_round,
                            local_steps=s.local_steps, groups=list(self.c.names),
                            server_protocol_version=r.protocol_version,
                            chunk_size=s.chunk_size, heartbeat_interval_s=s.heartbeat_interval_s,
                            learner_config_json=self.learner_config_json, seed=s.seed,
                            client_index=res.index, env_id=s.env,
                            aggregate=s.aggregate.value,
                            compression_json=self.compression_json,
                            privacy_json=self.privacy_json,
                            clip_norm=s.robust.clip_norm).SerializeToString()

    async def wait_round(self, r: pb.WaitRoundRequest, context: grpc.aio.ServicerContext,
                         identity: str | None, size: int = 0) -> bytes | None:
        self._owner_check(identity, r.session_id)
        end = self.loop.time() + max(0.0, min(r.wait_timeout_ms / 1000.0, MAX_WAIT_S))
        while True:
            changed = self.changes.event  # taken before looking, so no change is missed
            v = self._run(lambda: self.c.round_view(r.session_id, r.round, r.chunk_index))
            left = end - self.loop.time()
            if v.ready or v.reason != NOT_OPEN or left <= 0:
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(changed.wait(), left)
        reply = pb.RoundChunk(ready=v.ready, round=v.round, local_steps=self.c.settings.local_steps,
                              finished=v.finished, groups=list(self.c.names),
                              reason=v.reason, selected=v.selected, evaluate=v.evaluate,
                              secagg_context=v.secagg_context)
        if v.chunk is None:
            return reply.SerializeToString()
        # A model chunk: at most payload_sends replies carrying one are built and in the sending
        # at once. The reply is built inside the slot, not before it: a thousand long polls woken
        # by a round's opening would otherwise each hold a copy of the chunk while they queue.
        async with self.sends:
            data = reply.SerializeToString() + self._chunk_field(v.chunk)
            await context.write(data)
        if not v.finished:
            self.c.sent(v.round, len(data) + GRPC_PREFIX)
        return None

    def _chunk_field(self, chunk: pb.PayloadChunk) -> bytes:
        """``RoundChunk(chunk=chunk)`` serialized, made once per chunk of a round's payload.

        Serialized protobuf messages concatenate into their merge, so the reply is its other
        fields' bytes followed by these: every client fetching the same chunk costs no copy of
        the model into a message and none out of it.
        """
        key = id(chunk)
        hit = self._chunks.get(key)
        if hit is not None and hit[0] is chunk:
            return hit[1]
        if len(self._chunks) >= CHUNK_CACHE:  # the chunks of past rounds and states
            self._chunks.clear()
        data = pb.RoundChunk(chunk=chunk).SerializeToString()
        self._chunks[key] = (chunk, data)
        return data

    async def push_update(self, r: pb.UpdateChunk, context: grpc.aio.ServicerContext,
                          identity: str | None, size: int) -> bytes:
        self._owner_check(identity, r.session_id)
        metrics = dict(r.metrics)
        # On the folding thread: the digest, decoding and checks of an update release the GIL
        # for most of their time (hashlib, numpy, torch), so the loop serves other calls meanwhile.
        res = await self.loop.run_in_executor(self.folder, lambda: self._run(
            lambda: self.c.push(r.session_id, r.round, r.nonce, r.chunk, metrics,
                                r.num_local_steps, wire_bytes=size + GRPC_PREFIX)))
        return pb.PushReply(accepted=True, next_chunk_index=res.next_chunk_index,
                            complete=res.complete, duplicate=res.duplicate).SerializeToString()

    async def secagg(self, r: pb.SecAggRequest, context: grpc.aio.ServicerContext,
                     identity: str | None, size: int = 0) -> bytes:
        """One secure-aggregation step: recorded at once (a repeat is a duplicate), then held
        like a long poll until what the next step needs is there."""
        self._owner_check(identity, r.session_id)
        end = self.loop.time() + max(0.0, min(r.wait_timeout_ms / 1000.0, MAX_WAIT_S))
        while True:
            changed = self.changes.event  # taken before looking, so no change is missed
            v: pb.SecAggReply = self._run(lambda: self.c.secagg_step(r.session_id, r.round, r))
            left = end - self.loop.time()
            if v.ready or v.abandoned or left <= 0:
                return v.SerializeToString()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(changed.wait(), left)

    async def heartbeat(self, r: pb.HeartbeatRequest, context: grpc.aio.ServicerContext,
                        identity: str | None, size: int = 0) -> bytes:
        self._owner_check(identity, r.session_id)
        current, finished = self._run(lambda: self.c.heartbeat(
            r.session_id, r.round, r.eval_round, dict(r.metrics), r.local_step, r.local_steps))
        return pb.HeartbeatReply(ok=True, current_round=current, finished=finished).SerializeToString()

    async def leave(self, r: pb.LeaveRequest, context: grpc.aio.ServicerContext,
                    identity: str | None, size: int = 0) -> bytes:
        self._owner_check(identity, r.session_id)
        self._run(lambda: self.c.leave(r.session_id))
        return pb.LeaveReply(ok=True).SerializeToString()


class ServerHandle:
    """A started server whose event loop runs on a thread of its own; :meth:`stop` ends both."""

    def __init__(self, coordinator: Coordinator, learner_config_json: str, host: str, port: int,
                 security: ServerSecurity, limits: Limits) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="grpc-aio", daemon=True)
        self._thread.start()
        self._stopped = threading.Event()
        try:
            self.port = asyncio.run_coroutine_threadsafe(
                self._start(coordinator, learner_config_json, host, port, security, limits),
                self.loop).result(30)
        except BaseException:
            self.loop.call_soon_threadsafe(self.loop.stop)
            raise

    async def _start(self, coordinator: Coordinator, learner_config_json: str, host: str, port: int,
                     security: ServerSecurity, limits: Limits) -> int:
        opts = [*channel_options(), ("grpc.max_concurrent_streams", limits.streams_per_connection),
                ("grpc.http2.bdp_probe", 0)]
        self.server = grpc.aio.server(options=opts)
        auth = Authenticator(security)
        self.service = FederationService(coordinator, learner_config_json,
                                         auth if auth.enabled else None, limits)
        self.server.add_generic_rpc_handlers([self.service.handler])
        self.health = grpc_health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        creds = security.server_credentials()
        address = f"{host}:{port}"
        try:
            bound = (self.server.add_insecure_port(address) if creds is None
                     else self.server.add_secure_port(address, creds))
        except RuntimeError:
            bound = 0
        if bound == 0:
            raise OSError(f"cannot listen on {host}:{port}")
        await self.server.start()
        for name in (SERVICE_NAME, ""):
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        return bound

    def stop(self, grace: float | None = None) -> threading.Event:
        """Stop serving (open calls get ``grace`` seconds); the returned event is set when done."""
        if self._stopped.is_set() or not self.loop.is_running():
            self._stopped.set()
            return self._stopped

        async def _stop() -> None:
            try:
                await self.server.stop(grace)
            finally:
                await self.service.aclose()
                self.loop.stop()
                self._stopped.set()

        asyncio.run_coroutine_threadsafe(_stop(), self.loop)
        return self._stopped


def start_server(coordinator: Coordinator, learner_config_json: str, host: str, port: int,
                 limits: Limits | None = None,
                 security: ServerSecurity | None = None) -> tuple[ServerHandle, int]:
    """A started server with the Federation and health services; returns it and its port.

    ``security`` None is plaintext without authentication (in-process tests); ``fml-server``
    always passes one (:func:`fmlirl.server.auth.resolve_security`). The health service answers
    without a client identity (but behind the same TLS). ``limits`` default to the
    coordinator's settings."""
    handle = ServerHandle(coordinator, learner_config_json, host, port,
                          security or ServerSecurity(insecure=True),
                          limits or Limits.of(coordinator.settings))
    return handle, handle.port
