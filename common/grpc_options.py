"""gRPC channel and server options shared by both ends of the federation.

Kept apart from :mod:`fmlirl.common.wire` so that nothing on the learning side imports grpc; this
module itself only builds a list of ``(key, value)`` pairs and imports nothing from grpc either.
Pass the same list to ``grpc.server(..., options=...)`` and ``grpc.insecure_channel(...,
options=...)`` (or the secure variants): each side ignores the keys meant for the other.
"""

from __future__ import annotations

from fmlirl.common.wire import DEFAULT_CHUNK_SIZE

MESSAGE_OVERHEAD_BYTES = 1 << 16
"""Room for the fields around one chunk (ids, round, metrics) in a message."""

DEFAULT_MAX_MESSAGE_BYTES = 4 * DEFAULT_CHUNK_SIZE + MESSAGE_OVERHEAD_BYTES
"""Default send/receive limit: a chunk of up to 4 MiB plus its envelope."""

KEEPALIVE_TIME_MS = 30_000
"""Ping the peer after this long without traffic (Flower's heartbeat interval)."""
KEEPALIVE_TIMEOUT_MS = 10_000
"""Drop the connection when a ping is not answered within this long."""
MIN_PING_INTERVAL_MS = 5_000
"""The server accepts client pings this often (its default, 5 minutes, would GOAWAY our pings)."""
CLIENT_KEEPALIVE_TIME_MS = 10_000
"""Clients ping sooner: a client cut off while its long poll waits has nothing unacknowledged,
so only a ping tells it that the server dropped the connection (measured in netns: with 30 s it
came back 13-18 s after the network did)."""
CLIENT_KEEPALIVE_TIMEOUT_MS = 5_000
RECONNECT_BACKOFF_MS = (500, 5_000)
"""A client's channel re-dials after 0.5 s, backing off to at most 5 s (gRPC's default cap of
120 s would keep a client away long after a cut network is back)."""

_MAX_GRPC_INT = (1 << 31) - 1

GrpcOptions = list[tuple[str, int | str]]


def max_message_bytes_for(chunk_size: int) -> int:
    """A message limit that fits a chunk of ``chunk_size`` bytes with its envelope."""
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    return chunk_size + MESSAGE_OVERHEAD_BYTES


def channel_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> GrpcOptions:
    """Message-size limits and keepalive settings for a gRPC channel or server."""
    if not 0 < max_message_bytes <= _MAX_GRPC_INT:
        raise ValueError(f"max_message_bytes must be in 1..{_MAX_GRPC_INT}, got {max_message_bytes}")
    return [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        # Client and server: detect a dead peer while a long local round runs.
        ("grpc.keepalive_time_ms", KEEPALIVE_TIME_MS),
        ("grpc.keepalive_timeout_ms", KEEPALIVE_TIMEOUT_MS),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        # Server: tolerate the client's keepalive pings even between calls.
        ("grpc.http2.min_recv_ping_interval_without_data_ms", MIN_PING_INTERVAL_MS),
    ]


def client_channel_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> GrpcOptions:
    """:func:`channel_options` with the client's faster keepalive and bounded reconnect backoff."""
    opts = dict(channel_options(max_message_bytes))
    opts.update({"grpc.keepalive_time_ms": CLIENT_KEEPALIVE_TIME_MS,
                 "grpc.keepalive_timeout_ms": CLIENT_KEEPALIVE_TIMEOUT_MS,
                 "grpc.initial_reconnect_backoff_ms": RECONNECT_BACKOFF_MS[0],
                 "grpc.min_reconnect_backoff_ms": RECONNECT_BACKOFF_MS[0],
                 "grpc.max_reconnect_backoff_ms": RECONNECT_BACKOFF_MS[1]})
    return list(opts.items())
