"""Signed adverts (issue 37, item 3): every site signs its secure-aggregation round keys with
its long-term credential (its mTLS client certificate's key), and the others use a neighbour's
keys only once its signature verifies under a certificate the run's CA issued to the site the
advert names. The class of forgeries a server (or a site) can try is refused, each naming the
site; over the network, a server that substitutes a key sees every client leave the round, and
the global model stays as it was."""

from __future__ import annotations

import datetime as dt
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import grpc
import pytest
import torch
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fmlirl.client.session import SecureStep, Session
from fmlirl.common.aggregation import Groups, aggregate
from fmlirl.common.credentials import (
    CredentialsError,
    init_deployment,
    sign_as_site,
    site_certificate,
    verify_site_signature,
)
from fmlirl.common.secagg import Advert, KeyPair, SecAggClient
from fmlirl.common.shards import load_shard
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server import gate, service
from fmlirl.server.auth import resolve_security
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.service import start_server
from tests.server.conftest import Grid, client_sec

SITES = ["client0", "client1", "client2"]
CTX = b"r" * 32


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("creds")
    init_deployment(out, SITES, ["localhost", "127.0.0.1"])
    return out


@pytest.fixture(scope="module")
def other(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another deployment (another CA) that has a site of the same name."""
    out = tmp_path_factory.mktemp("other")
    init_deployment(out, ["client1"], ["localhost"])
    return out


def _advert(index: int, cid: str, cert_pem: bytes, key_pem: bytes, ctx: bytes = CTX,
            keys: SecAggClient | None = None) -> Advert:
    keys = keys or SecAggClient(index, ctx, 2)
    a = Advert(index, keys.c.public, keys.s.public, cid, site_certificate(cert_pem))
    return replace(a, signature=sign_as_site(key_pem, a.message(ctx)))


def _site(d: Path, cid: str, index: int = 2, ctx: bytes = CTX) -> Advert:
    return _advert(index, cid, (d / cid / "client.pem").read_bytes(),
                   (d / cid / "client.key").read_bytes(), ctx)


def _expired(d: Path, cid: str) -> tuple[bytes, bytes]:
    """A certificate for ``cid`` from the run's CA that expired yesterday, and its key."""
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), None)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cid)]))
            .issuer_name(ca.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(days=10)).not_valid_after(now - dt.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))  # type: ignore[arg-type]
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    return cert.public_bytes(serialization.Encoding.PEM), pem


def _self_signed(cid: str) -> tuple[bytes, bytes]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cid)])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(days=1)).not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(key, hashes.SHA256()))
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    return cert.public_bytes(serialization.Encoding.PEM), pem


def forgeries(d: Path, o: Path) -> dict[str, tuple[Advert, bytes]]:
    """Every way to hand a site keys that are not its own: (the advert, the context it is
    checked in). All of them claim to be site client1 at id 2 unless the forgery is the name."""
    honest = _site(d, "client1")
    server_key = KeyPair.generate().public
    srv = health = d / "server"
    expired, self_signed = _expired(d, "client1"), _self_signed("client1")
    return {
        "c key substituted": (replace(honest, c_public=server_key), CTX),
        "s key substituted": (replace(honest, s_public=server_key), CTX),
        "another id": (replace(honest, index=3), CTX),
        "another round": (honest, b"q" * 32),
        "another site's name": (replace(honest, client_id="client2"), CTX),
        "another site's certificate": (replace(honest, certificate=_site(d, "client2").certificate),
                                       CTX),
        "another CA's site": (_site(o, "client1"), CTX),
        "the health probe's certificate": (_advert(2, "fml-healthcheck",
                                                   (health / "health.pem").read_bytes(),
                                                   (health / "health.key").read_bytes()), CTX),
        "the server's certificate": (_advert(2, "localhost", (srv / "server.pem").read_bytes(),
                                             (srv / "server.key").read_bytes()), CTX),
        "the CA's certificate": (_advert(2, "fmlirl deployment CA", (d / "ca.pem").read_bytes(),
                                         (d / "ca.key").read_bytes()), CTX),
        "an expired certificate": (_advert(2, "client1", *expired), CTX),
        "a self-signed certificate": (_advert(2, "client1", *self_signed), CTX),
        "unsigned": (replace(honest, signature=b""), CTX),
        "no certificate": (replace(honest, certificate=b""), CTX),
        "garbage certificate": (replace(honest, certificate=b"\x30\x03\x02\x01\x00"), CTX),
        "a huge certificate": (replace(honest, certificate=bytes(1 << 16)), CTX),
        "garbage signature": (replace(honest, signature=bytes(71)), CTX),
    }


def test_an_honest_advert_verifies(creds: Path) -> None:
    a = _site(creds, "client1")
    verify_site_signature(a.certificate, a.signature, a.message(CTX), "client1",
                          (creds / "ca.pem").read_bytes())


CASES = ["c key substituted", "s key substituted", "another id", "another round",
         "another site's name", "another site's certificate", "another CA's site",
         "the health probe's certificate", "the server's certificate", "the CA's certificate",
         "an expired certificate", "a self-signed certificate", "unsigned", "no certificate",
         "garbage certificate", "a huge certificate", "garbage signature"]


def test_the_cases_are_every_forgery(creds: Path, other: Path) -> None:
    assert sorted(forgeries(creds, other)) == sorted(CASES)


@pytest.mark.parametrize("case", CASES)
def test_every_forgery_is_refused_naming_the_site(creds: Path, other: Path, case: str) -> None:
    advert, ctx = forgeries(creds, other)[case]
    with pytest.raises(CredentialsError, match=f"site {advert.client_id[:40]!r}"):
        verify_site_signature(advert.certificate, advert.signature, advert.message(ctx),
                              advert.client_id, (creds / "ca.pem").read_bytes())


def test_the_client_s_check_refuses_a_site_twice_and_itself(creds: Path) -> None:
    """A server cannot present one site's (validly signed) keys under two ids."""
    sess = Session("127.0.0.1:1", "client0", None, None,  # type: ignore[arg-type]
                   security=client_sec(creds, "client0"))
    step = SecureStep(sess, pb.RoundChunk(round=1, secagg_context=CTX))
    step.check_adverts({2: _site(creds, "client1", 2), 3: _site(creds, "client2", 3)})
    from fmlirl.common.secagg import SecAggError
    with pytest.raises(SecAggError, match="client1"):
        step.check_adverts({2: _site(creds, "client1", 2), 3: _site(creds, "client1", 3)})
    with pytest.raises(SecAggError, match="client0"):
        step.check_adverts({2: _site(creds, "client0", 2)})
    with pytest.raises(CredentialsError, match="not signed"):  # it signs, so it requires it
        step.check_adverts({2: replace(_site(creds, "client1", 2), signature=b"",
                                       certificate=b"")})
    sess.close()


# ---------------------------------------------------------------------------------------------
# Over the network, mutual TLS.

def fake_update(c: Coordinator, i: int) -> Groups:
    g = torch.Generator().manual_seed(100 + i)
    return {name: {n: torch.randn(tuple(sh), generator=g, dtype=torch.float64).to(d)
                   for n, (d, sh) in spec.items()} for name, spec in c.template.items()}


@pytest.fixture
def live(tmp_path: Path, grid: Grid, creds: Path) -> Iterator[Callable[..., Any]]:
    made: list[tuple[Any, threading.Event, list[Session]]] = []

    def start() -> tuple[Coordinator, list[Session]]:
        settings = grid.settings(tmp_path, privacy={"secure_aggregation": True}, min_clients=3,
                                 rounds=2, final_grace_s=0.5, secagg_timeout_s=3.0,
                                 round_deadline_s=30.0, credentials_dir=str(creds / "server"))
        c = Coordinator(settings, grid.space)
        handle, port = start_server(c, settings.learner_json(), "127.0.0.1", 0,
                                    security=resolve_security(settings))
        stop = threading.Event()
        shard = load_shard(grid.shard, grid.space)
        sessions = [Session(f"127.0.0.1:{port}", cid, shard, grid.space, i,
                            security=client_sec(creds, cid)) for i, cid in enumerate(SITES)]
        made.append((handle, stop, sessions))
        for s in sessions:
            s.join()
        threading.Thread(target=c.run, args=(stop,), daemon=True).start()
        return c, sessions

    yield start
    for handle, stop, sessions in made:
        stop.set()
        for s in sessions:
            s.close()
        handle.stop(0).wait(10)


def _play(c: Coordinator, i: int, s: Session, r: int, out: dict[int, bool]) -> None:
    head, reference = s.fetch(r, None)
    step = SecureStep(s, head)
    out[i] = step.share()
    if out[i] and step.push(fake_update(c, i), list(c.names), reference, {"irl/reward_gap": 1.0}):
        step.reveal()


def _round(c: Coordinator, sessions: list[Session], r: int) -> dict[int, bool]:
    out: dict[int, bool] = {}
    threads = [threading.Thread(target=_play, args=(c, i, s, r, out))
               for i, s in enumerate(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    end = time.monotonic() + 30
    while c.state.round_done < r and time.monotonic() < end:
        time.sleep(0.05)
    assert c.state.round_done == r
    return out


def test_a_server_that_substitutes_keys_is_refused_by_every_client(
        live: Callable[..., Any], creds: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gate, "JUNK_STRIKES", 1000)
    c, sessions = live()
    # The server refuses a site's advert the others would refuse: one site cannot make them
    # all leave the round (signature not verifying, unsigned under mutual TLS, another's name).
    s0 = sessions[0]
    head, _ = s0.fetch(1, None)
    ctx = bytes(head.secagg_context)
    assert s0.security.cert_chain is not None and s0.security.private_key is not None
    mine = _advert(1, "client0", s0.security.cert_chain, s0.security.private_key, ctx)
    theirs = _advert(1, "client1", (creds / "client1" / "client.pem").read_bytes(),
                     (creds / "client1" / "client.key").read_bytes(), ctx)
    for bad in (replace(mine, c_public=KeyPair.generate().public),
                replace(mine, signature=b"", certificate=b""), theirs):
        keys = pb.SecAggKeys(index=1, c_public=bad.c_public, s_public=bad.s_public,
                             client_id=bad.client_id, certificate=bad.certificate,
                             signature=bad.signature)
        with pytest.raises(grpc.RpcError) as e:
            s0.stub.SecAgg(pb.SecAggRequest(session_id=s0.session_id, round=1, keys=keys,
                                            step=pb.SECAGG_ADVERTISE), metadata=s0.md, timeout=10)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert c.round is not None and c.round.secure is not None
    assert not c.round.secure.server.adverts
    # Round 1, honest: signed adverts verified by the server and every client.
    assert _round(c, sessions, 1) == {0: True, 1: True, 2: True}
    want = aggregate([fake_update(c, i) for i in range(3)], [1.0] * 3, list(c.names))
    assert max(float((c.global_groups[g][n] - want[g][n]).abs().max())
               for g in want for n in want[g]) <= 2.0 ** -24
    before = {g: {n: t.clone() for n, t in ts.items()} for g, ts in c.global_groups.items()}
    # Round 2: the server hands every client its own key in place of each neighbour's.
    honest_reply = service.secagg_reply

    def substituting(a: Any) -> pb.SecAggReply:
        forged = [replace(n, c_public=KeyPair.generate().public) for n in a.neighbours]
        return honest_reply(replace(a, neighbours=forged))

    monkeypatch.setattr(service, "secagg_reply", substituting)
    assert _round(c, sessions, 2) == {0: False, 1: False, 2: False}  # every client refused
    row = c.state.pending or c.state.history[-1]
    assert row["secagg"]["shared"] == [] and "abandoned" in row["secagg"]
    assert c.global_groups.keys() == before.keys()
    assert all(torch.equal(c.global_groups[g][n], before[g][n]) for g in before for n in before[g])
