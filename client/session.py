"""A client's side of the protocol: calls with retries, rejoining, and the round loop.

Per round: WaitRound (long poll, one chunk per call) -> ``set_groups`` (nothing in round 1: every
client starts from its own initialisation) -> ``evaluate`` if the server asks, reported at once in
a Heartbeat with ``eval_round`` -> T local steps with a progress Heartbeat after each but the
last (and one from the :class:`Pacemaker` after every ``heartbeat_interval_s`` without a call) -> the
update's chunks with one nonce, retried with the same nonce. After the last round the server
answers WaitRound with ``finished`` and the final state: the client loads it, evaluates, reports
that (with ``final/*`` metrics) and leaves.
"""

from __future__ import annotations

import math
import random
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from typing import TypeVar

import grpc
import numpy as np
import torch
from pydantic import BaseModel

from fmlirl.client.security import ClientSecurity
from fmlirl.common.aggregation import Groups
from fmlirl.common.compression import CodecError, CompressionConfig, encode_groups_for_wire
from fmlirl.common.credentials import (
    CredentialsError,
    sign_as_site,
    site_certificate,
    verify_site_signature,
)
from fmlirl.common.grpc_options import client_channel_options
from fmlirl.common.logs import get_logger
from fmlirl.common.secagg import (
    MASKED,
    SHARE_BYTES,
    Advert,
    PrivacyConfig,
    SecAggClient,
    SecAggError,
    encode_update,
    split,
    threshold_of,
)
from fmlirl.common.shards import Shard, SpaceSpec
from fmlirl.common.wire import (
    PROTOCOL_VERSION,
    GroupsSpec,
    Reassembler,
    WireLimits,
    chunk_groups,
    deserialize_groups,
    group_spec,
)
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.dp import BudgetSpentError, DPConfig, PrivacyBudget
from fmlirl.irl.factory import federated_learner
from fmlirl.irl.learner import Learner, run_local_steps
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)
RETRY = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED,
         grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.ABORTED, grpc.StatusCode.CANCELLED)
"""Retried with backoff: the server is away, busy, or ended the call (CANCELLED: a server that
stops or sheds load cancels open calls; every call is safe to repeat: pushes carry a nonce)."""
FINAL_REPORT_GIVE_UP_S = 10.0
"""How long the final evaluation report is retried (the finished server lingers only briefly)."""
WAIT_MARGIN_S = 5.0
"""A WaitRound attempt may take its long-poll time plus this much before it is retried."""
HEARTBEAT_TIMEOUT_S = 10.0
"""Deadline of one Heartbeat attempt (a small message: a slow one means a broken path)."""
log = get_logger("fmlirl.client")


def finite_metrics(metrics: dict[str, float]) -> dict[str, float]:
    """The metrics without NaN/Inf values, which the server refuses (a learner may report NaN
    for a quantity it cannot compute; the update itself must not be lost for it)."""
    bad = sorted(k for k, v in metrics.items() if not math.isfinite(v))
    if bad:
        log.warning("non-finite metrics not sent", keys=bad[:10])
    return {k: float(v) for k, v in metrics.items() if k not in bad}


def _private(reply: pb.JoinReply) -> bool:
    """Whether the run protects the demonstrations with differential privacy (its learner
    settings' dp section; a reply this client cannot read counts as private)."""
    try:
        return LearnerConfig.model_validate_json(reply.learner_config_json).dp.enabled
    except ValueError:
        return True


def _run_setting(model: type[M], text: str, what: str) -> M:
    """A setting the join reply carries as JSON (empty: its defaults); :class:`ClientError` for
    one this client does not know."""
    try:
        return model.model_validate_json(text) if text else model()
    except ValueError as e:  # pydantic's ValidationError is a ValueError
        raise ClientError(f"the server's {what} setting is not one this client knows "
                          f"({text[:200]!r}): {e}") from None


class NoisySteps:
    """The noisy reward steps this client's demonstrations have been through (under DP every
    local step of ML-IRL is one), counted as they are taken, whatever the round number: a round
    retried after a rejoin or a server's resume is counted again, since its steps live on in the
    learner (its optimiser state, its replay buffer). With a :class:`PrivacyBudget` (``fml-client
    --max-epsilon``) a round's steps are charged to it before they are taken (what a crash
    leaves counted is never less than what was taken) and refused beyond it."""

    def __init__(self, dp: DPConfig | None = None, budget: PrivacyBudget | None = None) -> None:
        self.dp, self.budget = dp or DPConfig(), budget
        self.taken = 0

    def admit(self, steps: int) -> None:
        """:class:`BudgetSpentError` if ``steps`` more steps would go beyond the budget."""
        if self.budget is not None:
            self.budget.check(self.dp, steps)

    @contextmanager
    def count(self, learner: Learner, steps: int) -> Iterator[None]:
        """Around ``steps`` local steps of ``learner``: charge them, then count those taken."""
        if not self.dp.enabled:
            yield
            return
        if self.budget is not None:
            self.budget.charge(self.dp, steps)
        before = learner.steps
        try:
            yield
        finally:
            taken = learner.steps - before
            self.taken += taken
            if self.budget is not None and taken != steps:
                self.budget.charge(self.dp, taken - steps)


class RejoinError(Exception):
    """The server does not know our session (it restarted, or dropped us): join again."""


class ClientError(RuntimeError):
    """The server refused us for good, or stayed unreachable too long."""


@dataclass(frozen=True)
class Backoff:
    """Exponential backoff with full jitter."""

    base_s: float = 0.2
    cap_s: float = 5.0
    give_up_s: float = 120.0

    def delay(self, attempt: int, rng: random.Random) -> float:
        return rng.uniform(0, min(self.cap_s, self.base_s * 2 ** attempt))


class Session:
    """One client process's connection to the server."""

    def __init__(self, target: str, client_id: str, shard: Shard, space: SpaceSpec,
                 index: int | None = None, backoff: Backoff | None = None,
                 limits: WireLimits | None = None, rpc_timeout_s: float = 30.0,
                 security: ClientSecurity | None = None) -> None:
        self.target, self.client_id, self.shard, self.space = target, client_id, shard, space
        self.requested_index = index
        self.backoff = backoff or Backoff()
        self.limits = limits or WireLimits()
        self.rpc_timeout_s = rpc_timeout_s
        self.rng = random.Random()
        self.security = security or ClientSecurity(insecure=True)
        self.md = self.security.metadata()
        creds = self.security.channel_credentials()
        options = client_channel_options()
        if self.security.server_name:
            options = [*options, ("grpc.ssl_target_name_override", self.security.server_name)]
        self.channel = (grpc.insecure_channel(target, options=options) if creds is None
                        else grpc.secure_channel(target, creds, options=options))
        self.stub = pb_grpc.FederationStub(self.channel)
        self.session_id = ""
        self.join_reply = pb.JoinReply()
        self.compression = CompressionConfig()
        self.privacy = PrivacyConfig()
        self.clip_norm = 0.0
        self.noisy = NoisySteps()
        """The noisy steps taken (and the client's own budget, if it has one): run_client."""
        self.last_answer = time.monotonic()
        """When the server last answered a call of ours (any call renews the session's liveness:
        the :class:`Pacemaker` beats only after ``heartbeat_interval_s`` of silence)."""

    def close(self) -> None:
        self.channel.close()

    def call(self, fn: Callable[[], T], give_up_s: float | None = None) -> T:
        """``fn()`` retried with backoff while the server is unreachable; NOT_FOUND -> RejoinError."""
        give_up = self.backoff.give_up_s if give_up_s is None else give_up_s
        start: float | None = None  # the give-up clock runs from the first failure
        attempt = 0
        while True:
            try:
                result = fn()
                self.last_answer = time.monotonic()
                return result
            except grpc.RpcError as e:
                code = e.code()
                if code == grpc.StatusCode.NOT_FOUND:
                    raise RejoinError(e.details()) from None
                now = time.monotonic()
                start = now if start is None else start
                if code not in RETRY or now - start > give_up:
                    raise
                delay = self.backoff.delay(attempt, self.rng)
                log.info("retry", code=code.name, delay_s=round(delay, 3))
                time.sleep(delay)
                attempt += 1

    def join(self) -> pb.JoinReply:
        sp = self.space
        req = pb.JoinRequest(client_id=self.client_id, protocol_version=PROTOCOL_VERSION,
                             shard_size=self.shard.num_trajectories, env_id=sp.env_id,
                             space=pb.SpaceSpec(kind=sp.kind, obs_dim=sp.obs_dim, act_dim=sp.act_dim))
        if self.requested_index is not None:
            req.requested_index = self.requested_index
        reply = self.call(lambda: self.stub.Join(req, timeout=self.rpc_timeout_s, metadata=self.md))
        # The shard's mean return is a statistic of the demonstrations: it is sent (joining
        # again, which is idempotent) only once the reply says the run is not differentially
        # private.
        mean_return = self.shard.meta.get("mean_return")
        if isinstance(mean_return, int | float) and not _private(reply):
            req.expert_return = float(mean_return)
            req.requested_index = reply.client_index
            reply = self.call(lambda: self.stub.Join(req, timeout=self.rpc_timeout_s,
                                                     metadata=self.md))
        self.compression = _run_setting(CompressionConfig, reply.compression_json, "compression")
        self.privacy = _run_setting(PrivacyConfig, reply.privacy_json, "privacy")
        self.clip_norm = reply.clip_norm
        self.session_id = reply.session_id
        self.requested_index = reply.client_index  # a rejoin keeps the same seed slot
        self.join_reply = reply
        log.info("joined", client_id=self.client_id, index=reply.client_index,
                 round=reply.current_round)
        return reply

    def fetch(self, round_: int, spec: GroupsSpec | None,
              wait_ms: int = 5000) -> tuple[pb.RoundChunk, Groups]:
        """The global state of round ``round_`` or later: its first chunk's header and the groups."""
        while True:
            asm = Reassembler(self.limits)
            head: pb.RoundChunk | None = None
            index, want = 0, round_
            while True:
                req = pb.WaitRoundRequest(session_id=self.session_id, round=want, chunk_index=index,
                                          wait_timeout_ms=wait_ms)
                rc: pb.RoundChunk = self.call(partial(self.stub.WaitRound, req, metadata=self.md,
                                                      timeout=wait_ms / 1000 + WAIT_MARGIN_S))
                if not rc.ready:
                    break
                head = head or rc
                want = rc.round
                if asm.add(rc.chunk):
                    groups = deserialize_groups(asm.result(), self.limits,
                                                spec if asm.result() else None)
                    return head, groups
                index = asm.next_index
            if head is not None:
                log.info("round moved on while fetching", reason=rc.reason)

    def push(self, round_: int, groups: Groups, metrics: dict[str, float], steps: int,
             reference: Groups | None = None) -> bool:
        """Upload one update, retrying with the same nonce; False if the server refused it.

        ``reference`` is the round's global model as fetched (empty in the first round): under
        the run's compression each group travels as its coded delta from it."""
        metrics = finite_metrics(metrics)
        if self.compression.active():
            try:
                groups = encode_groups_for_wire(groups, self.compression, reference)
            except CodecError as e:
                raise ClientError(f"round {round_}: the update cannot travel under the run's "
                                  f"compression ({self.compression.model_dump_json()}): {e}") from None
        chunks = chunk_groups(groups, self.join_reply.chunk_size or (1 << 20))
        nonce = uuid.uuid4().hex
        i = 0
        while i < len(chunks):
            last = i == len(chunks) - 1
            msg = pb.UpdateChunk(session_id=self.session_id, round=round_, nonce=nonce,
                                 chunk=chunks[i], metrics=metrics if last else {},
                                 num_local_steps=steps if last else 0)
            try:
                reply: pb.PushReply = self.call(partial(self.stub.PushUpdate, msg, metadata=self.md,
                                                        timeout=self.rpc_timeout_s))
            except grpc.RpcError as e:
                if e.code() in (grpc.StatusCode.FAILED_PRECONDITION,
                                grpc.StatusCode.INVALID_ARGUMENT):
                    log.warning("update refused", round=round_, reason=e.details())
                    return False
                raise
            if reply.complete:
                return True
            i = reply.next_chunk_index
        return True

    def secagg(self, req: pb.SecAggRequest, wait_ms: int = 5000) -> pb.SecAggReply:
        """One secure-aggregation step, asked again (the same request: a duplicate for the
        server) until the server has what the next step needs or says the round is lost to us."""
        req.session_id, req.wait_timeout_ms = self.session_id, wait_ms
        while True:
            reply: pb.SecAggReply = self.call(partial(self.stub.SecAgg, req, metadata=self.md,
                                                      timeout=wait_ms / 1000 + WAIT_MARGIN_S))
            if reply.ready or reply.abandoned:
                return reply

    def heartbeat(self, round_: int, k: int, steps: int, env_steps: int,
                  metrics: dict[str, float] | None = None, eval_round: int = 0,
                  give_up_s: float | None = None) -> pb.HeartbeatReply:
        req = pb.HeartbeatRequest(session_id=self.session_id, round=round_, local_step=k,
                                  local_steps=steps, env_steps=env_steps,
                                  metrics=finite_metrics(metrics or {}),
                                  eval_round=eval_round)
        return self.call(lambda: self.stub.Heartbeat(req, timeout=HEARTBEAT_TIMEOUT_S, metadata=self.md),
                         give_up_s)

    def leave(self, reason: str = "done") -> bool:
        """Tell the server this site is gone; False when the server did not answer in 5 s."""
        try:
            self.stub.Leave(pb.LeaveRequest(session_id=self.session_id, reason=reason), timeout=5,
                           metadata=self.md)
        except grpc.RpcError as e:
            log.info("leave failed", code=e.code().name)
            return False
        return True


class Pacemaker:
    """Heartbeats from a background thread while local steps run, whenever the client has been
    silent for the server's interval (``JoinReply.heartbeat_interval_s``), so one step longer
    than the server's liveness timeout does not make a healthy client look dead. A beat carries
    the latest ``progress``; any call the server answered (the training loop's progress
    heartbeats included) counts as one, so no beat is sent on top of them. A failed beat is only
    logged: the next one, or the push, finds out what is wrong."""

    def __init__(self, session: Session, round_: int, steps: int, interval_s: float) -> None:
        self.session, self.round, self.steps = session, round_, steps
        self.interval_s = interval_s if interval_s > 0 else 10.0
        self.progress = (0, 0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fml-heartbeat", daemon=True)

    def _run(self) -> None:
        tried = 0.0  # a failed beat is tried again an interval later, not at once
        while True:
            wait = max(self.session.last_answer, tried) + self.interval_s - time.monotonic()
            if wait > 0:
                if self._stop.wait(wait):
                    return
                continue
            if self._stop.is_set():
                return
            tried = time.monotonic()
            k, env_steps = self.progress
            try:
                self.session.heartbeat(self.round, k, self.steps, env_steps, give_up_s=0.0)
            except (grpc.RpcError, RejoinError) as e:
                log.info("timed heartbeat failed", error=str(e)[:200])

    def __enter__(self) -> Pacemaker:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def run_client(session: Session, env_id: str, seed: int | None = None,
               budget: PrivacyBudget | None = None) -> int:
    """Join and take part in rounds until the run is finished; returns the exit status.

    ``seed``, when given, must equal the server's run seed (a guard, never an override).
    ``budget`` is this client's own (``--max-epsilon``): a run whose settings would spend more
    (no DP, a declared target beyond it, a round that does not fit) is refused at join, and the
    client leaves the run before the round that would go beyond it (:class:`ClientError`).
    """
    reply = session.join()
    if seed is not None and seed != reply.seed:
        raise ClientError(f"the server's run seed is {reply.seed}, not {seed}")
    index = reply.client_index
    config = LearnerConfig.model_validate_json(reply.learner_config_json)
    session.noisy = NoisySteps(config.dp, budget)
    try:
        if budget is not None:
            _admit_run(session, budget, config.dp, reply.local_steps)
        return _rounds(session, env_id, config, reply, index)
    except BudgetSpentError as e:
        session.leave()
        raise ClientError(f"this client's privacy budget: {e}") from None
    finally:
        if config.dp.enabled:
            log.info("noisy reward steps taken", steps=session.noisy.taken,
                     ledger=None if budget is None else str(budget.path))


def _admit_run(session: Session, budget: PrivacyBudget, dp: DPConfig, local_steps: int) -> None:
    """Refuse (:class:`BudgetSpentError`) a run that cannot keep within this client's budget:
    no noise, a target the server declares beyond it, or not even one round that fits."""
    target = session.privacy.dp_epsilon
    if target > budget.state.max_epsilon:
        raise BudgetSpentError(f"the run declares a target of epsilon {target:g} (delta "
                               f"{session.privacy.dp_delta:g}), beyond --max-epsilon "
                               f"{budget.state.max_epsilon:g}")
    eps = budget.check(dp, max(local_steps, 1))
    log.info("privacy budget", spent=round(budget.epsilon(), 4), after_a_round=round(eps, 4),
             max_epsilon=budget.state.max_epsilon, delta=budget.state.delta)


def _rounds(session: Session, env_id: str, config: LearnerConfig, reply: pb.JoinReply,
            index: int) -> int:
    """The rounds of :func:`run_client`, rejoining when the server asks."""
    # Client `index` of `fml simulate`: own env/noise seed, the run's common initialisation.
    learner = federated_learner(env_id, [session.shard], config, int(reply.seed), index)
    names = list(reply.groups)
    spec: GroupsSpec | None = group_spec(learner.get_groups(names)) if names else None
    want = reply.current_round
    while True:
        try:
            want = _one_round(session, learner, names, spec, want)
        except RejoinError as e:
            log.info("rejoining", reason=str(e))
            reply = session.join()
            if reply.client_index != index:
                raise ClientError(f"the server moved us from index {index} to "
                                  f"{reply.client_index}") from None
            want = reply.current_round
            continue
        if want < 0:
            return 0


def _one_round(session: Session, learner: Learner, names: list[str],
               spec: GroupsSpec | None, want: int) -> int:
    """One WaitRound..push cycle; returns the next round to ask for (-1: finished)."""
    head, groups = session.fetch(want, spec)
    r = head.round
    blog = log.bind(round=r, client_id=session.client_id)
    if groups:
        learner.set_groups(groups)
    env_steps = learner.env_steps
    if head.evaluate or head.finished:
        metrics = learner.evaluate()
        if head.finished:
            metrics["final/random_return"] = learner.random_return()
            metrics["final/env_steps"] = float(env_steps)
        if not head.finished:
            session.heartbeat(r, 0, 0, env_steps, metrics, eval_round=r - 1)
        else:  # the server may already be gone if we were slower than its grace period
            try:
                session.heartbeat(r, 0, 0, env_steps, metrics, eval_round=r - 1,
                                  give_up_s=FINAL_REPORT_GIVE_UP_S)
            except grpc.RpcError as e:
                blog.warning("final evaluation not delivered", code=e.code().name)
    if head.finished:
        blog.info("run finished")
        session.leave()
        return -1
    if not head.selected:
        return r + 1
    session.noisy.admit(head.local_steps)  # before any step of the round (secure ones included)
    if session.privacy.secure_aggregation:
        _secure_round(session, learner, names, head, groups)
        return r + 1
    means = _train(session, learner, r, head.local_steps)
    ok = session.push(r, learner.get_groups(names) if names else {}, means, head.local_steps,
                      reference=groups)
    blog.info("pushed", counted=ok)
    return r + 1


def _train(session: Session, learner: Learner, r: int, steps: int) -> dict[str, float]:
    """The round's T local steps, with a progress heartbeat after each but the last (the push
    follows it at once, and counts as one); the steps' mean metrics."""
    log.info("training", round=r, client_id=session.client_id, local_steps=steps)
    noisy = getattr(session, "noisy", None) or NoisySteps()  # (a test's stand-in session)
    with noisy.count(learner, steps), \
            Pacemaker(session, r, steps, session.join_reply.heartbeat_interval_s) as pace:
        def progress(k: int) -> None:
            pace.progress = (k, learner.env_steps)
            if k < steps:
                session.heartbeat(r, k, steps, learner.env_steps)

        return run_local_steps(learner, steps, after_step=progress)


class SecureStep:
    """One selected client's secure aggregation of one round (common/secagg.py), step by step:
    :meth:`share` (keys, then shares: right after the round is fetched, when everyone is
    online), :meth:`push` (the masked update, after the local steps) and :meth:`reveal` (the
    shares the server needs to unmask the survivors' sum). Each returns False where the server
    says the round goes on without this client (it missed a step's deadline, or the round was
    abandoned), or a peer's share does not decrypt: the rest of the round is then skipped."""

    def __init__(self, session: Session, head: pb.RoundChunk) -> None:
        self.session, self.round = session, head.round
        self.local_steps = head.local_steps
        self.me = session.join_reply.client_index + 1
        self.sa = SecAggClient(self.me, bytes(head.secagg_context), threshold=0)
        self.weight = 0
        self.ciphertexts: dict[int, bytes] = {}
        self.log = log.bind(round=head.round, client_id=session.client_id)

    def _lost(self, step: str, reason: str) -> bool:
        self.log.warning("secure aggregation goes on without us", step=step, reason=reason)
        return False

    def advert(self) -> pb.SecAggKeys:
        """This site's keys for the round, signed with its long-term credential (its TLS client
        certificate's key) when it has one."""
        sa, sec = self.sa, self.session.security
        mine = Advert(self.me, sa.c.public, sa.s.public, self.session.client_id)
        keys = pb.SecAggKeys(index=mine.index, c_public=mine.c_public, s_public=mine.s_public,
                             client_id=mine.client_id)
        if sec.cert_chain is not None and sec.private_key is not None:
            try:
                keys.certificate = site_certificate(sec.cert_chain)
                keys.signature = sign_as_site(sec.private_key, mine.message(sa.context))
            except CredentialsError as e:
                raise ClientError(f"secure aggregation: cannot sign this site's keys: {e}") from None
        return keys

    def check_adverts(self, adverts: dict[int, Advert]) -> None:
        """Refuse the neighbours' keys unless each is usable and, when signed (always, for a site
        that signs its own), signed by a certificate the run's CA issued to the site it names,
        no site twice (:class:`SecAggError` or :class:`CredentialsError` naming the site)."""
        sec, seen = self.session.security, {self.session.client_id}
        signs = sec.cert_chain is not None and sec.private_key is not None
        for j, a in sorted(adverts.items()):
            a.check_keys()
            if not (signs or a.signature or a.certificate):
                continue  # a run without client certificates: nothing to check them against
            verify_site_signature(a.certificate, a.signature, a.message(self.sa.context),
                                  a.client_id, sec.root_ca)
            if a.client_id in seen:
                raise SecAggError(f"site {a.client_id!r} (id {j}) is in the round twice")
            seen.add(a.client_id)

    def share(self) -> bool:
        r, sa = self.round, self.sa
        adv = self.session.secagg(pb.SecAggRequest(round=r, step=pb.SECAGG_ADVERTISE,
                                                   keys=self.advert()))
        if adv.abandoned:
            return self._lost("advertise", adv.reason)
        sa.threshold, self.weight = adv.threshold, int(adv.weight)
        adverts = {k.index: Advert(k.index, bytes(k.c_public), bytes(k.s_public), k.client_id,
                                   bytes(k.certificate), bytes(k.signature))
                   for k in adv.neighbours}
        least = threshold_of(self.session.privacy, len(adverts) + 1)
        try:
            if sa.threshold < least:
                raise SecAggError(f"a threshold of {sa.threshold}, the run's is {least}")
            self.check_adverts(adverts)
            shares = sa.make_shares(adverts, sorted(adverts))
        except (SecAggError, CredentialsError) as e:
            return self._lost("advertise", f"the server's keys for the round are refused: {e}")
        sh = self.session.secagg(pb.SecAggRequest(
            round=r, step=pb.SECAGG_SHARE,
            ciphertexts=[pb.SecAggCiphertext(peer=j, data=d)
                         for j, d in sorted(shares.ciphertexts.items())],
            tags=[pb.SecAggTag(holder=j, kind=k, digest=d)
                  for (j, k), d in sorted(shares.tags.items())]))
        if sh.abandoned:
            return self._lost("share", sh.reason)
        self.ciphertexts = {c.peer: bytes(c.data) for c in sh.ciphertexts}
        return True

    def masked(self, groups: Groups, names: list[str], reference: Groups | None) -> Groups:
        """The update as it travels: each group's floating coordinates as one masked int64
        vector ``#masked`` (the weighted delta from ``reference`` in fixed point, masked), its
        integer tensors in the clear. Raises :class:`ClientError` for an update the run's
        encoding cannot carry (a coordinate beyond ``privacy.secagg_clip``) and
        :class:`SecAggError` for a neighbour's share that does not decrypt."""
        s = self.session
        try:
            coded = encode_update(groups, names, reference or None, self.weight, s.privacy,
                                  s.clip_norm)
        except SecAggError as e:
            raise ClientError(f"round {self.round}: the update cannot be securely aggregated: "
                              f"{e}") from None
        vec = self.sa.masked_input(np.concatenate([coded[g] for g in names]), self.ciphertexts)
        parts = split(vec, {g: coded[g].size for g in names})
        return {g: {MASKED: torch.from_numpy(parts[g].view(np.int64).copy()),
                    **{k: t for k, t in groups[g].items() if not t.is_floating_point()}}
                for g in names}

    def push(self, groups: Groups, names: list[str], reference: Groups | None,
             metrics: dict[str, float]) -> bool:
        try:
            wire = self.masked(groups, names, reference)
        except SecAggError as e:  # a neighbour's share did not decrypt: we cannot mask with it
            return self._lost("push", str(e))
        if not self.session.push(self.round, wire, metrics, self.local_steps):
            return self._lost("push", "the masked update was refused")
        return True

    def reveal(self) -> bool:
        r = self.round
        poll = self.session.secagg(pb.SecAggRequest(round=r, step=pb.SECAGG_REVEAL, poll=True))
        if poll.abandoned:
            return self._lost("reveal", poll.reason)
        try:
            rev = self.sa.reveal(list(poll.survivors))
        except SecAggError as e:
            return self._lost("reveal", str(e))

        def values(shares: dict[int, int]) -> list[pb.SecAggShareValue]:
            return [pb.SecAggShareValue(owner=o, value=v.to_bytes(SHARE_BYTES, "big"))
                    for o, v in sorted(shares.items())]

        done = self.session.secagg(pb.SecAggRequest(
            round=r, step=pb.SECAGG_REVEAL, b_shares=values(rev.b_shares),
            s_shares=values(rev.s_shares)))
        return not done.abandoned or self._lost("reveal", done.reason)


def _secure_round(session: Session, learner: Learner, names: list[str], head: pb.RoundChunk,
                  reference: Groups) -> None:
    """A selected client's round under secure aggregation: keys and shares, the local steps,
    the masked update, the reveal (:class:`SecureStep`)."""
    step = SecureStep(session, head)
    if not step.share():
        return
    means = _train(session, learner, head.round, head.local_steps)
    if step.push(learner.get_groups(names), names, reference, means) and step.reveal():
        step.log.info("pushed", secure=True)
