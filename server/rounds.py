"""One open round as plain data: who is selected, what arrived, the running aggregates, the
deadline; what the coordinator replies, why it refuses, and validated folding-in.

Nothing here imports protobuf or locks: an update arrives as the bytes of its payload, the
round's model leaves as :class:`~fmlirl.common.wire_chunks.Chunk` s, and the coordinator calls
every method under its lock (:meth:`OpenRound.validate` excepted, which touches no round state).
Refusals carry a :class:`Code`, the name of the gRPC status the servicer answers with.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from fmlirl.common.aggregation import GroupAggregator, Groups, RobustConfig, non_finite
from fmlirl.common.compression import CodecError, CompressionConfig, decode_group, groups_wire_spec
from fmlirl.common.secagg import MASKED, PrivacyConfig, Template, decode_mean, float_count, split
from fmlirl.common.wire_chunks import Chunk, cut_payload
from fmlirl.common.wire_limits import WireError, WireLimits, show
from fmlirl.common.wire_tensors import GroupsSpec, ParsedGroupSet, serialize_groups
from fmlirl.server.refusals import Code, RefusedError
from fmlirl.server.report import round_row
from fmlirl.server.secround import Phase, SecureRound
from fmlirl.server.uploads import Uploads

__all__ = ["MAX_METRICS", "MAX_METRIC_KEY", "Code", "OpenRound", "PushResult", "RefusedError",
           "RoundView", "Update", "check_metrics"]

MAX_METRICS = 128
"""Metrics one update or heartbeat may carry."""
MAX_METRIC_KEY = 128
"""Characters of one metric's name."""
METRIC_NAME = re.compile(r"[a-z][a-z0-9_]*(/[A-Za-z0-9_.\-]+)+")
"""A client metric's name: a namespace, ``/``, a name (more ``/`` parts allowed)."""
EVAL_PREFIXES = ("eval/", "final/")


def check_metrics(metrics: Mapping[str, float], training: bool = False) -> None:
    """Metrics are few, short-named, finite (they go into metrics.jsonl, which must stay strict
    JSON) and in a client's namespace, ``namespace/name`` (:data:`METRIC_NAME`): they land only
    in the client's own entry of a row, where the server's fields have no ``/`` (``client``);
    ``training`` (an update's): not ``eval/`` or ``final/``, which only a report of an
    evaluation carries. Anything else is refused with INVALID_ARGUMENT."""
    if len(metrics) > MAX_METRICS:
        raise RefusedError(Code.INVALID_ARGUMENT, f"{len(metrics)} metrics, limit {MAX_METRICS}")
    for k, v in metrics.items():
        if not k or len(k) > MAX_METRIC_KEY:
            raise RefusedError(Code.INVALID_ARGUMENT, f"metric name of {len(k)} characters "
                               f"(1..{MAX_METRIC_KEY})")
        if not METRIC_NAME.fullmatch(k) or (training and k.startswith(EVAL_PREFIXES)):
            raise RefusedError(Code.INVALID_ARGUMENT, f"metric {show(k)}: a client's metric is "
                               "named namespace/name (letters, digits, _ . - /; e.g. "
                               "irl/reward_loss), and an update's is not eval/ or final/")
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
    chunk: Chunk | None = None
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
    """The state of the open round: who is selected (with their aggregation weights), its
    payload (the global model, in chunks), its deadline, what arrived, and the running
    aggregates of the dual aggregation (eq. 13-15: the averaged Q-function and reward, and the
    policy re-synchronised with them).

    ``sums`` holds one :class:`GroupAggregator` per group: the streaming weighted mean by
    default, or a buffer of the round's validated updates for a robust rule, combined when the
    round closes (:meth:`result`).
    """

    number: int
    selected: list[int]
    weights: dict[int, float]
    chunks: list[Chunk]
    group_bytes: dict[str, int]
    opened: float
    deadline: float
    uploads: Uploads
    """The partial uploads being reassembled."""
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
    received: dict[str, list[str]] = field(default_factory=dict)
    metric_keys: set[str] = field(default_factory=set)
    ints: Groups = field(default_factory=dict)
    refused: str = ""
    """Why the round's aggregate was not taken (not finite), if it was not."""
    secure: SecureRound | None = None
    """Secure aggregation's state (``privacy.secure_aggregation``): updates arrive masked, and
    only their sum is ever decoded."""

    @staticmethod
    def select(active: Iterable[int], k: int, seed: int, number: int) -> list[int]:
        """Round ``number``'s clients: every active index, or ``k`` of them drawn without
        replacement from the run's ``seed`` and the round (``clients_per_round``), sorted."""
        active = sorted(active)
        if k and k < len(active):
            rng = np.random.default_rng([seed, number])
            active = sorted(int(i) for i in rng.choice(active, size=k, replace=False))
        return active

    @staticmethod
    def open(number: int, selected: list[int], weights: Sequence[float], model: Groups,
             names: Sequence[str], robust: RobustConfig, chunk_size: int, now: float,
             deadline_s: float, uploads: Uploads) -> OpenRound:
        """Round ``number`` on the global ``model``: its payload cut into chunks, one
        aggregator per group (its reference for clipping is ``model``), the deadline."""
        payload = serialize_groups(model)
        return OpenRound(number, selected, dict(zip(selected, weights, strict=True)),
                         cut_payload(payload, chunk_size), ParsedGroupSet(payload).group_bytes(),
                         now, now + deadline_s, uploads,
                         sums={g: GroupAggregator(g, robust, model.get(g)) for g in names},
                         model=model)

    def complete(self, now: float) -> tuple[bool, bool]:
        """(whether the round has every selected update or is past its deadline, whether secure
        aggregation's phase moved on): under secure aggregation, whether its protocol is done or
        abandoned, after moving it on."""
        if self.secure is not None:
            moved = self.secure.advance(now)
            return self.secure.finished, moved
        return len(self.arrived) == len(self.selected) or now >= self.deadline, False

    def check_push(self, index: int, round_: int) -> None:
        """Refuses (FAILED_PRECONDITION) an update of client ``index`` for round ``round_`` that
        this round does not take: another round's, a client not selected or already counted,
        and under secure aggregation one that cannot be unmasked."""
        if round_ != self.number:
            raise RefusedError(Code.FAILED_PRECONDITION, f"{'stale' if round_ < self.number else 'future'} "
                               f"round {round_}: the open round is {self.number}")
        if index not in self.selected:
            raise RefusedError(Code.FAILED_PRECONDITION, f"client {index} is not in round {round_}")
        if index in self.arrived:
            raise RefusedError(Code.FAILED_PRECONDITION, f"round {round_} already counted an update "
                               f"of client {index}")
        if self.secure is not None:
            self.secure.check_input(index + 1)

    def result(self, template: Template, privacy: PrivacyConfig
               ) -> tuple[Groups | None, dict[int, dict[str, float]]]:
        """The new global groups (None: the model stays) and the updates they count.

        The aggregate is computed here from the validated updates (robust rules buffer them;
        their reference for clipping is the global model the round opened with); under secure
        aggregation it is decoded from the unmasked sum, and a protocol abandoned (or still
        running: it is abandoned now) aggregates nothing."""
        sec = self.secure
        if sec is not None:
            if sec.phase is Phase.DONE and sec.total is not None:
                return self._finite(self._unmasked_mean(sec, sec.total, template, privacy)), \
                    self.arrived
            if not sec.finished:
                sec.phase, sec.reason = Phase.ABANDONED, "the round closed first"
            return None, {}
        if self.arrived and self.sums:
            return self._finite({g: agg.result() for g, agg in self.sums.items()}), self.arrived
        return None, self.arrived

    def _finite(self, new: Groups) -> Groups | None:
        """``new``, or None (the model stays; the row's ``aggregate_refused`` says why) when a
        coordinate is not finite: a mean of updates that are each finite can overflow."""
        bad = non_finite(new)
        if not bad:
            return new
        self.refused = (f"the aggregate of {', '.join(bad[:4])} is not finite (a sum of finite "
                        "updates overflowed): the global model stays")
        return None

    def _unmasked_mean(self, sec: SecureRound, total: np.ndarray, template: Template,
                       privacy: PrivacyConfig) -> Groups:
        """The groups' weighted mean from the unmasked sum of the survivors' inputs: what
        :func:`fmlirl.common.secagg.secure_mean` gives ``fml simulate`` for the same updates."""
        totals = split(total, {g: float_count(template, g) for g in self.sums})
        return decode_mean(totals, sec.total_weight(), template, self.ints, self.model or None,
                           privacy)

    def row(self, local_steps: int, arrived: Mapping[int, Mapping[str, float]],
            missing: Sequence[int], now: float, raw_bytes: Mapping[str, int]) -> dict[str, Any]:
        """The training part of the round's row (:func:`fmlirl.server.report.round_row`)."""
        row = round_row(self.number, local_steps, arrived, self.selected, missing, self.bytes_in,
                        {g: b * self.fetches for g, b in self.group_bytes.items()},
                        self.received, sorted(self.metric_keys), now - self.opened,
                        wire=(self.wire_in, self.wire_out, self.fetches, raw_bytes))
        if self.secure is not None:
            row["secagg"] = self.secure.summary()
        if self.refused:
            row["aggregate_refused"] = self.refused
        return row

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
        check_metrics(metrics, training=True)
        try:
            gset = ParsedGroupSet(payload)
        except WireError as e:
            raise RefusedError(bad, f"update is not a GroupSet: {e}") from None
        got = gset.names
        if sorted(got) != sorted(names):
            raise RefusedError(bad, f"update carries groups {got}; the run aggregates {list(names)}")
        try:
            if compression is not None and compression.active() and expected is not None:
                wire = gset.decode(limits, groups_wire_spec(expected, compression))
                groups = {g: decode_group(ts, compression.codec(g), expected[g],
                                          reference.get(g) if reference else None,
                                          f"group {show(g)}")
                          for g, ts in wire.items()}
            else:
                groups = gset.decode(limits, expected)
        except (WireError, CodecError) as e:
            raise RefusedError(bad, str(e)) from None
        # each group's size as it arrived (what ByteSize gives, without re-encoding)
        return Update(groups, {k: float(v) for k, v in metrics.items()}, gset.group_bytes(),
                      gset.tensor_names())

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
