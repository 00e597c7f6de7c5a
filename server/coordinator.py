"""The rounds of a networked run, without gRPC: joins, round state, validated streaming aggregation.

A thin composition, thread-safe under one lock (``cond``), of plain parts without protobuf:

- :class:`~fmlirl.server.registry.ClientRegistry`: the roster and the live sessions;
- :class:`~fmlirl.server.spec.UpdateSpec`: what every update must look like, from the settings;
- :class:`~fmlirl.server.rounds.OpenRound`: the open round (who is selected, what arrived, the
  running aggregates of eq. 13-15, the deadline), its
  :class:`~fmlirl.server.uploads.Uploads` being reassembled from bytes and, under secure
  aggregation, its :class:`~fmlirl.server.secround.SecureRound`;
- :func:`~fmlirl.server.opsview.ops_snapshot`: the operators' view; checkpoints and outputs in
  :mod:`~fmlirl.server.checkpoint`, rows in :mod:`~fmlirl.server.report`; the server optimiser
  (FedAvgM / FedAdam) of :mod:`fmlirl.common.server_opt`.

Every refusal raises :class:`RefusedError` with a :class:`Code`; the gRPC servicer turns it into the
status of the same name (``NOT_FOUND``: unknown session, join again; ``FAILED_PRECONDITION``: the
request does not fit the run's state, e.g. a stale or future round; ``INVALID_ARGUMENT``: the
message itself is malformed, e.g. wrong groups, shapes, dtypes or NaN). A refused update leaves
the global model untouched. Reply objects only describe successes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fmlirl.common.aggregation import AggregateMode, Groups, aggregation_weights
from fmlirl.common.logs import get_logger
from fmlirl.common.server_opt import ServerOptimizer
from fmlirl.common.shards import SpaceSpec
from fmlirl.common.wire_chunks import Chunk, ChunkLike, cut_payload
from fmlirl.common.wire_limits import WireError, WireLimits
from fmlirl.common.wire_tensors import GroupsSpec, serialize_groups
from fmlirl.irl.records import privacy_ledger
from fmlirl.server.checkpoint import RunState, load_checkpoint, save_checkpoint, write_outputs
from fmlirl.server.opsview import ops_snapshot
from fmlirl.server.refusals import Code, RefusedError
from fmlirl.server.registry import ClientRegistry, JoinBounds, Session, check_join
from fmlirl.server.report import finalize_row, summary_of
from fmlirl.server.rounds import OpenRound, PushResult, RoundView, check_metrics
from fmlirl.server.secround import SecureRound, StepReply, StepRequest
from fmlirl.server.settings import ServerSettings, run_identity
from fmlirl.server.spec import UpdateSpec, expected_groups, update_bytes_bound
from fmlirl.server.uploads import Uploads

__all__ = ["NOT_OPEN", "Code", "Coordinator", "JoinResult", "RefusedError", "Session",
           "expected_groups", "update_bytes_bound"]
log = get_logger("fmlirl.server")
NOT_OPEN = "round not open yet"
"""The reason of a WaitRound answer that is only early (the caller polls again)."""
SCAN_GAP_S = 0.05
"""Least time between two of the run thread's checks that scan every session (enough active
clients to open a round; every final evaluation in). Each join and evaluation wakes that thread,
so a scan per wake-up would cost O(N^2) with N clients joining or reporting at once."""


@dataclass(frozen=True)
class JoinResult:
    session_id: str
    index: int
    next_round: int


class Coordinator:
    """Owns the rounds of one run; thread-safe; :meth:`run` drives it to the end."""

    def __init__(self, settings: ServerSettings, space: SpaceSpec, limits: WireLimits | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if settings.aggregate is AggregateMode.CENTRALIZED:  # one learner on every shard pooled
            raise ValueError("aggregate=centralized is not a federation: use fml simulate")
        self.settings, self.space, self.clock = settings, space, clock
        self.secure = settings.privacy.secure_aggregation
        self.expect = UpdateSpec.of(settings, limits)
        self.run_dir = Path(settings.run_dir)
        self.cond = threading.Condition()
        self._pushing = threading.Lock()  # one push at a time is folded (heavy part outside cond)
        # called (from any thread) when a round opens or closes and when the run finishes: the
        # asyncio servicer wakes its waiting long polls with it
        self.listeners: list[Callable[[], None]] = []
        # called with each round's finished row as it goes into metrics.jsonl (TensorBoard, ...)
        self.row_listeners: list[Callable[[dict[str, Any]], None]] = []
        self.updates_accepted = 0  # updates counted since this process started
        self.evals: dict[int, dict[int, dict[str, float]]] = {}
        self.round: OpenRound | None = None
        self._final_chunks: list[Chunk] | None = None
        self.started = clock()
        loaded = load_checkpoint(self.run_dir)
        identity = run_identity(settings)
        self.server_opt = ServerOptimizer(settings.server_opt)  # FedAvgM / FedAdam, or none
        if loaded is None:
            self.state = RunState(identity=identity)
            self.global_groups: Groups = {}
        else:
            self.state, self.global_groups, opt_state = loaded
            self.server_opt.load_state_tensors(opt_state)
            if self.state.identity != identity:
                diff = sorted(k for k in identity if self.state.identity.get(k) != identity[k])
                raise ValueError(f"{self.run_dir} holds a different run: its {', '.join(diff)} "
                                 f"differ from these settings; use another --run-dir")
        if self.state.spec is None:
            self.state.spec = self.expect.state_spec()
        self.training_done = self.state.round_done >= settings.rounds
        self.registry = ClientRegistry(self.state.roster, clock, settings.liveness_timeout_s,
                                       JoinBounds.of(settings))
        self.epoch = self.registry.epoch

    # -- what updates look like (UpdateSpec's) ----------------------------------------------
    @property
    def spec(self) -> GroupsSpec:
        return self.expect.spec

    @property
    def names(self) -> tuple[str, ...]:
        return self.expect.names

    @property
    def template(self) -> Mapping[str, Any]:
        return self.expect.template

    @property
    def masked_spec(self) -> GroupsSpec:
        return self.expect.masked

    @property
    def _expected_spec(self) -> GroupsSpec:
        return self.expect.expected

    @property
    def limits(self) -> WireLimits:
        return self.expect.limits

    @property
    def sessions(self) -> dict[str, Session]:
        return self.registry.sessions

    # -- joins and liveness ---------------------------------------------------------------
    def join(self, client_id: str, protocol_version: int, shard_size: int, env_id: str,
             space: tuple[str, int, int], requested_index: int | None = None,
             expert_return: float | None = None) -> JoinResult:
        """Register a client (idempotent per client_id); returns its session and index."""
        check_join(protocol_version, client_id, shard_size, expert_return, env_id, space,
                   self.space)
        if expert_return is not None and self.settings.dp.enabled:
            expert_return = None  # a statistic of the demonstrations: not kept in a private run
        with self.cond:
            session = self.registry.join(client_id, shard_size, requested_index, expert_return)
            log.info("join", client_id=client_id, index=session.index, session=session.session_id)
            self._changed()
            nxt = self.round.number if self.round is not None else self.state.round_done + 1
            return JoinResult(session.session_id, session.index, nxt)

    def session_owner(self, session_id: str) -> str | None:
        """The client id a live session belongs to (None: unknown or left)."""
        with self.cond:
            return self.registry.owner(session_id)

    def _session(self, session_id: str) -> Session:
        return self.registry.session(session_id)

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
            s = self.registry.leave(session_id)
            if s is not None:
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
        return self.registry.active()

    # -- rounds ---------------------------------------------------------------------------
    def _evaluate_flag(self, r: int) -> bool:
        done = r - 1
        return done >= 1 and (done % self.settings.eval_every == 0 or done == self.settings.rounds)

    def open_round(self) -> int:
        """Open round round_done + 1 with the current global state; returns its number."""
        with self.cond:
            s = self.settings
            r = self.state.round_done + 1
            active = OpenRound.select({x.index for x in self._active()}, s.clients_per_round,
                                      s.seed, r)
            sizes = {e.index: e.shard_size for e in self.state.roster.values()}
            w = aggregation_weights(s.weighting, [sizes[i] for i in active]) if active else []
            now = self.clock()
            uploads = Uploads(self.limits, s.max_uploads_in_flight, s.upload_idle_s)
            self.round = OpenRound.open(r, active, w, self.global_groups, self.names, s.robust,
                                        s.chunk_size, now, s.round_deadline_s, uploads)
            if self.secure:
                self.round.secure = SecureRound.open(self.epoch, r, active, w, s.privacy,
                                                     s.secagg_timeout_s,
                                                     now + s.round_deadline_s, now)
            if s.dp.enabled:  # every round handed out counts, a retried one too (checkpointed now)
                for i in active:
                    self.state.dp_steps[str(i)] = self.state.dp_steps.get(str(i), 0) + s.local_steps
                self._checkpoint()
            log.info("round open", round=r, selected=active)
            self._changed(rounds=True)
            return r

    def round_complete(self) -> bool:
        """Whether the open round has every selected update or is past its deadline (under
        secure aggregation: whether its protocol is done or abandoned, after moving it on)."""
        if self.round is None:
            return False
        complete, moved = self.round.complete(self.clock())
        if moved:
            self._changed(rounds=True)  # the steps' long polls wait for it
        return complete

    def secagg_step(self, session_id: str, round_: int, request: StepRequest) -> StepReply:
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
                    return StepReply(abandoned=True, reason=f"round {round_} is over")
                return StepReply(ready=False, reason=NOT_OPEN)
            reply = rnd.secure.step(s.index + 1, request)
            if rnd.secure.advance(self.clock()):
                self._changed(rounds=True)
                if not reply.ready and not reply.abandoned:  # this step completed the phase
                    reply = rnd.secure.step(s.index + 1, request)
            return reply

    def close_round(self) -> dict[str, Any]:
        """Set the new global state from the arrived updates, checkpoint; returns the round's row.

        The aggregate is the round's (:meth:`OpenRound.result`): refused updates never reached
        its aggregators, and a round without updates keeps the model."""
        with self.cond:
            rnd = self.round
            if rnd is None:
                raise RuntimeError("no round is open")
            new, arrived = rnd.result(self.expect.template, self.settings.privacy)
            if new is not None:
                self.global_groups = self.server_opt.step(new, self.global_groups)
            missing = [i for i in rnd.selected if i not in arrived]
            blog = log.bind(round=rnd.number)
            if missing:
                blog.warning("round closed with missing updates", missing=missing,
                             arrived=sorted(arrived))
            row = rnd.row(self.settings.local_steps, arrived, missing, self.clock(),
                          self.expect.raw_bytes)
            ledger = privacy_ledger(self.settings, rnd.number,
                                    max(self.state.dp_steps.values(), default=0) or None)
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

    # -- checkpoints and the run's end --------------------------------------------------------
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
        opt = self.server_opt.state_tensors() if self.server_opt.config.active() else None
        save_checkpoint(self.run_dir, self.state, self.global_groups, opt)

    def finish(self) -> dict[str, Any]:
        """Write the last row with its evaluations, summary.json and reward.safetensors.

        The outputs are written before the checkpoint that marks the run finished: a server that
        dies in between resumes with training done and finishes again, instead of reporting a
        finished run that has no summary."""
        with self.cond:
            if self.state.pending is not None:
                self._finalize_pending()
            self.state.finished = True
            summary = summary_of(self.settings, self.state)
            reward = self.global_groups.get("reward")
            write_outputs(self.run_dir, summary, reward, self.settings, self.state.round_done,
                          self.space, self.state.run_id)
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
                    self._final_chunks = cut_payload(serialize_groups(self.global_groups),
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

    def sent(self, round_: int, nbytes: int) -> None:
        """The servicer sent a reply of ``nbytes`` carrying a chunk of round ``round_``'s model."""
        with self.cond:
            if self.round is not None and self.round.number == round_:
                self.round.wire_out += nbytes

    def ops_view(self) -> dict[str, Any]:
        """What an operator watches (the status page, /status.json, Prometheus), one consistent
        snapshot (:func:`~fmlirl.server.opsview.ops_snapshot`)."""
        with self.cond:
            return ops_snapshot(self.settings, self.state, self.registry, self.round, self.names,
                                self.training_done, self.updates_accepted, self.clock())

    # -- updates --------------------------------------------------------------------------
    def push(self, session_id: str, round_: int, nonce: str, chunk: ChunkLike,
             metrics: Mapping[str, float], num_local_steps: int,
             wire_bytes: int = 0) -> PushResult:
        """Take one chunk of an update (its plain fields: :class:`~fmlirl.common.wire.Chunk`);
        on the last, validate it and fold it into the round.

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
                asm = rnd.uploads.open(nonce, s.index, self.clock())
            # Only pushes (one at a time, under _pushing) touch an upload's Reassembler and its
            # pending bytes; the last chunk's SHA-256 of the whole payload runs here, outside cond.
            try:
                done = rnd.uploads.add(nonce, asm, chunk, wire_bytes)
            except WireError as e:
                if asm.next_index == 0:  # nothing buffered: the refused upload takes no slot
                    with self.cond:
                        rnd.uploads.drop(nonce)
                raise RefusedError(Code.INVALID_ARGUMENT, f"chunk {chunk.index}: {e}") from None
            if not done:
                return PushResult(asm.next_index, False)
            with self.cond:
                rnd.uploads.drop(nonce)
            # rnd.model is the round's own (global_groups is replaced, never changed, at a close)
            update = self.expect.validate(asm.result(), metrics, num_local_steps,
                                          self.settings.local_steps, rnd.model)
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
                still.wire_in += still.uploads.counted(nonce)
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
        if rnd is None:
            kind = "stale" if round_ <= self.state.round_done else "future"
            raise RefusedError(Code.FAILED_PRECONDITION, f"{kind} round {round_}: the open round "
                               "is None")
        rnd.check_push(s.index, round_)
        return s, rnd
