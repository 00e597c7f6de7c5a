"""The gRPC layer, on grpc's asyncio server: admission, decoding and refusals, and the conversion
of protobuf messages to the plain fields the :class:`Coordinator` takes; the rounds are the
coordinator's.

Every call passes one gate (:mod:`fmlirl.server.gate`: who, how many, the request within its
time, decoded here), then **the coordinator**, which validates the fields and refuses with its
own codes. Protobuf stops at this module: a pushed chunk is handed in as its fields
(:class:`~fmlirl.common.wire.Chunk`), a secure-aggregation step as a
:class:`~fmlirl.server.secround.StepRequest`, and the replies are built here from the
coordinator's plain answers.

No call holds a thread while it waits: a long poll awaits a round's opening or closing
(:attr:`Coordinator.listeners`), and at most ``max_payload_sends`` replies carrying a chunk of
the global model are being sent at once (so N clients fetching a round cost the server one
model, not N; the chunk is serialized once). Every call runs on the one event loop except the
uploads, which one folding thread takes in turn: the digest, decoding and checks of a
Hopper-sized update (about a millisecond, most of it in hashlib, numpy and torch with the GIL
released) run there outside the coordinator's lock, so heartbeats and long polls are answered
meanwhile (docs/load.md has what it changed).

The handlers are registered raw (bytes in, bytes out) for the service in ``federation.proto``;
the generated client stubs call them unchanged.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grpc
from google.protobuf.message import DecodeError, Message
from grpc_health.v1 import health as grpc_health
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fmlirl.common.credentials import CredentialsError, verify_site_signature
from fmlirl.common.grpc_options import channel_options
from fmlirl.common.secagg import Advert
from fmlirl.common.wire import Chunk, chunk_message, show
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server import gate
from fmlirl.server.auth import Authenticator, AuthError, ServerSecurity
from fmlirl.server.coordinator import NOT_OPEN, Coordinator, RefusedError
from fmlirl.server.gate import (
    MAX_DETAIL,
    GateError,
    Limits,
    PeerCalls,
    PenaltyBox,
    RefusalLog,
    Tally,
    bounded,
    source_of,
)
from fmlirl.server.secround import Step, StepReply, StepRequest

__all__ = ["CHUNK_CACHE", "GRPC_PREFIX", "MAX_DETAIL", "MAX_WAIT_S", "SERVICE_NAME", "Changes",
           "FederationService", "GateError", "Limits", "PeerCalls", "PenaltyBox", "RefusalLog",
           "ServerHandle", "Tally", "bounded", "secagg_reply", "source_of", "start_server",
           "step_request"]

MAX_WAIT_S = 10.0
"""Longest a WaitRound call is held."""
CHUNK_CACHE = 64
"""Serialized model chunks kept for WaitRound replies (of the current round's payload and final
state; at the default chunk size at most 64 MiB, cleared when full)."""
GRPC_PREFIX = 5
"""Bytes gRPC puts before every message (a compressed flag and the length), counted on the wire."""
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Federation"].full_name


def step_request(r: pb.SecAggRequest) -> StepRequest:
    """A ``SecAggRequest``'s fields, plain (lists kept as sent: duplicates are the round's to
    refuse)."""
    k = r.keys
    return StepRequest(
        step=int(r.step), keys=Advert(k.index, bytes(k.c_public), bytes(k.s_public), k.client_id,
                                      bytes(k.certificate), bytes(k.signature)),
        ciphertexts=[(c.peer, bytes(c.data)) for c in r.ciphertexts],
        tags=[(t.holder, t.kind, bytes(t.digest)) for t in r.tags], poll=r.poll,
        b_shares=[(v.owner, bytes(v.value)) for v in r.b_shares],
        s_shares=[(v.owner, bytes(v.value)) for v in r.s_shares])


def secagg_reply(a: StepReply) -> pb.SecAggReply:
    """The ``SecAggReply`` of a step's answer."""
    return pb.SecAggReply(
        ready=a.ready, abandoned=a.abandoned, reason=a.reason, threshold=a.threshold,
        weight=a.weight,
        neighbours=[pb.SecAggKeys(index=n.index, c_public=n.c_public, s_public=n.s_public,
                                  client_id=n.client_id, certificate=n.certificate,
                                  signature=n.signature) for n in a.neighbours],
        ciphertexts=[pb.SecAggCiphertext(peer=i, data=d) for i, d in a.ciphertexts],
        survivors=list(a.survivors))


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
        self._chunks: dict[int, tuple[Chunk, bytes]] = {}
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
            await asyncio.sleep(gate.REFUSAL_WINDOW_S)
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
                    held = min(left, gate.JUNK_HOLD_S)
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

    def _check_advert(self, session_id: str, round_: int, keys: Advert) -> None:
        """Refuse (INVALID_ARGUMENT) a site's advert that the other sites would refuse, so one
        site cannot make them leave the round: signed, it must verify under a certificate of
        the session's client (issued by the client CA, under mutual TLS); under mutual TLS it
        must be signed. An advert for a round that is not open is the coordinator's to answer."""
        ca = self.auth.security.client_ca if self.auth is not None else None
        with self.c.cond:
            rnd, owner = self.c.round, self.c.session_owner(session_id)
            sec = rnd.secure if rnd is not None and rnd.number == round_ else None
            context = sec.context if sec is not None else None
        if context is None or owner is None or (ca is None and not (keys.signature or
                                                                    keys.certificate)):
            return
        if keys.client_id != owner:
            raise GateError(grpc.StatusCode.INVALID_ARGUMENT, f"an advert for site "
                            f"{show(keys.client_id)} from client {owner!r}")
        try:
            verify_site_signature(keys.certificate, keys.signature, keys.message(context), owner,
                                  ca)
        except CredentialsError as e:
            raise GateError(grpc.StatusCode.INVALID_ARGUMENT, f"secure aggregation: {e}") from None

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
        index = r.requested_index if r.HasField("requested_index") else None
        registered = self.auth.registered_index(identity) if self.auth and identity else None
        if registered is not None and index not in (None, registered):
            raise GateError(grpc.StatusCode.PERMISSION_DENIED, f"{identity!r} has index "
                            f"{registered} in the client registry, cannot join as {index}")
        res = self._run(lambda: self.c.join(
            r.client_id, r.protocol_version, r.shard_size, r.env_id,
            (r.space.kind, r.space.obs_dim, r.space.act_dim),
            registered if registered is not None else index,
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

    def _chunk_field(self, chunk: Chunk) -> bytes:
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
        data = pb.RoundChunk(chunk=chunk_message(chunk)).SerializeToString()
        self._chunks[key] = (chunk, data)
        return data

    async def push_update(self, r: pb.UpdateChunk, context: grpc.aio.ServicerContext,
                          identity: str | None, size: int) -> bytes:
        self._owner_check(identity, r.session_id)
        metrics = dict(r.metrics)
        # On the folding thread: the digest, decoding and checks of an update release the GIL
        # for most of their time (hashlib, numpy, torch), so the loop serves other calls meanwhile.
        res = await self.loop.run_in_executor(self.folder, lambda: self._run(
            lambda: self.c.push(r.session_id, r.round, r.nonce, Chunk.of(r.chunk), metrics,
                                r.num_local_steps, wire_bytes=size + GRPC_PREFIX)))
        return pb.PushReply(accepted=True, next_chunk_index=res.next_chunk_index,
                            complete=res.complete, duplicate=res.duplicate).SerializeToString()

    async def secagg(self, r: pb.SecAggRequest, context: grpc.aio.ServicerContext,
                     identity: str | None, size: int = 0) -> bytes:
        """One secure-aggregation step: recorded at once (a repeat is a duplicate), then held
        like a long poll until what the next step needs is there."""
        self._owner_check(identity, r.session_id)
        step = step_request(r)
        if step.step == Step.ADVERTISE:
            self._check_advert(r.session_id, r.round, step.keys)
        end = self.loop.time() + max(0.0, min(r.wait_timeout_ms / 1000.0, MAX_WAIT_S))
        while True:
            changed = self.changes.event  # taken before looking, so no change is missed
            v: StepReply = self._run(lambda: self.c.secagg_step(r.session_id, r.round, step))
            left = end - self.loop.time()
            if v.ready or v.abandoned or left <= 0:
                return secagg_reply(v).SerializeToString()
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
