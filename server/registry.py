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

from fmlirl.common.shards import SpaceSpec
from fmlirl.common.wire_limits import PROTOCOL_VERSION, show
from fmlirl.server.checkpoint import ClientEntry
from fmlirl.server.refusals import Code, RefusedError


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
                 liveness_timeout_s: float) -> None:
        self.roster, self.clock, self.liveness_timeout_s = roster, clock, liveness_timeout_s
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
        client holds, another index than its own, and another shard size
        (FAILED_PRECONDITION)."""
        entry = self.roster.get(client_id)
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
