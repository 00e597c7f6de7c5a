"""Identity and transport: credentials, TLS and mutual TLS, tokens checked on every call.

A real gRPC server (in this process) with the certificates ``fml credentials init`` makes; each
case dials it with some set of credentials and checks the status the server answers with, and
that a refused call changed nothing.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmlirl.cli.main import main as fml_main
from fmlirl.client.security import ClientSecurity, SecurityError, resolve_client_security
from fmlirl.common.config import ConfigError
from fmlirl.common.credentials import (
    CredentialsError,
    hash_token,
    init_deployment,
    load_registry,
    parse_registry,
    revoke_client,
)
from fmlirl.common.grpc_options import channel_options
from fmlirl.irl.factory import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server import gate
from fmlirl.server.auth import ServerSecurity, resolve_security
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.main import main as server_main
from fmlirl.server.service import start_server
from fmlirl.server.settings import ServerSettings
from tests.server.conftest import Recorder, client_sec, code_of, join_req

SPACE = space_spec(GRID)
CLIENTS = ["client0", "client1", "client2"]
Code = grpc.StatusCode


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("creds")
    init_deployment(out, CLIENTS, ["localhost", "127.0.0.1"])
    return out


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A second deployment: its certificates are not trusted by the first one's server."""
    out = tmp_path_factory.mktemp("other")
    init_deployment(out, ["client0"], ["localhost", "127.0.0.1"])
    return out


def read(p: Path) -> bytes:
    return p.read_bytes()


def token(creds: Path, cid: str) -> str:
    return (creds / cid / "token").read_text().strip()


# ---------------------------------------------------------------------------------------------
# fml credentials: layout, permissions, idempotency, registry.

def test_init_lays_out_private_files_and_is_idempotent(creds: Path, tmp_path: Path) -> None:
    for f in ["ca.pem", "ca.key", "server/server.pem", "server/server.key", "server/ca.pem",
              "server/clients.toml", "server/health.pem", "server/health.key",
              *(f"{c}/{n}" for c in CLIENTS for n in ("client.pem", "client.key", "ca.pem", "token",
                                                        "client_id"))]:
        assert (creds / f).is_file(), f
    for f in ["ca.key", "server/server.key", "server/clients.toml", "client0/client.key",
              "client0/token"]:
        assert stat.S_IMODE((creds / f).stat().st_mode) == 0o600, f
    reg = load_registry(creds / "server" / "clients.toml")
    assert sorted(reg.clients) == CLIENTS
    for c in CLIENTS:  # the server keeps digests only
        assert reg.clients[c].token_sha256 == hash_token(token(creds, c))
        assert token(creds, c) not in (creds / "server" / "clients.toml").read_text()
    assert len({token(creds, c) for c in CLIENTS}) == 3
    # Again, with one more client: nothing existing changes, the new one is added.
    out = tmp_path / "d"
    init_deployment(out, ["a"], [])
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    rep = init_deployment(out, ["a", "b"], [])
    assert rep.created == ["b"] and "a" in rep.kept
    for p, data in before.items():
        if p.name != "clients.toml":
            assert p.read_bytes() == data, p
    assert sorted(load_registry(out / "server" / "clients.toml").clients) == ["a", "b"]
    with pytest.raises(CredentialsError, match="reserved"):
        init_deployment(out, ["server"], [])
    with pytest.raises(CredentialsError, match="client id"):
        init_deployment(out, ["../evil"], [])


def test_cli_init_revoke_show(tmp_path: Path) -> None:
    out = tmp_path / "d"
    assert fml_main(["credentials", "init", "--out", str(out), "--clients", "x,y"]) == 0
    assert fml_main(["credentials", "revoke", "--out", str(out), "y"]) == 0
    reg = load_registry(out / "server" / "clients.toml")
    assert reg.clients["y"].revoked and not reg.clients["x"].revoked
    assert fml_main(["credentials", "revoke", "--out", str(out), "y", "--undo"]) == 0
    assert not load_registry(out / "server" / "clients.toml").clients["y"].revoked
    assert fml_main(["credentials", "revoke", "--out", str(out), "nobody"]) == 2


@pytest.mark.parametrize(("text", "match"), [
    ("[clients.a]\ntoken_sha256 = 'xyz'\n", r"clients\.a\.token_sha256: must be 64"),
    ("[clients.a]\nrevoked = 'no'\n", r"clients\.a\.revoked: must be true or false"),
    ("[clients.a]\ncolour = 1\n", "unknown key 'colour'"),
    ("[other]\n", "unknown top-level key 'other'"),
    ('[clients."a b"]\n', "client id"),
    ("clients = 3\n", "must be a table"),
    ("[clients.a\n", "not TOML"),
    (f"[clients.a]\ntoken_sha256 = '{'0' * 64}'\n[clients.b]\ntoken_sha256 = '{'0' * 64}'\n",
     "same token as clients.a"),
])
def test_bad_registry_names_file_and_key(text: str, match: str) -> None:
    with pytest.raises(CredentialsError, match=match) as e:
        parse_registry(text, "reg.toml")
    assert str(e.value).startswith("reg.toml")


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.one_of(st.text(max_size=300), st.binary(max_size=300).map(lambda b: b.decode("latin-1"))))
def test_registry_parser_never_crashes(text: str) -> None:
    try:
        reg = parse_registry(text, "fuzz.toml")
    except CredentialsError as e:
        assert str(e).startswith("fuzz.toml")
    else:
        assert all(r.client_id == k for k, r in reg.clients.items())


# ---------------------------------------------------------------------------------------------
# Settings: secure unless told otherwise; errors name the file.

def server_settings(tmp: Path, **kw: Any) -> ServerSettings:
    return ServerSettings.model_validate({"run_dir": str(tmp / "run"), "rounds": 2, "local_steps": 1,
                                          "min_clients": 1, **kw})


def test_server_refuses_plaintext_unless_asked(tmp_path: Path, creds: Path) -> None:
    with pytest.raises(ConfigError, match=r"needs TLS.*--insecure"):
        resolve_security(server_settings(tmp_path))
    with pytest.raises(ConfigError, match="client registry"):
        resolve_security(server_settings(tmp_path, tls_cert=str(creds / "server/server.pem"),
                                         tls_key=str(creds / "server/server.key")))
    with pytest.raises(ConfigError, match=r"nowhere.pem: cannot read"):
        resolve_security(server_settings(tmp_path, credentials_dir=str(creds / "server"),
                                         tls_cert=str(tmp_path / "nowhere.pem")))
    (tmp_path / "bad.pem").write_text("hello")
    with pytest.raises(ConfigError, match=r"bad.pem: the server certificate is not PEM"):
        resolve_security(server_settings(tmp_path, credentials_dir=str(creds / "server"),
                                         tls_cert=str(tmp_path / "bad.pem")))
    (tmp_path / "reg.toml").write_text("[clients.a]\nrevoked = 1\n")
    with pytest.raises(ConfigError, match=r"reg.toml: clients\.a\.revoked"):
        resolve_security(server_settings(tmp_path, insecure=True,
                                         clients_file=str(tmp_path / "reg.toml")))
    sec = resolve_security(server_settings(tmp_path, credentials_dir=str(creds / "server")))
    assert sec.mutual_tls and sec.registry_path is not None and not sec.insecure
    assert sec.describe() == "mutual TLS + tokens"
    assert resolve_security(server_settings(tmp_path, insecure=True)).describe() == \
        "plaintext (insecure), NO authentication"


def test_fml_server_exits_2_without_tls_or_insecure(tmp_path: Path) -> None:
    assert server_main(["--run-dir", str(tmp_path / "run"), "--rounds", "1"]) == 2
    assert not (tmp_path / "run" / "port").exists()


def test_client_security_resolution(creds: Path, tmp_path: Path) -> None:
    sec = resolve_client_security(False, str(creds / "client1"))
    assert sec.client_id == "client1" and sec.token == token(creds, "client1")
    assert sec.cert_chain is not None and sec.private_key is not None and sec.root_ca is not None
    with pytest.raises(SecurityError, match="needs TLS"):
        resolve_client_security(False)
    with pytest.raises(SecurityError, match="go together"):
        resolve_client_security(False, ca=str(creds / "ca.pem"), cert=str(creds / "client0/client.pem"))
    (tmp_path / "tok").write_text("two words\n")
    with pytest.raises(SecurityError, match="tok: the token must be one word"):
        resolve_client_security(True, token_file=str(tmp_path / "tok"))
    with pytest.raises(SecurityError, match=r"missing.pem: cannot read"):
        resolve_client_security(False, ca=str(tmp_path / "missing.pem"))


# ---------------------------------------------------------------------------------------------
# Over gRPC.

class Served:
    def __init__(self, tmp: Path, security: ServerSecurity) -> None:
        s = server_settings(tmp, round_deadline_s=60)
        self.c = Coordinator(s, SPACE)
        self.server, self.port = start_server(self.c, s.learner_json(), "127.0.0.1", 0, security=security)

    def stub(self, sec: ClientSecurity, server_name: str | None = None) -> pb_grpc.FederationStub:
        creds = sec.channel_credentials()
        opts = channel_options()
        if server_name:
            opts = [*opts, ("grpc.ssl_target_name_override", server_name)]
        target = f"127.0.0.1:{self.port}"
        ch = grpc.insecure_channel(target, opts) if creds is None else grpc.secure_channel(
            target, creds, opts)
        return pb_grpc.FederationStub(ch)


def mtls_security(creds: Path) -> ServerSecurity:
    return resolve_security(server_settings(Path("/nonexistent"), credentials_dir=str(creds / "server")))


@pytest.fixture
def mtls(tmp_path: Path, creds: Path) -> Iterator[Served]:
    srv = Served(tmp_path, mtls_security(creds))
    try:
        yield srv
    finally:
        srv.server.stop(grace=None).wait(10)


def test_mutual_tls_admits_registered_clients_only(mtls: Served, creds: Path, other_ca: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    rec = Recorder()
    monkeypatch.setattr(gate, "log", rec)
    ok = mtls.stub(client_sec(creds, "client0"))
    md = client_sec(creds, "client0").metadata()
    reply = ok.Join(join_req("client0"), timeout=10, metadata=md)
    assert reply.accepted and reply.client_index == 0
    root = read(creds / "ca.pem")
    t0, t1 = token(creds, "client0"), token(creds, "client1")
    handshake_failures = {
        "plaintext to a TLS port": ClientSecurity(True),
        "no client certificate": ClientSecurity(False, root_ca=root, token=t0),
        "certificate of another CA": ClientSecurity(
            False, root, read(other_ca / "client0/client.pem"), read(other_ca / "client0/client.key"),
            t0),
        "server not trusted": ClientSecurity(False, read(other_ca / "ca.pem"),
                                             read(creds / "client0/client.pem"),
                                             read(creds / "client0/client.key"), t0),
    }
    for what, sec in handshake_failures.items():
        code, _ = code_of(lambda sec=sec: mtls.stub(sec).Join(join_req("client0"), timeout=5,
                                                              metadata=sec.metadata()))
        assert code == Code.UNAVAILABLE, what
    refusals = [
        ("wrong token", client_sec(creds, "client0", token="not-a-token"), "client0",
         Code.UNAUTHENTICATED, "unknown token"),
        ("no token", client_sec(creds, "client0", token=None), "client0", Code.UNAUTHENTICATED,
         "must also send its token"),
        ("client1's token on client0's certificate", client_sec(creds, "client0", token=t1),
         "client0", Code.PERMISSION_DENIED, "the certificate names 'client0'"),
        ("client0 joining as client1", client_sec(creds, "client0"), "client1",
         Code.PERMISSION_DENIED, "cannot join as 'client1'"),
        ("malformed authorization", client_sec(creds, "client0", token=None), "client0",
         Code.UNAUTHENTICATED, "Bearer"),
    ]
    for what, sec, cid, want, match in refusals:
        md = sec.metadata() if what != "malformed authorization" else (("authorization", t0),)
        code, details = code_of(lambda sec=sec, cid=cid, md=md: mtls.stub(sec).Join(
            join_req(cid), timeout=5, metadata=md))
        assert (code, match in details) == (want, True), (what, code, details)
    assert sorted(mtls.c.state.roster) == ["client0"]  # none of the refused calls joined anyone
    logged = rec.refused()
    assert len(logged) == len(refusals)  # every refusal is logged, with its peer
    assert all(kw["peer"].startswith("ipv4:127.0.0.1:") for kw in logged)
    assert {kw["code"] for kw in logged} == {"UNAUTHENTICATED", "PERMISSION_DENIED"}


def test_a_client_cannot_act_on_another_clients_session(mtls: Served, creds: Path) -> None:
    s0, s1 = mtls.stub(client_sec(creds, "client0")), mtls.stub(client_sec(creds, "client1"))
    md0, md1 = client_sec(creds, "client0").metadata(), client_sec(creds, "client1").metadata()
    sid0 = s0.Join(join_req("client0"), timeout=10, metadata=md0).session_id
    s1.Join(join_req("client1"), timeout=10, metadata=md1)
    mtls.c.open_round()
    calls = {
        "Heartbeat": lambda: s1.Heartbeat(pb.HeartbeatRequest(session_id=sid0, round=1), timeout=5,
                                          metadata=md1),
        "PushUpdate": lambda: s1.PushUpdate(pb.UpdateChunk(session_id=sid0, round=1, nonce="n",
                                                           chunk=pb.PayloadChunk()), timeout=5,
                                            metadata=md1),
        "WaitRound": lambda: s1.WaitRound(pb.WaitRoundRequest(session_id=sid0, round=1), timeout=5,
                                          metadata=md1),
        "Leave": lambda: s1.Leave(pb.LeaveRequest(session_id=sid0), timeout=5, metadata=md1),
    }
    for name, call in calls.items():
        code, details = code_of(call)
        assert code == Code.PERMISSION_DENIED and "belongs to another client" in details, name
    assert mtls.c.session_owner(sid0) == "client0"  # Leave did not end client0's session
    assert mtls.c.round is not None and not mtls.c.round.arrived and not mtls.c.round.uploads
    assert s0.Heartbeat(pb.HeartbeatRequest(session_id=sid0, round=1), timeout=5, metadata=md0).ok


def test_revocation_takes_effect_on_the_next_call(tmp_path: Path) -> None:
    out = tmp_path / "d"
    init_deployment(out, ["a", "b"], ["127.0.0.1"])
    srv = Served(tmp_path, mtls_security(out))
    try:
        sa = client_sec(out, "a")
        stub = srv.stub(sa)
        sid = stub.Join(join_req("a"), timeout=10, metadata=sa.metadata()).session_id
        revoke_client(out, "a")
        time.sleep(0.01)  # a new mtime even on coarse-clock file systems (size also changes)
        code, details = code_of(lambda: stub.Heartbeat(pb.HeartbeatRequest(session_id=sid),
                                                       timeout=5, metadata=sa.metadata()))
        assert code == Code.PERMISSION_DENIED and "'a' is revoked" in details
        sb = client_sec(out, "b")
        assert srv.stub(sb).Join(join_req("b"), timeout=10, metadata=sb.metadata()).accepted
        revoke_client(out, "a", revoked=False)
        assert stub.Heartbeat(pb.HeartbeatRequest(session_id=sid), timeout=5,
                              metadata=sa.metadata()).ok
        # A registry broken while the server runs: the last good one stays in force.
        (out / "server" / "clients.toml").write_text("[clients.a\n")
        assert stub.Heartbeat(pb.HeartbeatRequest(session_id=sid), timeout=5,
                              metadata=sa.metadata()).ok
        # A certificate the CA signed for an id the registry does not list: unknown.
        (out / "server" / "clients.toml").write_text(
            f"[clients.b]\ntoken_sha256 = '{hash_token(token(out, 'b'))}'\n")
        code, details = code_of(lambda: stub.Heartbeat(pb.HeartbeatRequest(session_id=sid),
                                                       timeout=5, metadata=sa.metadata()))
        assert code == Code.UNAUTHENTICATED, details
    finally:
        srv.server.stop(grace=None).wait(10)


def test_server_tls_with_tokens_and_plaintext_with_tokens(tmp_path: Path, creds: Path) -> None:
    reg = str(creds / "server" / "clients.toml")
    tls_only = resolve_security(server_settings(
        tmp_path, tls_cert=str(creds / "server/server.pem"), tls_key=str(creds / "server/server.key"),
        clients_file=reg))
    assert not tls_only.mutual_tls and tls_only.describe() == "TLS + tokens"
    for sec in (tls_only, resolve_security(server_settings(tmp_path, insecure=True, clients_file=reg))):
        srv = Served(tmp_path / sec.describe().replace(" ", "_"), sec)
        try:
            base = (ClientSecurity(True) if sec.insecure
                    else ClientSecurity(False, root_ca=read(creds / "ca.pem")))
            good = ClientSecurity(**{**base.__dict__, "token": token(creds, "client2")})
            assert srv.stub(good).Join(join_req("client2"), timeout=10,  # the registry's index
                                       metadata=good.metadata()).client_index == 2
            code, _ = code_of(lambda base=base, srv=srv: srv.stub(base).Join(join_req("client2"),
                                                                             timeout=5))
            assert code == Code.UNAUTHENTICATED
            code, _ = code_of(lambda good=good, srv=srv: srv.stub(good).Join(
                join_req("client0"), timeout=5, metadata=good.metadata()))
            assert code == Code.PERMISSION_DENIED
        finally:
            srv.server.stop(grace=None).wait(10)


def test_server_certificate_names_are_checked(mtls: Served, creds: Path) -> None:
    sec = client_sec(creds, "client0")
    code, _ = code_of(lambda: mtls.stub(sec, server_name="evil.example").Join(
        join_req("client0"), timeout=5, metadata=sec.metadata()))
    assert code == Code.UNAVAILABLE
    assert mtls.stub(sec, server_name="localhost").Join(join_req("client0"), timeout=5,
                                                        metadata=sec.metadata()).accepted


@pytest.mark.multiprocess
def test_health_probe_over_mutual_tls(mtls: Served, creds: Path, repo: Path) -> None:
    probe = [sys.executable, str(repo / "deploy" / "healthcheck.py"), f"127.0.0.1:{mtls.port}"]
    ok = subprocess.run([*probe, "--credentials", str(creds / "server")], capture_output=True,
                        text=True, timeout=60)
    assert ok.returncode == 0 and "SERVING" in ok.stdout, ok.stderr
    plain = subprocess.run(probe, capture_output=True, text=True, timeout=60)
    assert plain.returncode == 1


@pytest.mark.multiprocess
def test_secure_client_process_refused_exits_1_with_the_reason(
        tmp_path: Path, creds: Path, mtls: Served, bundled: Callable[[str], list[Path]]) -> None:
    """The real entry point: a client whose token is revoked-by-mismatch gets one clear line."""
    shard = bundled(GRID)[0]
    env = {k: v for k, v in os.environ.items() if not k.startswith("FMLIRL_")}
    (tmp_path / "tok").write_text(token(creds, "client1") + "\n")
    p = subprocess.run([sys.executable, "-m", "fmlirl.client.main", "--data", str(shard), "--server",
                        f"127.0.0.1:{mtls.port}", "--credentials", str(creds / "client0"),
                        "--token-file", str(tmp_path / "tok"), "--give-up-s", "5"],
                       capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert p.returncode == 1, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("fml-client: error:") and "the certificate names 'client0'" in last
    assert not mtls.c.state.roster
    assert json.dumps(p.stderr).count("Traceback") == 0


def test_a_registered_clients_index_is_its_own_whoever_connects_first(
        mtls: Served, creds: Path, tmp_path: Path) -> None:
    """Issue 35, item 6: the index (a client's seed slot) once came from the order of the joins;
    with a client registry it is the one ``fml credentials init`` wrote, in --clients order."""
    reg = load_registry(creds / "server" / "clients.toml")
    assert [reg.clients[c].index for c in CLIENTS] == [0, 1, 2]
    late = [mtls.stub(client_sec(creds, c)) for c in ("client2", "client1")]
    got = [s.Join(join_req(c), timeout=10, metadata=client_sec(creds, c).metadata()).client_index
           for s, c in zip(late, ("client2", "client1"), strict=True)]
    assert got == [2, 1]  # client0 has not connected: no one took its index
    code, details = code_of(lambda: mtls.stub(client_sec(creds, "client0")).Join(
        join_req("client0", requested_index=5), timeout=5,
        metadata=client_sec(creds, "client0").metadata()))
    assert code == Code.PERMISSION_DENIED and "has index 0 in the client registry" in details
    # Added later, a client gets the lowest free index; a revoked one keeps its own.
    out = tmp_path / "deploy"
    init_deployment(out, ["a", "b"], ["localhost"])
    revoke_client(out, "a")
    init_deployment(out, ["a", "b", "c"], ["localhost"])
    again = load_registry(out / "server" / "clients.toml")
    assert {c: r.index for c, r in again.clients.items()} == {"a": 0, "b": 1, "c": 2}
    with pytest.raises(CredentialsError, match=r"clients\.y\.index: 0 is clients\.x's too"):
        parse_registry('[clients.x]\nindex = 0\n[clients.y]\nindex = 0\n', "r.toml")
