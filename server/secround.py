"""Secure aggregation of one networked round (``privacy.secure_aggregation``): the steps of
:mod:`fmlirl.common.secagg`'s protocol as the coordinator runs them, with their deadlines.

The steps of a round, each closed when every client still in it has done its part or when its
time is up (those who missed it are out of the rest of the round):

1. ``ADVERTISE`` (from the round's opening, ``secagg_timeout_s``): the selected clients'
   public keys; closing draws the neighbour graph and the Shamir threshold;
2. ``SHARE`` (``secagg_timeout_s``): every advertiser's encrypted shares;
3. ``INPUT`` (until the round's deadline): the sharers' masked updates (through PushUpdate);
4. ``REVEAL`` (``secagg_timeout_s``): every survivor's shares of the others' secrets;

then the sum of the survivors' inputs is unmasked (``DONE``). A round that cannot go on (fewer
than two clients, or than the threshold, left at a step; shares that do not reconstruct) is
``ABANDONED``: the coordinator closes it without changing the global model.

Everything here runs under the coordinator's lock; nothing talks to the network, and nothing
imports protobuf: a client's step arrives as a :class:`StepRequest` and is answered with a
:class:`StepReply` (the fields of ``fmlirl.v1.SecAggRequest`` / ``SecAggReply``, which the
servicer converts).
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from fmlirl.common.logs import get_logger
from fmlirl.common.secagg import (
    Advert,
    PrivacyConfig,
    Reveal,
    SecAggServer,
    Shares,
    check_weights,
    threshold_of,
)
from fmlirl.common.secagg_maths import SHARE_BYTES, FixedPoint, SecAggError
from fmlirl.server.refusals import Code, RefusedError

log = get_logger("fmlirl.server")
MIN_SURVIVORS = 2
"""Fewer inputs than this are not aggregated: the "sum" of one client is its update."""


def _same(me: int, what: str, same: bool) -> None:
    """A step sent again must be the same message (a retry); another is refused."""
    if not same:
        raise RefusedError(Code.FAILED_PRECONDITION, f"client {me - 1} sent other {what} for "
                           "this round already")


NO_KEYS = Advert(0, b"", b"")
"""The keys of a request that carries none (protobuf's defaults)."""


class Step(IntEnum):
    """A client's step, numbered as ``fmlirl.v1.SecAggStep``."""

    UNSPECIFIED = 0
    ADVERTISE = 1
    SHARE = 2
    REVEAL = 3


@dataclass(frozen=True)
class StepRequest:
    """One secure-aggregation step of a client (the fields of ``fmlirl.v1.SecAggRequest``; a
    field the request lacks has its protobuf default)."""

    step: int
    """A :class:`Step` (any other number is refused)."""
    keys: Advert = NO_KEYS
    """ADVERTISE: its id and public keys."""
    ciphertexts: Sequence[tuple[int, bytes]] = ()
    """SHARE: (holder, its encrypted shares), as sent (a holder named twice is refused)."""
    tags: Sequence[tuple[int, str, bytes]] = ()
    """SHARE: (holder, kind, digest) of every share."""
    poll: bool = False
    """REVEAL: ask for the survivors only."""
    b_shares: Sequence[tuple[int, bytes]] = ()
    """REVEAL: (owner, share) of the survivors' self-mask seeds."""
    s_shares: Sequence[tuple[int, bytes]] = ()
    """REVEAL: (owner, share) of the dropped clients' mask keys."""


@dataclass(frozen=True)
class StepReply:
    """The answer to a step (the fields of ``fmlirl.v1.SecAggReply``)."""

    ready: bool = False
    """False: ask again with the same request."""
    abandoned: bool = False
    """Skip the rest of this round."""
    reason: str = ""
    neighbours: Sequence[Advert] = ()
    """ADVERTISE: the neighbours' keys."""
    threshold: int = 0
    weight: int = 0
    ciphertexts: Sequence[tuple[int, bytes]] = ()
    """SHARE: (owner, data) of the shares encrypted to this client."""
    survivors: Sequence[int] = ()


class Phase(IntEnum):
    ADVERTISE = 1
    SHARE = 2
    INPUT = 3
    REVEAL = 4
    DONE = 5
    ABANDONED = 6


@dataclass
class SecureRound:
    """The secure-aggregation state of one open round. Client ``i`` of the run is id ``i + 1``
    in the protocol (0 is the point Shamir's secret sits at)."""

    context: bytes
    config: PrivacyConfig
    selected: list[int]
    """Protocol ids of the round's selected clients."""
    weights: dict[int, int]
    """Protocol id -> integer weight."""
    timeout_s: float
    input_deadline: float
    started: float
    phase: Phase = Phase.ADVERTISE
    reason: str = ""
    """Why the round was abandoned."""
    server: SecAggServer = field(init=False)
    total: np.ndarray | None = None
    """The unmasked sum of the survivors' inputs, once DONE."""
    survivors: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        k = self.config.secagg_neighbours or None
        self.server = SecAggServer(self.context, 0, k)

    @staticmethod
    def open(epoch: str, number: int, selected: Sequence[int], weights: Sequence[float],
             config: PrivacyConfig, timeout_s: float, input_deadline: float,
             now: float) -> SecureRound:
        """Round ``number``'s protocol for the clients ``selected`` (run indices) with their
        aggregation ``weights``, under a context no other round or run shares (``epoch`` is the
        server process's); abandoned at once when the weights cannot be summed exactly."""
        # A context no other round or run shares: every agreement, share and tag is bound to it.
        context = hashlib.sha256(f"fmlirl-secagg|{epoch}|round={number}|".encode()
                                 + secrets.token_bytes(16)).digest()
        ids = [i + 1 for i in selected]
        sec = SecureRound(context, config, ids, {}, timeout_s, input_deadline, now)
        try:
            ws = check_weights(weights, FixedPoint(config.secagg_clip, config.secagg_frac_bits))
        except SecAggError as e:
            sec.phase, sec.reason = Phase.ABANDONED, str(e)
            log.error("secure aggregation cannot sum this round", round=number, reason=str(e))
            return sec
        sec.weights = dict(zip(ids, ws, strict=True))
        return sec

    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.ABANDONED)

    @property
    def threshold(self) -> int:
        return self.server.threshold

    def summary(self) -> dict[str, object]:
        """What the round's row records (ids as client indices)."""
        out: dict[str, object] = {
            "advertised": [i - 1 for i in sorted(self.server.adverts)],
            "shared": [i - 1 for i in sorted(self.server.shares)],
            "survivors": [i - 1 for i in self.survivors],
            "revealed": [i - 1 for i in sorted(self.server.reveals)],
            "threshold": self.threshold, "neighbours": self.config.secagg_neighbours}
        if self.phase is Phase.ABANDONED:
            out["abandoned"] = self.reason
        return out

    # -- the steps' deadlines and completions ------------------------------------------------
    def advance(self, now: float) -> bool:
        """Close every step that is complete or past its time; True when the phase changed."""
        before = self.phase
        while not self.finished:
            s = self.server
            timed_out = now >= self.started + self.timeout_s
            if self.phase is Phase.ADVERTISE:
                if len(s.adverts) < len(self.selected) and not timed_out:
                    break
                if len(s.adverts) < MIN_SURVIVORS:
                    self._abandon(f"{len(s.adverts)} of {len(self.selected)} selected clients "
                                  f"advertised keys within {self.timeout_s:g} s")
                    break
                s.neighbours()
                s.threshold = threshold_of(self.config, len(s.adverts))
                self._enter(Phase.SHARE, now)
            elif self.phase is Phase.SHARE:
                if len(s.shares) < len(s.adverts) and not timed_out:
                    break
                if len(s.shares) < max(MIN_SURVIVORS, self.threshold):
                    self._abandon(f"{len(s.shares)} of {len(s.adverts)} clients sent their "
                                  f"shares (threshold {self.threshold})")
                    break
                self._enter(Phase.INPUT, now)
            elif self.phase is Phase.INPUT:
                if len(s.inputs) < len(s.shares) and now < self.input_deadline:
                    break
                if len(s.inputs) < max(MIN_SURVIVORS, self.threshold):
                    self._abandon(f"{len(s.inputs)} of {len(s.shares)} clients sent a masked "
                                  f"update by the round's deadline (threshold {self.threshold})")
                    break
                self.survivors = sorted(s.inputs)
                self._enter(Phase.REVEAL, now)
            elif self.phase is Phase.REVEAL:
                if len(s.reveals) < len(self.survivors) and not timed_out:
                    break
                try:
                    self.total = s.result()
                except SecAggError as e:
                    self._abandon(f"unmasking failed: {e}")
                    break
                self.phase = Phase.DONE
        return self.phase != before

    def _enter(self, phase: Phase, now: float) -> None:
        self.phase, self.started = phase, now

    def _abandon(self, reason: str) -> None:
        self.phase, self.reason = Phase.ABANDONED, reason
        log.warning("secure aggregation abandoned", reason=reason)

    def total_weight(self) -> int:
        return sum(self.weights[i] for i in self.survivors)

    # -- the clients' steps ----------------------------------------------------------------
    def _out(self, reason: str) -> StepReply:
        return StepReply(abandoned=True, reason=reason)

    def step(self, me: int, r: StepRequest) -> StepReply:
        """Record client ``me``'s message for its step (a repeat of the same message is a
        harmless duplicate) and answer what the next step needs, or not ready."""
        if me not in self.weights:
            raise RefusedError(Code.FAILED_PRECONDITION, f"client {me - 1} is not in this round")
        if self.phase is Phase.ABANDONED:
            return self._out(f"the round's secure aggregation was abandoned: {self.reason}")
        if r.step == Step.ADVERTISE:
            return self._advertise(me, r.keys)
        if r.step == Step.SHARE:
            return self._share(me, r)
        if r.step == Step.REVEAL:
            return self._reveal(me, r)
        raise RefusedError(Code.INVALID_ARGUMENT, f"unknown secure-aggregation step {r.step}")

    def _advertise(self, me: int, keys: Advert) -> StepReply:
        s = self.server
        if keys.index != me:
            raise RefusedError(Code.INVALID_ARGUMENT, f"keys of id {keys.index} from client "
                               f"{me - 1} (its id is {me})")
        try:
            keys.check_keys()
        except SecAggError as e:
            raise RefusedError(Code.INVALID_ARGUMENT, f"client {me - 1} (secure-aggregation id "
                               f"{me}): {e}") from None
        have = s.adverts.get(me)
        if have is not None:
            _same(me, "keys", (have.c_public, have.s_public) == (keys.c_public, keys.s_public))
        elif self.phase is Phase.ADVERTISE:
            s.add_advert(keys)
        else:
            return self._out("the round's keys were collected without this client's")
        if self.phase is Phase.ADVERTISE:
            return StepReply(ready=False, reason="waiting for the other clients' keys")
        return StepReply(ready=True, threshold=self.threshold, weight=self.weights[me],
                         neighbours=[s.adverts[j] for j in s.graph[me]])

    def _share(self, me: int, r: StepRequest) -> StepReply:
        s = self.server
        if me not in s.graph:
            return self._out("this client's keys are not in the round")
        cts = {peer: bytes(data) for peer, data in r.ciphertexts}
        tags = {(holder, kind): bytes(digest) for holder, kind, digest in r.tags}
        if len(cts) != len(r.ciphertexts) or len(tags) != len(r.tags):
            raise RefusedError(Code.INVALID_ARGUMENT, "a holder named twice in the shares")
        if any(len(d) != 2 * SHARE_BYTES + 16 for d in cts.values()) or any(
                len(d) != 32 for d in tags.values()):
            raise RefusedError(Code.INVALID_ARGUMENT, "an encrypted share has "
                               f"{2 * SHARE_BYTES + 16} bytes, a tag 32")
        have = s.shares.get(me)
        if have is not None:
            _same(me, "shares", (have.ciphertexts, have.tags) == (cts, tags))
        elif self.phase is Phase.SHARE:
            try:
                s.add_shares(Shares(me, cts, tags))
            except SecAggError as e:
                raise RefusedError(Code.INVALID_ARGUMENT, str(e)) from None
        elif self.phase is Phase.ADVERTISE:
            raise RefusedError(Code.FAILED_PRECONDITION, "shares before the keys were collected")
        else:
            return self._out("the round's shares were collected without this client's")
        if self.phase is Phase.SHARE:
            return StepReply(ready=False, reason="waiting for the other clients' shares")
        return StepReply(ready=True, ciphertexts=sorted(s.ciphertexts_for(me).items()))

    def check_input(self, me: int) -> None:
        """Whether client ``me`` may push its masked update now (FAILED_PRECONDITION if not)."""
        if self.phase is Phase.ABANDONED:
            raise RefusedError(Code.FAILED_PRECONDITION, "the round's secure aggregation was "
                               f"abandoned: {self.reason}")
        if me not in self.server.shares:
            raise RefusedError(Code.FAILED_PRECONDITION, f"client {me - 1} sent no shares this "
                               "round: its update cannot be unmasked")
        if self.phase is not Phase.INPUT:
            raise RefusedError(Code.FAILED_PRECONDITION, "the round's masked updates are "
                               "collected already")

    def add_input(self, me: int, vector: np.ndarray) -> None:
        self.check_input(me)
        try:
            self.server.add_input(me, vector)
        except SecAggError as e:
            raise RefusedError(Code.INVALID_ARGUMENT, str(e)) from None

    def _reveal(self, me: int, r: StepRequest) -> StepReply:
        s = self.server
        if self.phase < Phase.REVEAL:
            if me not in s.shares:
                return self._out("this client sent no shares this round")
            return StepReply(ready=False, reason="waiting for the masked updates")
        if me not in self.survivors:
            return self._out("this client's masked update did not arrive in time")
        if r.poll:
            return StepReply(ready=True, survivors=self.survivors)

        def values(vs: Sequence[tuple[int, bytes]]) -> dict[int, int]:
            got = {owner: bytes(value) for owner, value in vs}
            if len(got) != len(vs) or any(len(b) != SHARE_BYTES for b in got.values()):
                raise RefusedError(Code.INVALID_ARGUMENT, f"revealed shares have {SHARE_BYTES} "
                                   "bytes, one per owner")
            return {o: int.from_bytes(b, "big") for o, b in got.items()}

        rev = Reveal(me, values(list(r.b_shares)), values(list(r.s_shares)))
        have = s.reveals.get(me)
        if have is not None:
            _same(me, "revealed shares", (have.b_shares, have.s_shares) == (rev.b_shares, rev.s_shares))
        elif self.phase is Phase.REVEAL:
            try:
                s.add_reveal(rev)
            except SecAggError as e:
                raise RefusedError(Code.INVALID_ARGUMENT, str(e)) from None
        return StepReply(ready=True, survivors=self.survivors)
