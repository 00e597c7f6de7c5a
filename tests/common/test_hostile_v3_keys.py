"""Hostile X25519 keys (issue 37, item 2a), by class: every public key that cannot be agreed
with (a wrong length, or a point of small order in any encoding, with which every agreement is
the all-zero secret) is refused where it enters (the server's round, a client's neighbours) with
the protocol's own error naming the client, and no key agreement anywhere raises the library's
error instead of the protocol's."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from fmlirl.client.security import ClientSecurity
from fmlirl.client.session import SecureStep
from fmlirl.common.secagg import (
    Advert,
    KeyPair,
    PrivacyConfig,
    SecAggClient,
    SecAggError,
    SecAggServer,
    check_public_key,
    pair_seed,
    share_key,
)
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.refusals import Code, RefusedError
from fmlirl.server.secround import SecureRound, Step, StepRequest

P = 2**255 - 19
SMALL_ORDER = [0, 1, P - 1, P, P + 1,
               325606250916557431795983626356110631294008115727848805560023387167927233504,
               39382357235489614581723060781553021112529911719440698176882885853963445705823]
"""The u-coordinates of Curve25519's points of order 1, 2, 4 and 8 (on the curve and its twist),
canonical (< p) and not (p, p + 1)."""
SMALL = [(u | high).to_bytes(32, "little") for u in SMALL_ORDER for high in (0, 1 << 255)]
"""Each of them with the high bit clear and set (X25519 ignores it)."""
WRONG_SIZE = [b"", b"\x09" * 31, b"\x09" * 33, bytes(64)]
BAD = SMALL + WRONG_SIZE
CTX = b"c" * 32


def _with(a: Advert, which: str, key: bytes) -> Advert:
    return replace(a, c_public=key) if which == "c_public" else replace(a, s_public=key)


def test_the_small_order_points_are_what_we_think() -> None:
    """Every one of them gives the all-zero secret for any key (the library refuses it)."""
    for raw in SMALL:
        for _ in range(3):
            with pytest.raises(SecAggError, match="small order"):
                check_public_key(raw, "k")
    check_public_key(KeyPair.generate().public, "k")  # an honest key passes


@pytest.mark.parametrize("which", ["c_public", "s_public"])
@pytest.mark.parametrize("bad", BAD, ids=range(len(BAD)))
def test_the_server_side_refuses_them_naming_the_client(bad: bytes, which: str) -> None:
    good = SecAggClient(1, CTX, 2).advert()
    server = SecAggServer(CTX, 2)
    with pytest.raises(SecAggError, match=f"client 1's {which[0]} key"):
        server.add_advert(_with(good, which, bad))
    assert not server.adverts
    # The networked round: INVALID_ARGUMENT naming the client, nothing recorded.
    sec = SecureRound.open("e", 1, [0, 1], [1, 1], PrivacyConfig(secure_aggregation=True), 5.0,
                           100.0, 0.0)
    with pytest.raises(RefusedError) as e:
        sec.step(1, StepRequest(Step.ADVERTISE, _with(good, which, bad)))
    assert e.value.code is Code.INVALID_ARGUMENT and "client 0" in str(e.value)
    assert not sec.server.adverts
    sec.step(1, StepRequest(Step.ADVERTISE, good))  # then its honest keys are taken
    assert list(sec.server.adverts) == [1]


@pytest.mark.parametrize("which", ["c_public", "s_public"])
@pytest.mark.parametrize("bad", BAD, ids=range(len(BAD)))
def test_a_client_refuses_a_neighbour_s_key_naming_it(bad: bytes, which: str) -> None:
    me, peer = SecAggClient(1, CTX, 2), SecAggClient(2, CTX, 2)
    adverts = {1: me.advert(), 2: _with(peer.advert(), which, bad)}
    with pytest.raises(SecAggError, match=f"client 2's {which[0]} key"):
        me.make_shares(adverts, [2])
    assert not me.adverts  # nothing taken: it can still share over honest keys
    me.make_shares({1: me.advert(), 2: peer.advert()}, [2])


@pytest.mark.parametrize("bad", BAD, ids=range(len(BAD)))
def test_no_key_agreement_raises_anything_but_the_protocol_s_error(bad: bytes) -> None:
    """The agreements themselves (behind the checks above, so a path that skipped them still
    answers with the protocol's error): the pair seed and the share key, from either side."""
    for fn in (pair_seed, share_key):
        for i, j in ((1, 2), (2, 1)):
            with pytest.raises(SecAggError, match=r"clients [12] and [12]"):
                fn(KeyPair.generate(), bad, CTX, i, j)


class _Session:
    """What SecureStep needs of a Session; the server's replies are the test's."""

    def __init__(self, replies: list[pb.SecAggReply]) -> None:
        self.join_reply = pb.JoinReply(client_index=0)
        self.client_id = "client0"
        self.security = ClientSecurity(insecure=True)
        self.privacy = PrivacyConfig(secure_aggregation=True)
        self.clip_norm = 0.0
        self.replies = replies
        self.sent: list[int] = []

    def secagg(self, req: pb.SecAggRequest, wait_ms: int = 5000) -> pb.SecAggReply:
        self.sent.append(int(req.step))
        return self.replies.pop(0)


@pytest.mark.parametrize("which", ["c_public", "s_public"])
@pytest.mark.parametrize("bad", BAD, ids=range(len(BAD)))
def test_fml_client_leaves_the_round_when_the_server_hands_it_such_a_key(
        bad: bytes, which: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The client's step (what fml-client runs): the server's reply names a neighbour whose key
    cannot be agreed with; the client leaves the round (False, logged naming the neighbour),
    never crashes, and sends none of its shares."""
    import fmlirl.client.session as session_module

    logged: list[dict[str, Any]] = []

    class Log:
        def bind(self, **kw: Any) -> Log:
            return self

        def warning(self, event: str, **kw: Any) -> None:
            logged.append(kw)

        info = warning

    monkeypatch.setattr(session_module, "log", Log())
    peer = SecAggClient(2, CTX, 2)
    keys: dict[str, Any] = {"c_public": peer.c.public, "s_public": peer.s.public, which: bad}
    reply = pb.SecAggReply(ready=True, threshold=2, weight=1,
                           neighbours=[pb.SecAggKeys(index=2, **keys)])
    fake = _Session([reply, pb.SecAggReply(ready=True)])
    step = SecureStep(fake, pb.RoundChunk(round=1, local_steps=1, secagg_context=CTX))  # type: ignore[arg-type]
    assert step.share() is False
    assert fake.sent == [pb.SECAGG_ADVERTISE]  # no SHARE: nothing of its secrets left it
    assert any(f"client 2's {which[0]} key" in kw.get("reason", "") for kw in logged), logged


def test_honest_keys_still_make_a_whole_round() -> None:
    """The checks refuse nothing honest: a round of 4 in memory decodes to the sum."""
    import numpy as np

    from fmlirl.common.secagg import run_in_memory
    vectors = {i: np.arange(5, dtype=np.uint64) * np.uint64(i) for i in range(1, 5)}
    total, survivors = run_in_memory(vectors, CTX, 2)
    assert survivors == [1, 2, 3, 4]
    assert total.tolist() == (np.arange(5, dtype=np.uint64) * np.uint64(10)).tolist()
    assert Advert(1, b"", b"") == Advert(1, b"", b"", "", b"", b"")


@pytest.mark.parametrize("threshold", [0, 1])
def test_a_threshold_below_the_run_s_is_refused(threshold: int) -> None:
    """A server that asks for fewer shares than the run's threshold (so fewer holders, or the
    server itself, could rebuild a site's secrets) is refused like a bad key: no shares sent."""
    peers = [SecAggClient(j, CTX, 2) for j in (2, 3)]
    reply = pb.SecAggReply(ready=True, threshold=threshold, weight=1, neighbours=[
        pb.SecAggKeys(index=p.index, c_public=p.c.public, s_public=p.s.public) for p in peers])
    fake = _Session([reply, pb.SecAggReply(ready=True)])
    step = SecureStep(fake, pb.RoundChunk(round=1, local_steps=1, secagg_context=CTX))  # type: ignore[arg-type]
    assert step.share() is False
    assert fake.sent == [pb.SECAGG_ADVERTISE]
    honest = pb.SecAggReply(ready=True, threshold=2, weight=1, neighbours=reply.neighbours)
    fake = _Session([honest, pb.SecAggReply(ready=True)])
    step = SecureStep(fake, pb.RoundChunk(round=1, local_steps=1, secagg_context=CTX))  # type: ignore[arg-type]
    assert step.share() is True and fake.sent == [pb.SECAGG_ADVERTISE, pb.SECAGG_SHARE]
