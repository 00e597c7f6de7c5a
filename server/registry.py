"""The clients of a run: its roster (who joined, with which index and shard size, kept in the
checkpoint) and their live sessions (join, leave, heartbeat bookkeeping; sessions do not survive
a server restart).

Plain data: nothing here locks, talks to the network or knows about rounds; the coordinator
calls it under its lock.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from typing import Any

from fmlirl.common.secagg_maths import FixedPoint
from fmlirl.common.shards import SpaceSpec
from fmlirl.common.wire_limits import PROTOCOL_VERSION, show
from fmlirl.server.checkpoint import ClientEntry
from fmlirl.server.refusals import Code, RefusedError

DEFAULT_MAX_SHARD_SIZE = 100_000
"""Demonstrations a client may declare by default (``ServerSettings.max_shard_size``)."""


def check_join(protocol_version: int, client_id: str, shard_size: int,
               expert_return: float | None, env_id: str, space: tuple[str, int, int],
               run: SpaceSpec) -> None:
    """Refuses a Join whose fields do not fit the run: another protocol version or task
    (FAILED_PRECONDITION), an empty or overlong client id, a shard size that is not positive, an
    expert return that is not finite (INVALID_ARGUMENT)."""
    if protocol_version != PROTOCOL_VERSION:
        raise RefusedError(Code.FAILED_PRECONDITION, f"protocol version {protocol_version}; the "
                           f"server speaks {PROTOCOL_VERSION}")
    if not client_id or len(client_id) > 128:
        raise RefusedError(Code.INVALID_ARGUMENT, "client_id must have 1..128 characters")
    if shard_size <= 0:
        raise RefusedError(Code.INVALID_ARGUMENT, f"shard_size must be positive, got {shard_size}")
    if expert_return is not None and not math.isfinite(expert_return):
        raise RefusedError(Code.INVALID_ARGUMENT, f"expert_return is {expert_return}; it must be "
                           "finite")
    if env_id != run.env_id or space != (run.kind, run.obs_dim, run.act_dim):
        got = (show(space[0]), space[1], space[2])
        raise RefusedError(Code.FAILED_PRECONDITION, f"client has {show(env_id)} {got}; the run "
                           f"is {run.env_id} {(run.kind, run.obs_dim, run.act_dim)}")


@dataclass(frozen=True)
class JoinBounds:
    """What the clients' declared sample counts (``shard_size``) may be: each at most
    ``max_shard_size``; under secure aggregation the roster's total weight (shard sizes under
    weighting=demos, else 1 a client) at most ``weight_capacity``, what the masking field sums
    without overflow, so that every round's total fits and the client that would overflow it
    is refused at join, not the rounds."""

    max_shard_size: int = DEFAULT_MAX_SHARD_SIZE
    weight_capacity: int | None = None
    by_count: bool = False
    """weighting=demos: a client weighs its shard size."""

    @staticmethod
    def of(settings: Any) -> JoinBounds:
        """The run's bounds from its :class:`~fmlirl.server.settings.ServerSettings` (not
        imported here: the settings import this module)."""
        p = settings.privacy
        cap = (FixedPoint(p.secagg_clip, p.secagg_frac_bits).capacity()
               if p.secure_aggregation else None)
        return JoinBounds(settings.max_shard_size, cap, settings.weighting.value == "demos")

    def check(self, shard_size: int, weight_so_far: int | None) -> None:
        """Refuse (FAILED_PRECONDITION, naming the field and the bound) a declared count beyond
        the bound, or, for a client new to the roster (``weight_so_far``: the roster's), one
        that takes the roster's total weight beyond the capacity."""
        if shard_size > self.max_shard_size:
            raise RefusedError(Code.FAILED_PRECONDITION, f"shard_size {shard_size} is beyond the "
                               f"server's max_shard_size ({self.max_shard_size}): the declared "
                               "demonstrations weigh a client's update (weighting=demos)")
        if self.weight_capacity is None or weight_so_far is None:
            return
        total = weight_so_far + (shard_size if self.by_count else 1)
        if total > self.weight_capacity:
            raise RefusedError(Code.FAILED_PRECONDITION, f"shard_size {shard_size}: the run's "
                               f"clients would weigh {total} in all, beyond the "
                               f"{self.weight_capacity} that secure aggregation sums without "
                               "overflow (privacy.secagg_clip, secagg_frac_bits): this client "
                               "is refused, the run goes on without it")


@dataclass
class Session:
    """A live connection of a roster client (sessions do not survive a server restart)."""

    session_id: str
    client_id: str
    index: int
    last_seen: float
    left: bool = False
    round: int = 0
    """The round it is training: set when it fetched that round's model (step 0), then by its
    progress heartbeats, with their local step k of local_steps."""
    local_step: int = 0
    local_steps: int = 0


class ClientRegistry:
    """The roster (``roster``, the checkpoint's: client id -> :class:`ClientEntry`) and the
    sessions of this process, with indexes that make a join O(1) in the roster's size (with
    thousands of clients a scan per join is quadratic in all, under the lock every call takes):
    who holds each index, the lowest index that may be free, and each client's newest session."""

    def __init__(self, roster: MutableMapping[str, ClientEntry], clock: Callable[[], float],
                 liveness_timeout_s: float, bounds: JoinBounds | None = None) -> None:
        self.roster, self.clock, self.liveness_timeout_s = roster, clock, liveness_timeout_s
        self.bounds = bounds or JoinBounds()
        """Checked at every join (the servicer sets the run's: :meth:`JoinBounds.of`)."""
        self._sizes = sum(e.shard_size for e in roster.values())
        self.epoch = uuid.uuid4().hex[:8]
        """Prefix of this process's session ids."""
        self.sessions: dict[str, Session] = {}
        self._index_owner = {e.index: e.client_id for e in roster.values()}
        self._free_from = 0
        self._latest: dict[str, Session] = {}

    def join(self, client_id: str, shard_size: int, requested_index: int | None,
             expert_return: float | None) -> Session:
        """Register a client (idempotent per client_id): its roster entry (a new one takes the
        index asked for, else the lowest free one) and a live session; refuses an index another
        client holds, another index than its own, another shard size, and one beyond
        :attr:`bounds` (FAILED_PRECONDITION), changing nothing."""
        entry = self.roster.get(client_id)
        weight = (self._sizes if self.bounds.by_count else len(self.roster)) if entry is None \
            else None
        self.bounds.check(shard_size, weight)
        if entry is None:
            taken = self._index_owner
            if requested_index is not None and requested_index in taken:
                raise RefusedError(Code.FAILED_PRECONDITION, f"index {requested_index} belongs to "
                                   f"client {taken[requested_index]!r}")
            if requested_index is not None:
                index = requested_index
            else:  # the lowest free index: every index below _free_from is taken
                while self._free_from in taken:
                    self._free_from += 1
                index = self._free_from
            entry = ClientEntry(client_id, index, shard_size, expert_return)
            self.roster[client_id] = entry
            taken[index] = client_id
            self._sizes += shard_size
        elif requested_index is not None and requested_index != entry.index:
            raise RefusedError(Code.FAILED_PRECONDITION, f"client {client_id!r} has index "
                               f"{entry.index} in this run, not {requested_index}")
        if entry.expert_return is None and expert_return is not None:
            entry.expert_return = expert_return  # sent on a second join (client/session.py)
        if entry.shard_size != shard_size:
            raise RefusedError(Code.FAILED_PRECONDITION, f"client {client_id!r} joined with "
                               f"{entry.shard_size} demonstrations, now {shard_size}")
        session = self._latest.get(client_id)
        if session is None or session.left:
            if session is not None:  # a session left is refused as unknown: forget it
                del self.sessions[session.session_id]
            session = Session(f"{self.epoch}-{uuid.uuid4().hex}", client_id, entry.index,
                              self.clock())
            self.sessions[session.session_id] = session
            self._latest[client_id] = session
        session.last_seen = self.clock()
        return session

    def owner(self, session_id: str) -> str | None:
        """The client id a live session belongs to (None: unknown or left)."""
        s = self.sessions.get(session_id)
        return None if s is None or s.left else s.client_id

    def session(self, session_id: str) -> Session:
        """The live session ``session_id``, seen now; NOT_FOUND when unknown or left."""
        s = self.sessions.get(session_id)
        if s is None or s.left:
            raise RefusedError(Code.NOT_FOUND, f"unknown session {show(session_id)}: join again")
        s.last_seen = self.clock()
        return s

    def leave(self, session_id: str) -> Session | None:
        """Mark the session left (None: it is unknown)."""
        s = self.sessions.get(session_id)
        if s is not None:
            s.left = True
        return s

    def active(self) -> list[Session]:
        """The sessions not left and heard from within the liveness timeout."""
        now = self.clock()
        return [s for s in self.sessions.values()
                if not s.left and now - s.last_seen <= self.liveness_timeout_s]

    def newest_by_index(self) -> dict[int, Session]:
        """Each index's most recently seen session (a rejoin's session is newer)."""
        by_index: dict[int, Session] = {}
        for one in self.sessions.values():
            old = by_index.get(one.index)
            if old is None or one.last_seen >= old.last_seen:
                by_index[one.index] = one
        return by_index
