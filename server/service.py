"""The thin gRPC layer: each RPC delegates to the :class:`Coordinator`, refusals become statuses."""

from __future__ import annotations

from collections.abc import Callable
from concurrent import futures
from typing import Any, NoReturn, TypeVar

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from fmlirl.common.grpc_options import channel_options
from fmlirl.common.logs import get_logger
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server.auth import Authenticator, AuthError, ServerSecurity
from fmlirl.server.coordinator import Coordinator, RefusedError

log = get_logger("fmlirl.server")
MAX_WAIT_S = 10.0
"""Longest a WaitRound call is held."""
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Federation"].full_name
R = TypeVar("R")


def _abort(context: grpc.ServicerContext, code: grpc.StatusCode, reason: str,
           identity: str | None = None) -> NoReturn:
    # Every refusal is logged with its peer: a malformed, replayed or unauthenticated call must
    # leave a trace.
    log.warning("refused", code=code.name, reason=reason, peer=context.peer(), identity=identity)
    context.abort(code, reason)
    raise AssertionError("unreachable")


class FederationServicer(pb_grpc.FederationServicer):
    """Federation service over a :class:`Coordinator`."""

    def __init__(self, coordinator: Coordinator, learner_config_json: str,
                 authenticator: Authenticator | None = None) -> None:
        self.c = coordinator
        self.learner_config_json = learner_config_json
        self.auth = authenticator

    def _call(self, context: grpc.ServicerContext, fn: Callable[[], R], session_id: str | None = None,
              client_id: str | None = None) -> R:
        """``fn()`` for an authenticated caller: every RPC names a session or (Join) a client id,
        and either must be the caller's own."""
        identity = None
        if self.auth is not None:
            try:
                identity = self.auth.identify(context)
            except AuthError as e:
                _abort(context, e.code, str(e))
        if identity is not None:
            if client_id is not None and client_id != identity:
                _abort(context, grpc.StatusCode.PERMISSION_DENIED, f"authenticated as "
                       f"{identity!r}, cannot join as {client_id[:40]!r}", identity)
            owner = self.c.session_owner(session_id) if session_id is not None else None
            if owner is not None and owner != identity:
                _abort(context, grpc.StatusCode.PERMISSION_DENIED, f"authenticated as "
                       f"{identity!r}; the session belongs to another client", identity)
        try:
            return fn()
        except RefusedError as e:
            _abort(context, getattr(grpc.StatusCode, e.code.value), str(e), identity)

    def Join(self, request: pb.JoinRequest, context: grpc.ServicerContext) -> pb.JoinReply:  # noqa: N802
        s = self.c.settings
        res = self._call(context, lambda: self.c.join(
            request.client_id, request.protocol_version, request.shard_size, request.env_id,
            (request.space.kind, request.space.obs_dim, request.space.act_dim),
            request.requested_index if request.HasField("requested_index") else None,
            request.expert_return if request.HasField("expert_return") else None),
            client_id=request.client_id)
        return pb.JoinReply(accepted=True, session_id=res.session_id, current_round=res.next_round,
                            local_steps=s.local_steps, groups=list(self.c.names),
                            server_protocol_version=request.protocol_version,
                            chunk_size=s.chunk_size, heartbeat_interval_s=s.heartbeat_interval_s,
                            learner_config_json=self.learner_config_json, seed=s.seed,
                            client_index=res.index, env_id=s.env, aggregate=s.aggregate.value)

    def WaitRound(self, request: pb.WaitRoundRequest,  # noqa: N802
                  context: grpc.ServicerContext) -> pb.RoundChunk:
        timeout = min(request.wait_timeout_ms / 1000.0, MAX_WAIT_S)
        v = self._call(context, lambda: self.c.wait_round(request.session_id, request.round,
                                                          request.chunk_index, timeout),
                       session_id=request.session_id)
        return pb.RoundChunk(ready=v.ready, round=v.round, local_steps=self.c.settings.local_steps,
                             finished=v.finished, groups=list(self.c.names), chunk=v.chunk,
                             reason=v.reason, selected=v.selected, evaluate=v.evaluate)

    def PushUpdate(self, request: pb.UpdateChunk, context: grpc.ServicerContext) -> pb.PushReply:  # noqa: N802
        r = self._call(context, lambda: self.c.push(request.session_id, request.round, request.nonce,
                                                    request.chunk, dict(request.metrics),
                                                    request.num_local_steps),
                       session_id=request.session_id)
        return pb.PushReply(accepted=True, next_chunk_index=r.next_chunk_index, complete=r.complete,
                            duplicate=r.duplicate)

    def Heartbeat(self, request: pb.HeartbeatRequest,  # noqa: N802
                  context: grpc.ServicerContext) -> pb.HeartbeatReply:
        current, finished = self._call(context, lambda: self.c.heartbeat(
            request.session_id, request.round, request.eval_round, dict(request.metrics)),
            session_id=request.session_id)
        return pb.HeartbeatReply(ok=True, current_round=current, finished=finished)

    def Leave(self, request: pb.LeaveRequest, context: grpc.ServicerContext) -> pb.LeaveReply:  # noqa: N802
        self._call(context, lambda: self.c.leave(request.session_id), session_id=request.session_id)
        return pb.LeaveReply(ok=True)


def start_server(coordinator: Coordinator, learner_config_json: str, host: str,
                 port: int, max_workers: int = 32,
                 security: ServerSecurity | None = None) -> tuple[grpc.Server, int, Any]:
    """A started gRPC server with the Federation and health services; returns it and its port.

    ``security`` None is plaintext without authentication (in-process tests); ``fml-server``
    always passes one (:func:`fmlirl.server.auth.resolve_security`). The health service answers
    without a client identity (but behind the same TLS)."""
    security = security or ServerSecurity(insecure=True)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers),
                         options=channel_options())
    auth = Authenticator(security)
    pb_grpc.add_FederationServicer_to_server(
        FederationServicer(coordinator, learner_config_json, auth if auth.enabled else None), server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    creds = security.server_credentials()
    address = f"{host}:{port}"
    bound = (server.add_insecure_port(address) if creds is None
             else server.add_secure_port(address, creds))
    if bound == 0:
        raise OSError(f"cannot listen on {host}:{port}")
    server.start()
    for name in (SERVICE_NAME, ""):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return server, bound, health_servicer
