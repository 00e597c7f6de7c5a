"""Secure aggregation over the network (``privacy.secure_aggregation``): a live server in this
process and clients speaking the real protocol (``SecureStep``, what ``fml-client`` runs), one
thread each. The server sees masked vectors that look uniform; only the survivors' sum decodes,
to the plain mean; a round survives clients that drop after sharing or after masking; hostile
steps are refused with their status and never reach the global model."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
import torch

from fmlirl.client.session import SecureStep, Session, run_client
from fmlirl.common.aggregation import Groups, aggregate
from fmlirl.common.grpc_options import client_channel_options
from fmlirl.common.secagg import (
    MASKED,
    Advert,
    PrivacyConfig,
    SecAggClient,
    SecAggServer,
    Shares,
)
from fmlirl.common.secagg_maths import SHARE_BYTES, FixedPoint
from fmlirl.common.shards import Shard, bundled_shards, load_shard
from fmlirl.common.tensors import load_tensors
from fmlirl.common.wire import chunk_groups
from fmlirl.irl.config import RunSettings
from fmlirl.irl.federation import simulate
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server import gate
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.service import ServerHandle, start_server
from tests.server.conftest import Grid

RESOLUTION = 2.0 ** -24
"""The default encoding's step (privacy.secagg_frac_bits = 24)."""


@dataclass
class Live:
    c: Coordinator
    handle: ServerHandle
    target: str
    shard: Shard
    inputs: list[tuple[int, np.ndarray]]
    """Every masked vector the server's protocol took, as it arrived."""

    def session(self, i: int) -> Session:
        s = Session(self.target, f"client{i}", self.shard, self.c.space, i)
        # Its own connection, as a client process has: channels of one process share one by
        # default, and the server would take them for one peer (one upload at a time).
        s.channel.close()
        s.channel = grpc.insecure_channel(self.target, options=[
            *client_channel_options(), ("grpc.use_local_subchannel_pool", 1)])
        s.stub = pb_grpc.FederationStub(s.channel)
        s.join()
        return s


@pytest.fixture
def live(tmp_path: Path, grid: Grid, monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., Live]]:
    made: list[tuple[ServerHandle, threading.Event]] = []
    inputs: list[tuple[int, np.ndarray]] = []
    take = SecAggServer.add_input

    def recording(self: SecAggServer, index: int, y: np.ndarray) -> None:
        inputs.append((index, np.array(y, copy=True)))
        take(self, index, y)

    monkeypatch.setattr(SecAggServer, "add_input", recording)

    def start(clients: int, **kw: Any) -> Live:
        settings = grid.settings(tmp_path, **{
            "privacy": {"secure_aggregation": True}, "min_clients": clients, "rounds": 1,
            "final_grace_s": 0.5, "max_calls_per_peer": 4096, "secagg_timeout_s": 5.0, **kw})
        c = Coordinator(settings, grid.space)
        handle, port = start_server(c, settings.learner_json(), "127.0.0.1", 0)
        stop = threading.Event()
        threading.Thread(target=c.run, args=(stop,), daemon=True).start()
        made.append((handle, stop))
        return Live(c, handle, f"127.0.0.1:{port}", load_shard(grid.shard, grid.space), inputs)

    yield start
    for handle, stop in made:
        stop.set()
        handle.stop(0).wait(10)


def fake_update(c: Coordinator, i: int) -> Groups:
    """Client i's update: the run's groups, random values (as far from each other as updates)."""
    g = torch.Generator().manual_seed(100 + i)
    return {name: {n: torch.randn(tuple(sh), generator=g, dtype=torch.float64).to(d)
                   for n, (d, sh) in spec.items()} for name, spec in c.template.items()}


def play(live: Live, i: int, session: Session, drop: str = "", out: dict[str, bool] | None = None,
         tamper: Callable[[SecureStep], None] | None = None) -> None:
    """One client's secure round with ``fake_update``; ``drop`` ends it after that step;
    ``out`` gets whether each step went through."""
    out = {} if out is None else out
    head, reference = session.fetch(1, None)
    step = SecureStep(session, head)
    if tamper is not None:
        tamper(step)
    out["share"] = step.share()
    if not out["share"] or drop == "share":
        return
    names = list(live.c.names)
    out["push"] = step.push(fake_update(live.c, i), names, reference, {"irl/reward_gap": 1.0})
    if out["push"] and drop != "push":
        out["reveal"] = step.reveal()


def run_round(live: Live, n: int, drops: dict[int, str] | None = None,
              extra: Callable[[int], dict[str, Any]] | None = None) -> list[Session]:
    """Round 1 with ``n`` clients playing it (``extra(i)``: more arguments of client i's
    :func:`play`), until the server has closed it."""
    sessions = [live.session(i) for i in range(n)]
    threads = [threading.Thread(target=play, args=(live, i, s, (drops or {}).get(i, "")),
                                kwargs=extra(i) if extra else {})
               for i, s in enumerate(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    end = time.monotonic() + 30
    while live.c.state.round_done < 1 and time.monotonic() < end:
        time.sleep(0.05)
    assert live.c.state.round_done == 1
    return sessions


def plain_mean(c: Coordinator, clients: Sequence[int]) -> Groups:
    return aggregate([fake_update(c, i) for i in clients], [1.0] * len(clients), list(c.names))


def max_diff(a: Groups, b: Groups) -> float:
    return max(float((a[g][n] - b[g][n]).abs().max()) for g in a for n in a[g])


def row(c: Coordinator) -> dict[str, Any]:
    assert c.state.pending is not None or c.state.history
    return c.state.pending or c.state.history[-1]


def test_server_sees_uniform_noise_and_only_the_sum_decodes(live: Callable[..., Live]) -> None:
    lv = live(3)
    run_round(lv, 3)
    assert max_diff(lv.c.global_groups, plain_mean(lv.c, [0, 1, 2])) <= RESOLUTION
    assert row(lv.c)["secagg"]["survivors"] == [0, 1, 2]
    assert len(lv.inputs) == 3
    fp = FixedPoint(PrivacyConfig().secagg_clip)
    for _, y in lv.inputs:
        # What one client sends is statistically uniform in Z_2^64: every bit is set in about
        # half of the words, the bytes fill all 256 values evenly (chi-square, 255 degrees of
        # freedom: 99.99% of uniform draws stay below 360) ...
        bits = (y[:, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)
        assert np.abs(bits.mean(axis=0) - 0.5).max() < 5 * 0.5 / np.sqrt(y.size)
        counts = np.bincount(y.view(np.uint8), minlength=256)
        expect = y.size * 8 / 256
        assert float(((counts - expect) ** 2 / expect).sum()) < 360
        # ... and decodes to nothing like an update: values spread over the whole range,
        # almost none within the clip that every real coordinate respects.
        assert float(np.mean(np.abs(fp.decode(y)) <= fp.clip)) < 0.01
    # The sum of the three, and only that, decodes (less the self masks, which the server
    # removed with the revealed seeds): checked by the aggregate above.


def test_run_client_over_the_network_equals_simulate(live: Callable[..., Live], grid: Grid,
                                                     tmp_path: Path) -> None:
    """fml-client's own loop (learners, 2 rounds of 2 local steps, weights by demonstration
    count): the network's reward is simulate's under secure aggregation, bit for bit (the
    masks cancel exactly), and the plain run's to the encoding's resolution."""
    base = {"env": grid.env, "rounds": 2, "local_steps": 2, "weighting": "demos"}
    lv = live(3, **base)
    shards = [load_shard(p, grid.space) for p in bundled_shards(grid.env)]
    codes: list[int] = []
    sessions = [Session(lv.target, f"client{i}", s, grid.space, i) for i, s in enumerate(shards)]
    threads = [threading.Thread(target=lambda s=s: codes.append(run_client(s, grid.env)))
               for s in sessions]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert codes == [0, 0, 0]
    end = time.monotonic() + 30
    while not lv.c.state.finished and time.monotonic() < end:
        time.sleep(0.05)
    got = lv.c.global_groups
    secure = RunSettings.model_validate({**base, "privacy": {"secure_aggregation": True}})
    simulate(secure, shards, tmp_path / "sim", progress=False)
    simulate(RunSettings.model_validate(base), shards, tmp_path / "plain", progress=False)
    sim = {"reward": load_tensors(tmp_path / "sim" / "reward.safetensors")}
    plain = {"reward": load_tensors(tmp_path / "plain" / "reward.safetensors")}
    mine = {"reward": got["reward"]}
    assert max_diff(mine, sim) == 0.0
    assert 0 < max_diff(mine, plain) <= 4 * RESOLUTION
    rows = lv.c.state.history
    assert [r["secagg"]["survivors"] for r in rows] == [[0, 1, 2], [0, 1, 2]]
    # The wire carried masked words, 8 bytes a coordinate, never a float tensor of an update.
    assert all(set(ts) == {MASKED} for ts in rows[0]["received"]["groups"].values())


@pytest.mark.parametrize("drop", ["share", "push"])
def test_ten_clients_three_dropped(live: Callable[..., Live], drop: str) -> None:
    """N = 10 with SecAgg+'s sparse graph (6 neighbours): 3 clients drop after sending their
    shares (their masked updates never arrive: the aggregate is the mean of the 7 survivors, the
    masks they shared removed with their reconstructed keys), or after their masked updates
    (they never reveal: all 10 are in, their self masks rebuilt from the others' shares)."""
    lv = live(10, privacy={"secure_aggregation": True, "secagg_neighbours": 6},
              round_deadline_s=8.0)
    dropped = {3: drop, 5: drop, 8: drop}
    run_round(lv, 10, dropped)
    r = row(lv.c)["secagg"]
    survivors = [i for i in range(10) if i not in dropped] if drop == "share" else list(range(10))
    assert r["survivors"] == survivors and r["shared"] == list(range(10))
    assert "abandoned" not in r
    assert max_diff(lv.c.global_groups, plain_mean(lv.c, survivors)) <= RESOLUTION


def test_too_many_dropouts_abandon_the_round_and_keep_the_model(live: Callable[..., Live]) -> None:
    lv = live(3, round_deadline_s=4.0)
    before = {g: {n: t.clone() for n, t in ts.items()} for g, ts in lv.c.global_groups.items()}
    run_round(lv, 3, {1: "share", 2: "share"})
    r = row(lv.c)
    assert "sent a masked update" in r["secagg"]["abandoned"]
    assert r["updates"] == 0
    assert lv.c.global_groups == before == {}  # round 1: still no model


def _code(fn: Callable[[], Any]) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as e:
        fn()
    return e.value.code()


def test_hostile_steps_are_refused_and_the_round_stays_correct(
        live: Callable[..., Live], monkeypatch: pytest.MonkeyPatch) -> None:
    """Client 0 is hostile: at each step it first sends what it must not (statuses checked),
    then plays honestly; clients 1 and 2 are honest. Client 3 advertises keys but never shares
    (so its masked update is refused). The aggregate is the plain mean of 0, 1, 2."""
    # Without authentication refusals count per host, and every client here is 127.0.0.1: keep
    # the hostile one's refusals from putting the honest ones in the penalty box.
    monkeypatch.setattr(gate, "JUNK_STRIKES", 1000)
    lv = live(4, secagg_timeout_s=6.0)
    sessions = [lv.session(i) for i in range(4)]
    bad = sessions[0]
    stub, md, sid = bad.stub, bad.md, bad.session_id

    def secagg(**kw: Any) -> pb.SecAggReply:
        return stub.SecAgg(pb.SecAggRequest(session_id=sid, round=1, wait_timeout_ms=0, **kw),
                           metadata=md, timeout=10)

    honest = [threading.Thread(target=play, args=(lv, i, sessions[i])) for i in (1, 2)]
    for t in honest:
        t.start()
    head, _ = bad.fetch(1, None)
    sa = SecAggClient(1, bytes(head.secagg_context), 0)
    keys = pb.SecAggKeys(index=1, c_public=sa.c.public, s_public=sa.s.public)
    assert _code(lambda: secagg(step=pb.SECAGG_ADVERTISE, keys=pb.SecAggKeys(
        index=2, c_public=sa.c.public, s_public=sa.s.public))) == grpc.StatusCode.INVALID_ARGUMENT
    assert _code(lambda: secagg(step=pb.SECAGG_ADVERTISE, keys=pb.SecAggKeys(
        index=1, c_public=b"x" * 31, s_public=sa.s.public))) == grpc.StatusCode.INVALID_ARGUMENT
    assert _code(lambda: secagg(step=99)) == grpc.StatusCode.INVALID_ARGUMENT
    # Client 3 advertises and then goes quiet.
    idle_head, _ = sessions[3].fetch(1, None)
    idle = SecAggClient(4, bytes(idle_head.secagg_context), 0)
    sessions[3].stub.SecAgg(pb.SecAggRequest(
        session_id=sessions[3].session_id, round=1, step=pb.SECAGG_ADVERTISE,
        keys=pb.SecAggKeys(index=4, c_public=idle.c.public, s_public=idle.s.public)),
        metadata=sessions[3].md, timeout=10)
    adv = bad.secagg(pb.SecAggRequest(round=1, step=pb.SECAGG_ADVERTISE, keys=keys))
    assert adv.ready and adv.threshold >= 2
    other = SecAggClient(1, bytes(head.secagg_context), 0)
    assert _code(lambda: secagg(step=pb.SECAGG_ADVERTISE, keys=pb.SecAggKeys(
        index=1, c_public=other.c.public, s_public=other.s.public))) == \
        grpc.StatusCode.FAILED_PRECONDITION  # its keys for the round are fixed
    sa.threshold = adv.threshold
    adverts = {k.index: Advert(k.index, bytes(k.c_public), bytes(k.s_public)) for k in adv.neighbours}
    shares = sa.make_shares(adverts, sorted(adverts))
    cts = [pb.SecAggCiphertext(peer=j, data=d) for j, d in sorted(shares.ciphertexts.items())]
    tags = [pb.SecAggTag(holder=j, kind=k, digest=d) for (j, k), d in sorted(shares.tags.items())]
    short_ct = pb.SecAggCiphertext(peer=cts[0].peer, data=b"short")
    for wrong in (cts[1:], [*cts, cts[0]], [short_ct, *cts[1:]]):
        assert _code(lambda w=wrong: secagg(step=pb.SECAGG_SHARE, ciphertexts=w, tags=tags)) == \
            grpc.StatusCode.INVALID_ARGUMENT  # a holder missing, named twice, a bad ciphertext
    assert _code(lambda: secagg(step=pb.SECAGG_SHARE, ciphertexts=cts, tags=tags[1:])) == \
        grpc.StatusCode.INVALID_ARGUMENT
    sh = bad.secagg(pb.SecAggRequest(round=1, step=pb.SECAGG_SHARE, ciphertexts=cts, tags=tags))
    assert sh.ready  # client 3 timed out of the share step: the round goes on with 0, 1, 2
    # Client 3 sent no shares: its update could never be unmasked, so it is refused.
    wire3 = {g: {MASKED: torch.zeros(lv.c.masked_spec[g][MASKED][1][0], dtype=torch.int64)}
             for g in lv.c.names}
    assert not sessions[3].push(1, wire3, {}, 1)
    # A masked vector of the wrong length, then the right one.
    step = SecureStep(bad, head)
    step.sa, step.weight = sa, int(adv.weight)
    step.ciphertexts = {c.peer: bytes(c.data) for c in sh.ciphertexts}
    names = list(lv.c.names)
    wire = step.masked(fake_update(lv.c, 0), names, None)
    short = {g: {MASKED: ts[MASKED][:-1]} for g, ts in wire.items()}
    for chunk in chunk_groups(short, 1 << 20):
        assert _code(lambda ch=chunk: stub.PushUpdate(pb.UpdateChunk(
            session_id=sid, round=1, nonce="short", chunk=ch, num_local_steps=1),
            metadata=md, timeout=10)) == grpc.StatusCode.INVALID_ARGUMENT
    assert bad.push(1, wire, {"irl/reward_gap": 0.0}, 1)
    poll = bad.secagg(pb.SecAggRequest(round=1, step=pb.SECAGG_REVEAL, poll=True))
    assert list(poll.survivors) == [1, 2, 3]
    rev = sa.reveal(list(poll.survivors))

    def values(d: dict[int, int]) -> list[pb.SecAggShareValue]:
        return [pb.SecAggShareValue(owner=o, value=v.to_bytes(SHARE_BYTES, "big"))
                for o, v in d.items()]

    forged = {o: (v + 1) % (1 << 521) for o, v in rev.b_shares.items()}
    assert _code(lambda: secagg(step=pb.SECAGG_REVEAL, b_shares=values(forged),
                                s_shares=values(rev.s_shares))) == grpc.StatusCode.INVALID_ARGUMENT
    both = {**rev.s_shares, 2: rev.b_shares[2]}
    assert _code(lambda: secagg(step=pb.SECAGG_REVEAL, b_shares=values(rev.b_shares),
                                s_shares=values(both))) == grpc.StatusCode.INVALID_ARGUMENT
    done = bad.secagg(pb.SecAggRequest(round=1, step=pb.SECAGG_REVEAL,
                                       b_shares=values(rev.b_shares), s_shares=values(rev.s_shares)))
    assert done.ready and not done.abandoned
    for t in honest:
        t.join(60)
    end = time.monotonic() + 30
    while lv.c.state.round_done < 1 and time.monotonic() < end:
        time.sleep(0.05)
    r = row(lv.c)["secagg"]
    assert r["survivors"] == [0, 1, 2] and r["advertised"] == [0, 1, 2, 3]
    assert max_diff(lv.c.global_groups, plain_mean(lv.c, [0, 1, 2])) <= RESOLUTION


def test_a_share_forged_for_one_holder_drops_that_holder_not_the_round(
        live: Callable[..., Live]) -> None:
    """Client 0 sends client 1 a ciphertext that is not its shares (the server cannot tell: it
    forwards them unread). Client 1 cannot decrypt it, so it cannot mask with client 0: it
    leaves the round instead of sending an update that would make the sum undecodable, and the
    round completes with 0, 2 and 3 at its deadline, client 1's masks removed with its
    reconstructed key."""
    lv = live(4, round_deadline_s=4.0)

    def forge(step: SecureStep) -> None:
        honest = step.sa.make_shares

        def make_shares(*a: Any, **kw: Any) -> Shares:
            sh = honest(*a, **kw)
            cts = dict(sh.ciphertexts)
            cts[2] = bytes(len(cts[2]))
            return Shares(sh.index, cts, sh.tags)

        step.sa.make_shares = make_shares  # type: ignore[method-assign]

    outs: list[dict[str, bool]] = [{} for _ in range(4)]
    run_round(lv, 4, extra=lambda i: {"out": outs[i], "tamper": forge if i == 0 else None})
    assert outs[1] == {"share": True, "push": False}
    r = row(lv.c)["secagg"]
    assert r["survivors"] == [0, 2, 3] and "abandoned" not in r
    assert max_diff(lv.c.global_groups, plain_mean(lv.c, [0, 2, 3])) <= RESOLUTION
