"""One open round: what the coordinator replies, why it refuses, and validated folding-in.

Refusals carry a :class:`Code`, the name of the gRPC status the servicer answers with.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from google.protobuf.message import DecodeError

from fmlirl.common.aggregation import GroupAggregator, Groups
from fmlirl.common.compression import (
    CodecError,
    CompressionConfig,
    decode_group,
    groups_wire_spec,
)
from fmlirl.common.secagg import MASKED
from fmlirl.common.wire import (
    GroupsSpec,
    Reassembler,
    WireError,
    WireLimits,
    decode_groups,
    field_sizes,
    show,
)
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.refusals import Code, RefusedError
from fmlirl.server.secround import SecureRound

MAX_METRICS = 128
"""Metrics one update or heartbeat may carry."""
MAX_METRIC_KEY = 128
"""Characters of one metric's name."""


def check_metrics(metrics: Mapping[str, float]) -> None:
    """Metrics are few, short-named and finite (they go into metrics.jsonl, which must stay strict
    JSON); anything else is refused with INVALID_ARGUMENT."""
    if len(metrics) > MAX_METRICS:
        raise RefusedError(Code.INVALID_ARGUMENT, f"{len(metrics)} metrics, limit {MAX_METRICS}")
    for k, v in metrics.items():
        if not k or len(k) > MAX_METRIC_KEY:
            raise RefusedError(Code.INVALID_ARGUMENT, f"metric name of {len(k)} characters "
                               f"(1..{MAX_METRIC_KEY})")
        if not math.isfinite(v):
            raise RefusedError(Code.INVALID_ARGUMENT, f"metric {show(k)} is {v}")


@dataclass(frozen=True)
class RoundView:
    """One WaitRound answer: ``chunk`` is None when not ready."""

    ready: bool
    round: int
    finished: bool = False
    selected: bool = False
    evaluate: bool = False
    chunk: pb.PayloadChunk | None = None
    reason: str = ""
    secagg_context: bytes = b""


@dataclass(frozen=True)
class PushResult:
    next_chunk_index: int
    complete: bool
    duplicate: bool = False


@dataclass(frozen=True)
class Update:
    """One client's complete update, decoded and checked (:meth:`OpenRound.validate`)."""

    groups: Groups
    metrics: dict[str, float]
    group_bytes: dict[str, int]
    """Serialized bytes of each group as received."""
    tensor_names: dict[str, list[str]]
    """Each group's tensor names in the order received."""


@dataclass
class OpenRound:
    """The state of the open round: its selection, payload and the running aggregates.

    ``sums`` holds one :class:`GroupAggregator` per group: the streaming weighted mean by
    default, or a buffer of the round's validated updates for a robust rule, combined when the
    round closes.
    """

    number: int
    selected: list[int]
    weights: dict[int, float]
    chunks: list[pb.PayloadChunk]
    group_bytes: dict[str, int]
    opened: float
    deadline: float
    model: Groups = field(default_factory=dict)
    """The global model the round opened with (empty in the first round): what compressed
    updates are deltas from."""
    sums: dict[str, GroupAggregator] = field(default_factory=dict)
    arrived: dict[int, dict[str, float]] = field(default_factory=dict)
    bytes_in: dict[str, int] = field(default_factory=dict)
    fetches: int = 0
    wire_in: int = 0
    """Bytes of the request messages that carried the counted updates (gRPC's 5-byte prefix
    included)."""
    wire_out: int = 0
    """Bytes of the reply messages that carried this round's model to the clients."""
    wire_pending: dict[str, int] = field(default_factory=dict)
    """Request bytes of each upload not yet counted, by nonce (touched by pushes only, one at a
    time)."""
    uploads: dict[str, tuple[int, Reassembler]] = field(default_factory=dict)
    touched: dict[str, float] = field(default_factory=dict)
    """When each partial upload last received a chunk."""
    received: dict[str, list[str]] = field(default_factory=dict)
    metric_keys: set[str] = field(default_factory=set)
    ints: Groups = field(default_factory=dict)
    secure: SecureRound | None = None
    """Secure aggregation's state (``privacy.secure_aggregation``): updates arrive masked, and
    only their sum is ever decoded."""

    @staticmethod
    def validate(payload: bytes, metrics: Mapping[str, float], num_local_steps: int,
                 names: Sequence[str], local_steps: int, expected: GroupsSpec | None,
                 limits: WireLimits, compression: CompressionConfig | None = None,
                 reference: Groups | None = None) -> Update:
        """Decode and check one complete update against the run, touching no round state (so it
        may run outside the coordinator's lock); raises :class:`RefusedError` (INVALID_ARGUMENT)
        when it is not exactly the run's groups (names, shapes, dtypes), all finite.

        Under ``compression`` the update must be each group coded as
        :mod:`fmlirl.common.compression` says (its wire dtypes and shapes, checked before
        anything is allocated), decoded against ``reference`` (the round's global model; None
        or empty in the first round) and finite once decoded."""
        bad = Code.INVALID_ARGUMENT
        if num_local_steps != local_steps:
            raise RefusedError(bad, f"update after {num_local_steps} local steps; the run does "
                               f"{local_steps}")
        check_metrics(metrics)
        try:
            gset = pb.GroupSet.FromString(payload)
        except DecodeError as e:
            raise RefusedError(bad, f"update is not a GroupSet: {e}") from None
        got = [g.name for g in gset.groups]
        if sorted(got) != sorted(names):
            raise RefusedError(bad, f"update carries groups {got}; the run aggregates {list(names)}")
        try:
            if compression is not None and compression.active() and expected is not None:
                wire = decode_groups(gset.groups, limits, groups_wire_spec(expected, compression))
                groups = {g: decode_group(ts, compression.codec(g), expected[g],
                                          reference.get(g) if reference else None,
                                          f"group {show(g)}")
                          for g, ts in wire.items()}
            else:
                groups = decode_groups(gset.groups, limits, expected)
        except (WireError, CodecError) as e:
            raise RefusedError(bad, str(e)) from None
        try:  # each group's size as it arrived (what ByteSize gives, without re-encoding)
            sizes = field_sizes(payload, pb.GroupSet.GROUPS_FIELD_NUMBER)
        except WireError:
            sizes = []
        if len(sizes) != len(gset.groups):
            sizes = [gm.ByteSize() for gm in gset.groups]
        return Update(groups, {k: float(v) for k, v in metrics.items()},
                      {gm.name: n for gm, n in zip(gset.groups, sizes, strict=True)},
                      {gm.name: [t.name for t in gm.tensors] for gm in gset.groups})

    def fold(self, index: int, update: Update) -> Groups:
        """Add client ``index``'s validated update to the round; returns its groups.

        Raises :class:`RefusedError` (INVALID_ARGUMENT) and changes nothing when its integer
        tensors differ from those of the updates already folded. Under secure aggregation the
        update is each group's masked vector (``#masked``) and its integer tensors: the vectors,
        in the run's group order, go to the round's :class:`SecureRound` as one input.
        """
        groups = update.groups
        for g, ts in groups.items():
            for n, t in ts.items():
                ref = self.ints.get(g, {}).get(n)
                if (n != MASKED and not t.is_floating_point() and ref is not None
                        and not torch.equal(t, ref)):
                    raise RefusedError(Code.INVALID_ARGUMENT, f"group {g!r}, integer tensor {n!r} "
                                       "differs between clients")
        if self.secure is not None:
            self.secure.add_input(index + 1, np.concatenate(
                [groups[g][MASKED].numpy().view(np.uint64) for g in self.sums]))
        for g, ts in groups.items():
            self.ints.setdefault(g, {}).update(
                {n: t for n, t in ts.items() if n != MASKED and not t.is_floating_point()})
            if self.secure is None:
                self.sums[g].add(ts, self.weights[index])
        self.arrived[index] = dict(update.metrics)
        self.metric_keys.update(update.metrics)
        for g, size in update.group_bytes.items():
            self.bytes_in[g] = self.bytes_in.get(g, 0) + size
        self.received.update(update.tensor_names)
        return groups
