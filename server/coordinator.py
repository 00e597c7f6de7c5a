"""The rounds of a networked run, without gRPC: joins, round state, validated streaming aggregation.

Every refusal raises :class:`RefusedError` with a :class:`Code`; the gRPC servicer turns it into the
status of the same name (``NOT_FOUND``: unknown session, join again; ``FAILED_PRECONDITION``: the
request does not fit the run's state, e.g. a stale or future round; ``INVALID_ARGUMENT``: the
message itself is malformed, e.g. wrong groups, shapes, dtypes or NaN). A refused update leaves
the global model untouched. Reply objects only describe successes.
"""

from __future__ import annotations

import hashlib
import math
import secrets
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fmlirl.common.aggregation import (
    AggregateMode,
    GroupAggregator,
    Groups,
    aggregation_weights,
    groups_for_mode,
)
from fmlirl.common.compression import groups_wire_spec
from fmlirl.common.logs import get_logger
from fmlirl.common.secagg import (
    MASKED,
    FixedPoint,
    SecAggError,
    check_weights,
    decode_mean,
    float_count,
    split,
)
from fmlirl.common.shards import Shard, SpaceSpec
from fmlirl.common.wire import (
    DTYPES,
    PROTOCOL_VERSION,
    GroupsSpec,
    Reassembler,
    WireError,
    WireLimits,
    chunk_payload,
    group_spec,
    serialize_groups,
    show,
)
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.learner import make_learner, space_spec
from fmlirl.irl.records import privacy_ledger
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.checkpoint import ClientEntry, RunState, load_checkpoint, save_checkpoint
from fmlirl.server.report import finalize_row, round_row, summary_of
from fmlirl.server.rounds import (
    Code,
    OpenRound,
    PushResult,
    RefusedError,
    RoundView,
    check_metrics,
)
from fmlirl.server.secround import Phase, SecureRound
from fmlirl.server.settings import ServerSettings, run_identity

__all__ = ["NOT_OPEN", "Code", "Coordinator", "JoinResult", "RefusedError", "expected_groups"]
log = get_logger("fmlirl.server")
NOT_OPEN = "round not open yet"
"""The reason of a WaitRound answer that is only early (the caller polls again)."""
SCAN_GAP_S = 0.05
"""Least time between two of the run thread's checks that scan every session (enough active
clients to open a round; every final evaluation in). Each join and evaluation wakes that thread,
so a scan per wake-up would cost O(N^2) with N clients joining or reporting at once."""


def expected_groups(env_id: str, config: LearnerConfig) -> GroupsSpec:
    """What every client's groups look like for ``env_id`` and ``config``: group -> tensor name ->
    (dtype, shape), from a learner built on a one-trajectory placeholder shard (shapes depend on
    the spaces and the settings, never on the demonstrations). The server checks every update
    against it, so no client, the first one included, can impose other shapes on a run."""
    space = space_spec(env_id)
    if space.kind == "finite":
        obs = np.zeros((1, 2), dtype=np.int64)
        act = np.zeros((1, 2), dtype=np.int64)
    else:
        obs = np.zeros((1, 2, space.obs_dim), dtype=np.float32)
        act = np.zeros((1, 2, space.act_dim), dtype=np.float32)
    placeholder = Shard(obs, act, np.array([2], dtype=np.int64), {"env_id": env_id},
                        path="<placeholder>")
    learner = make_learner(env_id, [placeholder], config, seed=0)
    return group_spec(learner.get_groups(learner.group_names))


def _zeros(spec: GroupsSpec, names: Sequence[str]) -> dict[str, dict[str, torch.Tensor]]:
    """The groups ``names`` of ``spec`` as tensors of zeros."""
    def zeros(dtype: str | torch.dtype, shape: Sequence[int]) -> torch.Tensor:
        return torch.zeros(tuple(shape), dtype=DTYPES[dtype] if isinstance(dtype, str) else dtype)

    return {g: {n: zeros(d, sh) for n, (d, sh) in spec[g].items()} for g in names}


def update_bytes_bound(spec: GroupsSpec, names: Sequence[str]) -> int:
    """The most bytes a valid update of groups ``names`` can serialize to: the groups of ``spec``
    as zeros, serialized (an update of the same names, dtypes and shapes has the same size), with
    room to spare for the varints of the header."""
    return len(serialize_groups(_zeros(spec, names))) + 4096


def raw_bytes(spec: GroupsSpec, names: Sequence[str]) -> dict[str, int]:
    """Bytes of each group's raw parameters: one copy, no encoding."""
    return {g: sum(t.numel() * t.element_size() for t in ts.values())
            for g, ts in _zeros(spec, names).items()}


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


@dataclass(frozen=True)
class JoinResult:
    session_id: str
    index: int
    next_round: int


class Coordinator:
    """Owns the rounds of one run; thread-safe; :meth:`run` drives it to the end."""

    def __init__(self, settings: ServerSettings, space: SpaceSpec, limits: WireLimits | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if settings.aggregate is AggregateMode.CENTRALIZED:
            raise ValueError("aggregate=centralized pools every shard in one learner: it is not a "
                             "federation; run it with `fml simulate --aggregate centralized`")
        self.settings, self.space, self.clock = settings, space, clock
        self.secure = settings.privacy.secure_aggregation
        # What every update must look like comes from the learner the settings describe, not
        # from the first update that arrives (which could otherwise impose its shapes on a run).
        self.spec = expected_groups(settings.env, settings.learner())
        self.names = groups_for_mode(settings.aggregate, tuple(self.spec))
        self._expected_spec: GroupsSpec = {g: self.spec[g] for g in self.names}
        """The aggregated groups' spec: one object for the run (the decoder caches its plan of
        what matches by identity)."""
        self.template = {g: {n: (DTYPES[d] if isinstance(d, str) else d, tuple(sh))
                             for n, (d, sh) in self.spec[g].items()} for g in self.names}
        # Under secure aggregation an update is each group's masked vector (int64 words, one
        # per floating coordinate) and its integer tensors in the clear.
        self.masked_spec: GroupsSpec = {
            g: {MASKED: ("int64", [float_count(self.template, g)]),
                **{n: v for n, v in self.spec[g].items() if not self.template[g][n][0].is_floating_point}}
            for g in self.names}
        wire_spec = (self.masked_spec if self.secure
                     else groups_wire_spec(self._expected_spec, settings.compression))
        # An upload chunk is at most the chunk size announced at join, and a whole update at most
        # the run's groups serialized (plus room for names and headers): both checked before
        # anything is buffered.
        self.limits = limits or WireLimits(
            max_chunk_bytes=settings.chunk_size,
            max_payload_bytes=update_bytes_bound(wire_spec, self.names))
        self.raw_bytes = raw_bytes(self.spec, self.names)
        self.run_dir = Path(settings.run_dir)
        self.cond = threading.Condition()
        self._pushing = threading.Lock()
        """Held by the push being taken: uploads are reassembled, checked and folded one at a
        time, the heavy part outside ``cond``."""
        self.listeners: list[Callable[[], None]] = []
        """Called (from whichever thread made the change) when a round opens or closes and when
        the run finishes; the asyncio servicer wakes its waiting long polls with it."""
        self.row_listeners: list[Callable[[dict[str, Any]], None]] = []
        """Called with each round's finished row (its evaluations in), as it goes into
        metrics.jsonl, under the lock: sinks such as TensorBoard."""
        self.updates_accepted = 0
        """Updates counted since this process started."""
        self.epoch = uuid.uuid4().hex[:8]
        self.sessions: dict[str, Session] = {}
        self.evals: dict[int, dict[int, dict[str, float]]] = {}
        self.round: OpenRound | None = None
        self._final_chunks: list[pb.PayloadChunk] | None = None
        self.started = clock()
        loaded = load_checkpoint(self.run_dir)
        identity = run_identity(settings)
        if loaded is None:
            self.state = RunState(identity=identity)
            self.global_groups: Groups = {}
        else:
            self.state, self.global_groups = loaded
            if self.state.identity != identity:
                diff = sorted(k for k in identity if self.state.identity.get(k) != identity[k])
                raise ValueError(f"{self.run_dir} holds a different run: its {', '.join(diff)} "
                                 f"differ from these settings; use another --run-dir")
        if self.state.spec is None:
            self.state.spec = {g: [[n, str(d), list(sh)] for n, (d, sh) in self.spec[g].items()]
                               for g in self.names}
        self.training_done = self.state.round_done >= settings.rounds
        # Indexes that make a join O(1) in the roster's size (with thousands of clients a scan
        # per join is quadratic in all, under the lock every call takes): who holds each index,
        # the lowest index that may be free, and each client's newest session.
        self._index_owner = {e.index: e.client_id for e in self.state.roster.values()}
        self._free_from = 0
        self._latest: dict[str, Session] = {}

    # -- joins and liveness ---------------------------------------------------------------
    def join(self, client_id: str, protocol_version: int, shard_size: int, env_id: str,
             space: tuple[str, int, int], requested_index: int | None = None,
             expert_return: float | None = None) -> JoinResult:
        """Register a client (idempotent per client_id); returns its session and index."""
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
        if expert_return is not None and self.settings.dp.enabled:
            expert_return = None  # a statistic of the demonstrations: not kept in a private run
        sp = self.space
        if env_id != sp.env_id or space != (sp.kind, sp.obs_dim, sp.act_dim):
            got = (show(space[0]), space[1], space[2])
            raise RefusedError(Code.FAILED_PRECONDITION, f"client has {show(env_id)} {got}; the run "
                               f"is {sp.env_id} {(sp.kind, sp.obs_dim, sp.act_dim)}")
        with self.cond:
            entry = self.state.roster.get(client_id)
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
                self.state.roster[client_id] = entry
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
            log.info("join", client_id=client_id, index=entry.index, session=session.session_id)
            self._changed()
            nxt = self.round.number if self.round is not None else self.state.round_done + 1
            return JoinResult(session.session_id, entry.index, nxt)

    def session_owner(self, session_id: str) -> str | None:
        """The client id a live session belongs to (None: unknown or left)."""
        with self.cond:
            s = self.sessions.get(session_id)
            return None if s is None or s.left else s.client_id

    def _session(self, session_id: str) -> Session:
        s = self.sessions.get(session_id)
        if s is None or s.left:
            raise RefusedError(Code.NOT_FOUND, f"unknown session {show(session_id)}: join again")
        s.last_seen = self.clock()
        return s

    def heartbeat(self, session_id: str, round_: int, eval_round: int,
                  metrics: Mapping[str, float], local_step: int = 0,
                  local_steps: int = 0) -> tuple[int, bool]:
        """Liveness, progress (local step k of ``local_steps`` of ``round_``; an evaluation
        report has none) and evaluation reports; returns (current round, finished)."""
        check_metrics(metrics)
        with self.cond:
            s = self._session(session_id)
            if local_steps > 0:
                s.round, s.local_step, s.local_steps = round_, min(local_step, local_steps), local_steps
            log.debug("heartbeat", round=round_, client_id=s.client_id, eval_round=eval_round)
            if eval_round > 0:
                if eval_round > self.state.round_done:
                    raise RefusedError(Code.FAILED_PRECONDITION, f"evaluation of round {eval_round}, "
                                  f"which is not complete (last: {self.state.round_done})")
                self.evals.setdefault(eval_round, {})[s.index] = {
                    k: float(v) for k, v in metrics.items() if k.startswith("eval/")}
            final = {k: float(v) for k, v in metrics.items() if k.startswith("final/")}
            if final:
                self.state.final[str(s.index)] = final
            if eval_round > 0 or final:  # what the run thread's wait for the evaluations needs;
                self._changed()  # liveness alone wakes no one (the thread rescans every poll_s)
            return self.current_round(), self.state.finished

    def leave(self, session_id: str) -> None:
        with self.cond:
            s = self.sessions.get(session_id)
            if s is not None:
                s.left = True
                log.info("leave", client_id=s.client_id)
            self._changed()

    def _changed(self, rounds: bool = False) -> None:
        """Wake the threads waiting on the condition, and with ``rounds`` (a round opened or
        closed, the run finished: what a WaitRound answer depends on) the listeners too; the
        caller holds the lock. Joins, heartbeats and uploads do not wake the long polls, which
        would cost N wake-ups per call with N clients waiting; heartbeats wake the run thread only
        with an evaluation, uploads only with the round's last (measured: a wake-up costs the
        server about 0.1-0.25 ms of CPU)."""
        self.cond.notify_all()
        if rounds:
            for fn in self.listeners:
                fn()

    def current_round(self) -> int:
        return self.round.number if self.round is not None else self.state.round_done

    def _active(self) -> list[Session]:
        now = self.clock()
        return [s for s in self.sessions.values()
                if not s.left and now - s.last_seen <= self.settings.liveness_timeout_s]

    # -- rounds ---------------------------------------------------------------------------
    def _evaluate_flag(self, r: int) -> bool:
        done = r - 1
        return done >= 1 and (done % self.settings.eval_every == 0 or done == self.settings.rounds)

    def open_round(self) -> int:
        """Open round round_done + 1 with the current global state; returns its number."""
        with self.cond:
            r = self.state.round_done + 1
            active = sorted({s.index for s in self._active()})
            k = self.settings.clients_per_round
            if k and k < len(active):
                rng = np.random.default_rng([self.settings.seed, r])
                active = sorted(int(i) for i in rng.choice(active, size=k, replace=False))
            sizes = {e.index: e.shard_size for e in self.state.roster.values()}
            w = (aggregation_weights(self.settings.weighting, [sizes[i] for i in active])
                 if active else [])
            payload = serialize_groups(self.global_groups)
            gset = pb.GroupSet.FromString(payload)
            now = self.clock()
            self.round = OpenRound(r, active, dict(zip(active, w, strict=True)),
                                chunk_payload(payload, self.settings.chunk_size),
                                {g.name: g.ByteSize() for g in gset.groups}, now,
                                now + self.settings.round_deadline_s,
                                sums={g: GroupAggregator(g, self.settings.robust,
                                                         self.global_groups.get(g))
                                      for g in self.names},
                                model=self.global_groups)
            if self.secure:
                self.round.secure = self._secure_round(r, active, w, now)
            log.info("round open", round=r, selected=active)
            self._changed(rounds=True)
            return r

    def _secure_round(self, r: int, selected: Sequence[int], weights: Sequence[float],
                      now: float) -> SecureRound:
        p = self.settings.privacy
        # A context no other round or run shares: every agreement, share and tag is bound to it.
        context = hashlib.sha256(f"fmlirl-secagg|{self.epoch}|round={r}|".encode()
                                 + secrets.token_bytes(16)).digest()
        ids = [i + 1 for i in selected]
        sec = SecureRound(context, p, ids, {}, self.settings.secagg_timeout_s,
                          now + self.settings.round_deadline_s, now)
        try:
            ws = check_weights(weights, FixedPoint(p.secagg_clip, p.secagg_frac_bits))
        except SecAggError as e:
            sec.phase, sec.reason = Phase.ABANDONED, str(e)
            log.error("secure aggregation cannot sum this round", round=r, reason=str(e))
            return sec
        sec.weights = dict(zip(ids, ws, strict=True))
        return sec

    def round_complete(self) -> bool:
        """Whether the open round has every selected update or is past its deadline (under
        secure aggregation: whether its protocol is done or abandoned, after moving it on)."""
        rnd = self.round
        if rnd is not None and rnd.secure is not None:
            if rnd.secure.advance(self.clock()):
                self._changed(rounds=True)  # the steps' long polls wait for it
            return rnd.secure.finished
        return rnd is not None and (len(rnd.arrived) == len(rnd.selected)
                                    or self.clock() >= rnd.deadline)

    def secagg_step(self, session_id: str, round_: int,
                    request: pb.SecAggRequest) -> pb.SecAggReply:
        """Record one secure-aggregation step of a client and answer it (see
        :meth:`SecureRound.step`); moves the round's protocol on when the step completes it."""
        with self.cond:
            s = self._session(session_id)
            rnd = self.round
            if rnd is None or rnd.number != round_ or rnd.secure is None:
                if not self.secure:
                    raise RefusedError(Code.FAILED_PRECONDITION, "this run does not use secure "
                                       "aggregation")
                if round_ <= self.state.round_done:
                    return pb.SecAggReply(abandoned=True, reason=f"round {round_} is over")
                return pb.SecAggReply(ready=False, reason=NOT_OPEN)
            reply = rnd.secure.step(s.index + 1, request)
            if rnd.secure.advance(self.clock()):
                self._changed(rounds=True)
                if not reply.ready and not reply.abandoned:  # this step completed the phase
                    reply = rnd.secure.step(s.index + 1, request)
            return reply

    def close_round(self) -> dict[str, Any]:
        """Set the new global state from the arrived updates, checkpoint; returns the round's row.

        The aggregate is computed here from the validated updates (robust rules buffer them;
        their reference for clipping is the global model the round opened with). Refused
        updates never reached the aggregators, and a round without updates keeps the model."""
        with self.cond:
            rnd = self.round
            if rnd is None:
                raise RuntimeError("no round is open")
            arrived = rnd.arrived
            sec = rnd.secure
            if sec is not None:
                if sec.phase is Phase.DONE and sec.total is not None:
                    self.global_groups = self._unmasked_mean(rnd, sec, sec.total)
                else:  # abandoned (or closed while running): nothing was aggregated
                    arrived = {}
                    if not sec.finished:
                        sec.phase, sec.reason = Phase.ABANDONED, "the round closed first"
            elif rnd.arrived and self.names:
                self.global_groups = {g: rnd.sums[g].result() for g in self.names}
            missing = [i for i in rnd.selected if i not in arrived]
            blog = log.bind(round=rnd.number)
            if missing:
                blog.warning("round closed with missing updates", missing=missing,
                             arrived=sorted(arrived))
            row = round_row(rnd.number, self.settings.local_steps, arrived, rnd.selected,
                            missing, rnd.bytes_in,
                            {g: b * rnd.fetches for g, b in rnd.group_bytes.items()},
                            rnd.received, sorted(rnd.metric_keys), self.clock() - rnd.opened,
                            wire=(rnd.wire_in, rnd.wire_out, rnd.fetches, self.raw_bytes))
            if sec is not None:
                row["secagg"] = sec.summary()
            ledger = privacy_ledger(self.settings, rnd.number)
            row.update(ledger)
            self.state.privacy = ledger
            if self.state.pending is not None:
                self._finalize_pending()
            self.state.pending = row
            self.state.round_done = rnd.number
            self.round = None
            self.training_done = rnd.number >= self.settings.rounds
            self._checkpoint()
            blog.info("round closed", updates=len(rnd.arrived))
            self._changed(rounds=True)
            return row

    def _unmasked_mean(self, rnd: OpenRound, sec: SecureRound, total: np.ndarray) -> Groups:
        """The groups' weighted mean from the unmasked sum of the survivors' inputs: what
        :func:`fmlirl.common.secagg.secure_mean` gives ``fml simulate`` for the same updates."""
        totals = split(total, {g: float_count(self.template, g) for g in self.names})
        return decode_mean(totals, sec.total_weight(), self.template, rnd.ints, rnd.model or None,
                           self.settings.privacy)

    def _finalize_pending(self) -> None:
        row = self.state.pending
        assert row is not None
        evals = self.evals.pop(int(row["round"]), {})
        row["wall_seconds"] = self._elapsed()
        self.state.history.append(finalize_row(row, evals))
        self.state.pending = None
        for fn in self.row_listeners:
            try:
                fn(row)
            except Exception as e:  # a sink's failure must not stop the run
                log.warning("round row sink failed", error=str(e)[:200])

    def _elapsed(self) -> float:
        return self.state.elapsed_s + (self.clock() - self.started)

    def _checkpoint(self) -> None:
        elapsed = self._elapsed()
        self.state.elapsed_s, self.started = elapsed, self.clock()
        save_checkpoint(self.run_dir, self.state, self.global_groups)

    def finish(self) -> dict[str, Any]:
        """Write the last row with its evaluations, summary.json and reward.safetensors.

        The outputs are written before the checkpoint that marks the run finished: a server that
        dies in between resumes with training done and finishes again, instead of reporting a
        finished run that has no summary."""
        from fmlirl.server.checkpoint import write_outputs

        with self.cond:
            if self.state.pending is not None:
                self._finalize_pending()
            self.state.finished = True
            summary = summary_of(self.settings, self.state)
            reward = self.global_groups.get("reward")
            write_outputs(self.run_dir, summary, reward,
                          {"env_id": self.settings.env, "aggregate": self.settings.aggregate.value})
            self._checkpoint()
            log.info("run finished", true_return_mean=summary["true_return_mean"])
            self._changed(rounds=True)
            return summary

    def final_evals_in(self) -> bool:
        """Whether every active client has reported its evaluation of the last round."""
        got = self.evals.get(self.settings.rounds, {})
        return all(s.index in got for s in self._active())

    def run(self, stop: threading.Event | None = None, poll_s: float = 0.2) -> dict[str, Any] | None:
        """Drive rounds until the run is finished (returns the summary) or ``stop`` is set."""
        while stop is None or not stop.is_set():
            with self.cond:
                if self.state.finished:
                    return summary_of(self.settings, self.state)
                if self.training_done:
                    end = self.clock() + self.settings.final_grace_s
                    while not self.final_evals_in() and self.clock() < end:
                        self._wait_between_scans(poll_s)
                    return self.finish()
                if self.round is None:
                    if len({s.index for s in self._active()}) < self.settings.min_clients:
                        self._wait_between_scans(poll_s)
                        continue
                    self.open_round()
                while not self.round_complete():
                    self.cond.wait(poll_s)
                    if stop is not None and stop.is_set():
                        return None
                self.close_round()
        return None

    def _wait_between_scans(self, poll_s: float) -> None:
        """Under the lock: wait for a change (at most ``poll_s``), and at least
        :data:`SCAN_GAP_S` in all, before the run thread scans every session again."""
        until = time.monotonic() + SCAN_GAP_S
        self.cond.wait(poll_s)
        while (left := until - time.monotonic()) > 0:
            self.cond.wait(left)  # woken by another join or heartbeat: no scan yet

    # -- serving the global state ---------------------------------------------------------
    def round_view(self, session_id: str, round_: int, chunk_index: int) -> RoundView:
        """One chunk of the state of round ``round_`` (or a later one), or, while it has not
        opened, a view that is not ready (reason :data:`NOT_OPEN`); never waits (the servicer's
        long poll waits for :attr:`listeners`)."""
        with self.cond:
            s = self._session(session_id)
            if self.training_done:
                if self._final_chunks is None:
                    self._final_chunks = chunk_payload(serialize_groups(self.global_groups),
                                                       self.settings.chunk_size)
                chunks = self._final_chunks
                r, finished, selected = self.settings.rounds + 1, True, False
            else:
                rnd = self.round
                if rnd is None or rnd.number < round_:
                    return RoundView(False, round_, reason=NOT_OPEN)
                chunks, r, finished = rnd.chunks, rnd.number, False
                selected = s.index in rnd.selected
            if chunk_index > 0 and r != round_:
                return RoundView(False, r, finished, reason=f"round {round_} is over; fetch "
                                 f"round {r} from chunk 0")
            if chunk_index >= len(chunks):
                raise RefusedError(Code.INVALID_ARGUMENT, f"chunk {chunk_index} of {len(chunks)}")
            if chunk_index == len(chunks) - 1 and not finished and self.round is not None:
                self.round.fetches += 1
                if selected and s.round != r:  # it has the round's model: training, at step 0
                    s.round, s.local_step, s.local_steps = r, 0, self.settings.local_steps
            context = (self.round.secure.context if not finished and self.round is not None
                       and self.round.secure is not None else b"")
            return RoundView(True, r, finished, selected, self._evaluate_flag(r), chunks[chunk_index],
                             secagg_context=context)

    # -- the operators' view ----------------------------------------------------------------
    def ops_view(self) -> dict[str, Any]:
        """What an operator watches (the status page, /status.json, Prometheus), one consistent
        snapshot: the run, the round, each site's state and the learning curve. Small: per
        round only a few numbers, per site one line, never a model or a client's metrics."""
        with self.cond:
            now = self.clock()
            rnd = self.round
            live = self.settings.liveness_timeout_s
            by_index: dict[int, Session] = {}
            for one in self.sessions.values():
                old = by_index.get(one.index)
                if old is None or one.last_seen >= old.last_seen:  # a rejoin's session is newer
                    by_index[one.index] = one
            sites = []
            for entry in sorted(self.state.roster.values(), key=lambda e: e.index):
                sess = by_index.get(entry.index)
                # Its fetch of the open round and its heartbeats since report its local steps.
                training = (sess is not None and rnd is not None and sess.round == rnd.number
                            and sess.local_steps > 0)
                if sess is None:
                    state, seen = "offline", None
                else:
                    seen = now - sess.last_seen
                    if sess.left:
                        state = "left"
                    elif seen > live:
                        state = "silent"
                    elif rnd is not None and entry.index in rnd.arrived:
                        state = "pushed"
                    elif training and rnd is not None and entry.index in rnd.selected:
                        state = "training"
                    else:
                        state = "waiting"
                sites.append({
                    "client_id": entry.client_id, "index": entry.index, "state": state,
                    "last_seen_s": None if seen is None else round(seen, 3),
                    "local_step": sess.local_step if training and sess else None,
                    "local_steps": sess.local_steps if training and sess else None,
                    "selected": rnd is not None and entry.index in rnd.selected,
                    "expert_return": entry.expert_return})
            rows = [*self.state.history, *([self.state.pending] if self.state.pending else [])]
            history = [{k: r[k] for k in ("round", "round_seconds", "true_return_mean", "updates",
                                          "bytes_in", "bytes_out", "wire_bytes_in",
                                          "wire_bytes_out") if k in r}
                       for r in rows]
            s = self.settings
            return {
                "run": {"env": s.env, "rounds": s.rounds, "local_steps": s.local_steps,
                        "aggregate": s.aggregate.value, "min_clients": s.min_clients,
                        "groups": list(self.names), "compression": s.compression.model_dump(),
                        "secure_aggregation": s.privacy.secure_aggregation,
                        "privacy": self.state.privacy},
                "round": None if rnd is None else {
                    "number": rnd.number, "selected": list(rnd.selected),
                    "arrived": sorted(rnd.arrived), "open_s": round(now - rnd.opened, 3),
                    "deadline_in_s": round(rnd.deadline - now, 3)},
                "rounds_done": self.state.round_done,
                "finished": self.state.finished,
                "training_done": self.training_done,
                "updates_accepted": self.updates_accepted,
                "sites": sites,
                "history": history,
            }

    # -- updates --------------------------------------------------------------------------
    def push(self, session_id: str, round_: int, nonce: str, chunk: pb.PayloadChunk,
             metrics: Mapping[str, float], num_local_steps: int,
             wire_bytes: int = 0) -> PushResult:
        """Take one chunk of an update; on the last, validate it and fold it into the round.

        ``wire_bytes`` is the size of the request message that carried the chunk (the servicer's
        count, for the round's ``wire_ratio_in``).

        Pushes run one at a time; the digest, decoding and checking of a whole update run outside
        the lock that every other call takes, so a thread folding updates holds up heartbeats and
        long polls only while it adds an update to the round's sums.
        """
        with self._pushing:
            with self.cond:
                s, rnd = self._push_target(session_id, round_, nonce)
                if rnd is None:
                    return PushResult(chunk.total, True, duplicate=True)
                t = self.clock()
                if nonce not in rnd.uploads:  # one upload in flight per client: drop an abandoned one
                    for other in [n for n, (i, _) in rnd.uploads.items() if i == s.index]:
                        self._drop_upload(rnd, other)
                    self._make_room(rnd, t)
                owner, asm = rnd.uploads.setdefault(nonce, (s.index, Reassembler(self.limits)))
                rnd.touched[nonce] = t
                if owner != s.index:
                    raise RefusedError(Code.INVALID_ARGUMENT, "nonce belongs to another client's "
                                       "upload")
            # Only pushes (one at a time, under _pushing) touch an upload's Reassembler and
            # wire_pending; the last chunk's SHA-256 of the whole payload runs here, outside cond.
            try:
                done = asm.add(chunk)
                # A retried chunk crossed the wire too.
                rnd.wire_pending[nonce] = rnd.wire_pending.get(nonce, 0) + wire_bytes
            except WireError as e:
                if asm.next_index == 0:  # nothing buffered: the refused upload takes no slot
                    with self.cond:
                        self._drop_upload(rnd, nonce)
                raise RefusedError(Code.INVALID_ARGUMENT, f"chunk {chunk.index}: {e}") from None
            if not done:
                return PushResult(asm.next_index, False)
            with self.cond:
                self._drop_upload(rnd, nonce)
            # rnd.model is the round's own (global_groups is replaced, never changed, at a close)
            # Under secure aggregation: each group's masked vector and its integer tensors.
            expected, codecs = ((self.masked_spec, None) if self.secure
                                else (self._expected_spec, self.settings.compression))
            update = OpenRound.validate(asm.result(), metrics, num_local_steps, self.names,
                                        self.settings.local_steps, expected, self.limits,
                                        codecs, rnd.model)
            with self.cond:
                # The round may have closed meanwhile (its deadline passed: refused as stale) or
                # counted this nonce; round numbers only grow, so the same number is the same round.
                s, still = self._push_target(session_id, round_, nonce)
                if still is None:
                    return PushResult(chunk.total, True, duplicate=True)
                still.fold(s.index, update)
                if still.secure is not None and still.secure.advance(self.clock()):
                    self._changed(rounds=True)
                self.updates_accepted += 1
                still.wire_in += still.wire_pending.pop(nonce, 0)
                log.info("update counted", round=still.number, client_id=s.client_id,
                         index=s.index)
                self.state.nonces.append(nonce)
                if len(still.arrived) == len(still.selected):  # the round is complete: wake the
                    self._changed()  # run thread to close it (one wake-up a round, not N)
                return PushResult(asm.next_index, True)

    def _push_target(self, session_id: str, round_: int,
                     nonce: str) -> tuple[Session, OpenRound | None]:
        """The pushing session and the open round its update is for (None: a duplicate, already
        counted); refuses a nonce, round or client the round does not take. Under the lock."""
        s = self._session(session_id)
        if not nonce or len(nonce) > 128:
            raise RefusedError(Code.INVALID_ARGUMENT, "nonce must have 1..128 characters")
        if nonce in self.state.nonces:
            return s, None
        rnd = self.round
        if rnd is None or round_ != rnd.number:
            now = rnd.number if rnd is not None else None
            kind = "stale" if round_ <= self.state.round_done else "future"
            raise RefusedError(Code.FAILED_PRECONDITION, f"{kind} round {round_}: the open round "
                               f"is {now}")
        if s.index not in rnd.selected:
            raise RefusedError(Code.FAILED_PRECONDITION, f"client {s.index} is not in round {round_}")
        if s.index in rnd.arrived:
            raise RefusedError(Code.FAILED_PRECONDITION, f"round {round_} already counted an update "
                               f"of client {s.index}")
        if rnd.secure is not None:
            rnd.secure.check_input(s.index + 1)
        return s, rnd

    @staticmethod
    def _drop_upload(rnd: OpenRound, nonce: str) -> None:
        rnd.uploads.pop(nonce, None)
        rnd.touched.pop(nonce, None)

    def sent(self, round_: int, nbytes: int) -> None:
        """The servicer sent a reply of ``nbytes`` carrying a chunk of round ``round_``'s model."""
        with self.cond:
            if self.round is not None and self.round.number == round_:
                self.round.wire_out += nbytes

    def _make_room(self, rnd: OpenRound, now: float) -> None:
        """Room for one more partial upload: at most ``max_uploads_in_flight`` are buffered (each
        at most one update's bytes), those idle past ``upload_idle_s`` are dropped to make room,
        and when none is, the caller is told to retry (RESOURCE_EXHAUSTED)."""
        limit = self.settings.max_uploads_in_flight
        if len(rnd.uploads) < limit:
            return
        for n in [n for n, t in rnd.touched.items() if now - t > self.settings.upload_idle_s]:
            log.warning("partial upload dropped: idle", index=rnd.uploads[n][0],
                        idle_s=round(now - rnd.touched[n], 1))
            self._drop_upload(rnd, n)
        if len(rnd.uploads) >= limit:
            raise RefusedError(Code.RESOURCE_EXHAUSTED, f"{limit} uploads are in flight (the "
                               "server's max_uploads_in_flight); retry shortly")
