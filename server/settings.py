"""Settings of ``fml-server``: the run (as in ``fml simulate``), the network and the files."""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator

from fmlirl.common.secagg_maths import FixedPoint
from fmlirl.common.wire import DEFAULT_CHUNK_SIZE
from fmlirl.irl.config import RunSettings
from fmlirl.server.registry import DEFAULT_MAX_SHARD_SIZE


class ServerSettings(RunSettings):
    """A networked run of Algorithm 1; the run and learner fields mean what they mean in
    ``fml simulate`` (the same :class:`~fmlirl.irl.config.RunSettings`, presets included)."""

    host: str = Field("127.0.0.1", description="address to listen on")
    port: int = Field(0, ge=0, le=65535, description="port; 0 = the OS picks (written to RUN_DIR/port)")
    min_clients: int = Field(1, ge=1, description="joined clients needed before a round opens")
    clients_per_round: int = Field(0, ge=0, description="clients sampled per round; 0 = all joined")
    round_deadline_s: float = Field(600.0, gt=0, description="a round closes this long after it "
                                    "opened, with the updates that arrived")
    final_grace_s: float = Field(30.0, ge=0, description="how long to wait after the last round "
                                 "for the clients' final evaluations")
    liveness_timeout_s: float = Field(300.0, gt=0, description="a client silent this long is not "
                                      "selected for new rounds")
    heartbeat_interval_s: float = Field(10.0, gt=0, description="heartbeat interval asked of clients")
    chunk_size: int = Field(DEFAULT_CHUNK_SIZE, ge=1024, le=4 * DEFAULT_CHUNK_SIZE,
                            description="bytes per payload chunk")
    run_dir: str = Field("runs/server", description="checkpoints, metrics.jsonl, summary.json")
    threads: int = Field(1, ge=1, description="torch intra-op threads")
    max_calls_per_peer: int = Field(16, ge=2, le=4096, description="calls one client (or, without "
                                    "authentication, one address) may have open at once; more are "
                                    "refused with RESOURCE_EXHAUSTED")
    max_streams_per_connection: int = Field(32, ge=2, le=4096, description="HTTP/2 streams one "
                                            "connection may open at once (SETTINGS_MAX_CONCURRENT_STREAMS)")
    first_message_timeout_s: float = Field(10.0, gt=0, le=600, description="a call that sends no "
                                           "request message within this is ended (DEADLINE_EXCEEDED)")
    max_uploads_in_flight: int = Field(64, ge=1, le=100_000, description="partial uploads buffered "
                                       "at once (each at most one update); another is told to retry")
    upload_idle_s: float = Field(30.0, gt=0, description="a partial upload without a chunk for this "
                                 "long may be dropped to make room for another")
    upload_slots: int = Field(16, ge=1, le=4096, description="upload calls read and folded at "
                              "once, one per client (the others wait, unread, in the transport)")
    max_payload_sends: int = Field(16, ge=1, le=4096, description="replies carrying a chunk of the "
                                   "global model being sent at once (the rest wait their turn)")
    log_level: str = Field("info", description="structlog level")
    metrics_port: int = Field(-1, ge=-1, le=65535, description="port of the operators' view "
                              "(Prometheus /metrics, /status.json, a status page at /); -1 = off, "
                              "0 = the OS picks (written to RUN_DIR/metrics_port)")
    metrics_host: str = Field("127.0.0.1", description="address of the operators' view; loopback "
                              "unless set (it has no authentication)")
    tensorboard_dir: str = Field("", description="also write each round's row as TensorBoard "
                                 "scalars here (the tensorboard extra); default: off")
    max_shard_size: int = Field(DEFAULT_MAX_SHARD_SIZE, ge=1, le=1 << 53, description="the most "
                                "demonstrations a client may declare at join (its weight under "
                                "weighting=demos); a larger count is refused at join")
    secagg_timeout_s: float = Field(60.0, gt=0, description="secure aggregation: how long the "
                                    "key, share and reveal steps each wait for the clients still "
                                    "in the round (the masked updates wait until the round's "
                                    "deadline)")

    @model_validator(mode="after")
    def _secure_aggregation_needs_two(self) -> ServerSettings:
        if self.privacy.secure_aggregation and (
                self.min_clients < 2 or self.clients_per_round == 1):
            raise ValueError("privacy.secure_aggregation sums the updates of at least 2 clients "
                             "(the sum of one is its update): set min_clients >= 2 (it is "
                             f"{self.min_clients}) and clients_per_round 0 or >= 2 (it is "
                             f"{self.clients_per_round})")
        return self

    @model_validator(mode="after")
    def _secure_aggregation_can_sum_min_clients(self) -> ServerSettings:
        p = self.privacy
        if p.secure_aggregation:
            cap = FixedPoint(p.secagg_clip, p.secagg_frac_bits).capacity()
            if cap < self.min_clients:
                raise ValueError(f"privacy.secagg_clip {p.secagg_clip:g} with secagg_frac_bits "
                                 f"{p.secagg_frac_bits} sums a total weight of at most {cap} "
                                 f"without overflow, fewer than min_clients ({self.min_clients})"
                                 ": lower either")
        return self

    @model_validator(mode="after")
    def _liveness_above_heartbeats(self) -> ServerSettings:
        # A waiting client calls every long poll, a training one every heartbeat interval: a
        # shorter liveness timeout would drop healthy clients from selection.
        need = max(CLIENT_LONG_POLL_S, self.heartbeat_interval_s)
        if self.liveness_timeout_s <= need:
            raise ValueError(f"liveness_timeout_s ({self.liveness_timeout_s:g}) must exceed the "
                             f"client's long poll ({CLIENT_LONG_POLL_S:g} s) and heartbeat_interval_s "
                             f"({self.heartbeat_interval_s:g})")
        return self

    insecure: bool = Field(False, description="plaintext gRPC (no TLS); only for loopback tests "
                           "and demos, logged as a warning")
    credentials_dir: str = Field("", description="the server directory made by `fml credentials "
                                 "init` (server.pem, server.key, ca.pem, clients.toml): TLS, mutual "
                                 "TLS and per-client tokens")
    tls_cert: str = Field("", description="server certificate chain, PEM (default: "
                          "CREDENTIALS_DIR/server.pem)")
    tls_key: str = Field("", description="server private key, PEM (default: CREDENTIALS_DIR/server.key)")
    tls_client_ca: str = Field("", description="CA of client certificates; set = mutual TLS, "
                               "clients without a certificate it signed are refused at the "
                               "handshake (default: CREDENTIALS_DIR/ca.pem)")
    clients_file: str = Field("", description="client registry (TOML): the ids admitted, their "
                              "token digests, revocations; re-read when it changes (default: "
                              "CREDENTIALS_DIR/clients.toml)")


CLIENT_LONG_POLL_S = 5.0
"""How long a waiting client's WaitRound is held (client/session.py asks for 5 s)."""


def run_identity(s: ServerSettings) -> dict[str, Any]:
    """What must not change when a run is resumed (the preset only matters through the values
    it gave, which are all here)."""
    identity = {"env": s.env, "rounds": s.rounds, "local_steps": s.local_steps,
                "aggregate": s.aggregate.value, "weighting": s.weighting.value,
                "robust": s.robust.model_dump_json(), "seed": s.seed,
                "learner": s.learner_json()}
    if s.compression.active():  # absent when off, so checkpoints from before it still resume
        identity["compression"] = s.compression.model_dump_json()
    if s.privacy.secure_aggregation:  # likewise
        identity["privacy"] = s.privacy.model_dump_json()
    return identity
