"""Credentials of a deployment: a CA, the server's certificate, one certificate and token per client,
and the client registry the server checks every call against. No gRPC here.

``fml credentials init --out DIR --clients a,b,c`` lays out::

    DIR/ca.pem  DIR/ca.key                  the deployment's CA (keep ca.key off the hosts)
    DIR/server/server.pem  server.key       the server's certificate (SANs: --server-names)
    DIR/server/ca.pem                       trust root for client certificates (mutual TLS)
    DIR/server/clients.toml                 the registry: client ids, SHA-256 of their tokens
    DIR/server/health.pem  health.key       a certificate for the container's health probe
    DIR/<client>/client.pem  client.key     the client's certificate, CN = its client id
    DIR/<client>/ca.pem  token  client_id   trust root for the server, bearer token, its id

Each host (container) gets only its own directory. Running ``init`` again creates only what is
missing (new clients are issued by the existing CA and added to the registry); ``revoke`` marks a
client revoked in the registry, which a running server re-reads on its next call.

The registry is TOML::

    [clients.client0]
    token_sha256 = "<64 hex digits>"
    revoked = false

Only token digests are stored on the server; a token is 32 random bytes (URL-safe base64).

A site's certificate key is also its long-term signing key: under secure aggregation it signs
its round keys (:func:`sign_as_site`), and the other sites (and the server) accept them only
under a certificate the run's CA issued to the site they name (:func:`verify_site_signature`).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import ipaddress
import os
import re
import secrets
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fmlirl.common.files import write_atomic

CLIENT_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
"""What a client id may be: it names a directory, a certificate CN and a registry key."""
HEALTH_CN = "fml-healthcheck"
SERVER_FILES = ("server.pem", "server.key", "ca.pem", "clients.toml")
CLIENT_FILES = ("client.pem", "client.key", "ca.pem", "token", "client_id")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_MAX_REGISTRY_BYTES = 4 << 20


class CredentialsError(ValueError):
    """A credentials file or registry that cannot be used; the message names the file and field."""


def hash_token(token: str) -> str:
    """The hex SHA-256 digest of a bearer token, as the registry stores it."""
    return hashlib.sha256(token.encode()).hexdigest()


def check_client_id(client_id: str) -> str:
    if not CLIENT_ID_RE.match(client_id):
        raise CredentialsError(f"client id {client_id[:40]!r}: use 1-128 letters, digits, '.', "
                               "'_' or '-', starting with a letter or digit")
    return client_id


def credential_file(explicit: str | None, directory: Path | None, name: str) -> Path | None:
    """The file a flag names explicitly, else ``directory/name`` when it exists, else None: how
    both ``fml-server --credentials-dir`` and ``fml-client --credentials`` find their files."""
    if explicit:
        return Path(explicit)
    if directory is not None and (directory / name).exists():
        return directory / name
    return None


def read_credential(path: Path, what: str, pem: bool = True) -> bytes:
    """A credentials file's bytes; :class:`CredentialsError` naming the file when it cannot be
    read or (``pem``) is not PEM."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CredentialsError(f"{path}: cannot read the {what}: {e.strerror or e}") from None
    if pem and b"-----BEGIN " not in data:
        raise CredentialsError(f"{path}: the {what} is not PEM")
    return data


# -- the registry ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ClientRecord:
    client_id: str
    token_sha256: str | None = None
    revoked: bool = False
    index: int | None = None
    """The client's index (its seed slot), fixed at ``fml credentials init`` in the order of
    ``--clients``: the server gives it this index whoever connects first."""


@dataclass(frozen=True)
class Registry:
    """The clients admitted to a run, by id and by token digest."""

    clients: dict[str, ClientRecord] = field(default_factory=dict)
    _by_digest: dict[str, ClientRecord] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # A lookup by the token's SHA-256 (one hash and one dict probe per call, whatever the
        # registry's size): what is compared is a digest, which tells nothing about a token.
        object.__setattr__(self, "_by_digest", {c.token_sha256: c for c in self.clients.values()
                                                if c.token_sha256 is not None})

    def by_token(self, token: str) -> ClientRecord | None:
        return self._by_digest.get(hash_token(token))


def parse_registry(text: str, source: str) -> Registry:
    """Parse a registry; every problem raises :class:`CredentialsError` naming ``source`` and the key."""
    if len(text) > _MAX_REGISTRY_BYTES:
        raise CredentialsError(f"{source}: registry larger than {_MAX_REGISTRY_BYTES} bytes")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CredentialsError(f"{source}: not TOML: {e}") from None
    unknown = sorted(set(doc) - {"clients"})
    if unknown:
        raise CredentialsError(f"{source}: unknown top-level key {unknown[0]!r} (only [clients.ID])")
    table = doc.get("clients", {})
    if not isinstance(table, dict):
        raise CredentialsError(f"{source}: 'clients' must be a table of [clients.ID] entries")
    out: dict[str, ClientRecord] = {}
    digests: dict[str, str] = {}
    indices: dict[int, str] = {}
    for cid, entry in table.items():
        where = f"{source}: clients.{cid[:40]}"
        try:
            check_client_id(cid)
        except CredentialsError as e:
            raise CredentialsError(f"{where}: {e}") from None
        if not isinstance(entry, dict):
            raise CredentialsError(f"{where}: must be a table")
        extra = sorted(set(entry) - {"token_sha256", "revoked", "index"})
        if extra:
            raise CredentialsError(f"{where}: unknown key {extra[0]!r}")
        digest = entry.get("token_sha256")
        if digest is not None and (not isinstance(digest, str) or not _HEX64.match(digest)):
            raise CredentialsError(f"{where}.token_sha256: must be 64 lowercase hex digits")
        revoked = entry.get("revoked", False)
        if not isinstance(revoked, bool):
            raise CredentialsError(f"{where}.revoked: must be true or false")
        if digest is not None:
            if digest in digests:
                raise CredentialsError(f"{where}.token_sha256: same token as clients."
                                       f"{digests[digest]}")
            digests[digest] = cid
        index = entry.get("index")
        if index is not None:
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < 1 << 31:
                raise CredentialsError(f"{where}.index: must be an integer in [0, 2^31)")
            if index in indices:
                raise CredentialsError(f"{where}.index: {index} is clients.{indices[index]}'s too")
            indices[index] = cid
        out[cid] = ClientRecord(cid, digest, revoked, index)
    return Registry(out)


def load_registry(path: str | Path) -> Registry:
    p = Path(path)
    try:
        data = p.read_bytes()[:_MAX_REGISTRY_BYTES + 1]
        text = data.decode()
    except OSError as e:
        raise CredentialsError(f"{p}: cannot read the client registry: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise CredentialsError(f"{p}: the client registry is not UTF-8 text") from None
    return parse_registry(text, str(p))


def render_registry(reg: Registry) -> str:
    lines = ["# fmlirl client registry: the clients admitted to this federation.",
             "# Written by `fml credentials`; revoke with `fml credentials revoke --out DIR ID`.", ""]
    for cid in sorted(reg.clients):
        c = reg.clients[cid]
        lines.append(f'[clients."{cid}"]')
        if c.token_sha256 is not None:
            lines.append(f'token_sha256 = "{c.token_sha256}"')
        if c.index is not None:
            lines.append(f"index = {c.index}")
        lines += [f"revoked = {'true' if c.revoked else 'false'}", ""]
    return "\n".join(lines)


# -- certificates ---------------------------------------------------------------------------
def _write(path: Path, data: bytes, private: bool) -> None:
    """Write atomically; private files are created 0600."""
    write_atomic(path, data, 0o600 if private else 0o644)


def _new_key() -> object:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: object) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM,  # type: ignore[attr-defined]
                             serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _sans(names: Iterable[str]) -> list[object]:
    out: list[object] = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return out


def _cert(subject_cn: str, key: object, issuer_cert: object | None, issuer_key: object,
          days: int, *, ca: bool = False, server_names: Sequence[str] = (),
          client: bool = False) -> object:
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fmlirl"),
                      x509.NameAttribute(NameOID.COMMON_NAME, subject_cn)])
    now = dt.datetime.now(dt.UTC)
    pub = key.public_key()  # type: ignore[attr-defined]
    b = (x509.CertificateBuilder().subject_name(name)
         .issuer_name(name if issuer_cert is None else issuer_cert.subject)  # type: ignore[attr-defined]
         .public_key(pub).serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
         .add_extension(x509.SubjectKeyIdentifier.from_public_key(pub), critical=False))
    if ca:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                          content_commitment=False, key_encipherment=False,
                                          data_encipherment=False, key_agreement=False,
                                          encipher_only=False, decipher_only=False), critical=True)
    else:
        usages = [ExtendedKeyUsageOID.SERVER_AUTH] if server_names else []
        if client:
            usages.append(ExtendedKeyUsageOID.CLIENT_AUTH)
        b = b.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        if server_names:
            b = b.add_extension(x509.SubjectAlternativeName(_sans(server_names)),  # type: ignore[arg-type]
                                critical=False)
    return b.sign(issuer_key, hashes.SHA256())  # type: ignore[arg-type]


def _cert_pem(cert: object) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)  # type: ignore[attr-defined]


def _load_ca(out: Path) -> tuple[object, object]:
    try:
        cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
        key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), password=None)
    except (OSError, ValueError) as e:
        raise CredentialsError(f"{out}/ca.pem, ca.key: cannot load the CA: {e}") from None
    return cert, key


@dataclass
class InitReport:
    created: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)


def init_deployment(out: str | Path, clients: Sequence[str], server_names: Sequence[str],
                    days: int = 365, owner: tuple[int, int] | None = None) -> InitReport:
    """Create whatever of the layout above is missing under ``out``; returns what was made."""
    out = Path(out)
    for c in clients:
        check_client_id(c)
    if len(set(clients)) != len(clients):
        raise CredentialsError(f"client ids repeat: {list(clients)}")
    reserved = {"server", HEALTH_CN}
    bad = sorted(reserved & set(clients))
    if bad:
        raise CredentialsError(f"client id {bad[0]!r} is reserved")
    if days < 1:
        raise CredentialsError(f"days must be >= 1, got {days}")
    rep = InitReport()
    out.mkdir(parents=True, exist_ok=True)
    if (out / "ca.pem").exists():
        ca_cert, ca_key = _load_ca(out)
        rep.kept.append("ca")
    else:
        ca_key = _new_key()
        ca_cert = _cert("fmlirl deployment CA", ca_key, None, ca_key, days * 10, ca=True)
        _write(out / "ca.key", _key_pem(ca_key), private=True)
        _write(out / "ca.pem", _cert_pem(ca_cert), private=False)
        rep.created.append("ca")
    ca_pem = _cert_pem(ca_cert)
    sdir = out / "server"
    reg_path = sdir / "clients.toml"
    if (sdir / "server.pem").exists():
        rep.kept.append("server")
    else:
        sdir.mkdir(mode=0o700, exist_ok=True)
        names = list(server_names) or ["localhost", "127.0.0.1", "server"]
        key = _new_key()
        _write(sdir / "server.key", _key_pem(key), private=True)
        _write(sdir / "server.pem", _cert_pem(_cert(names[0], key, ca_cert, ca_key, days,
                                                    server_names=names)), private=False)
        hkey = _new_key()
        _write(sdir / "health.key", _key_pem(hkey), private=True)
        _write(sdir / "health.pem", _cert_pem(_cert(HEALTH_CN, hkey, ca_cert, ca_key, days,
                                                    client=True)), private=False)
        _write(sdir / "ca.pem", ca_pem, private=False)
        rep.created.append("server")
    reg = load_registry(reg_path) if reg_path.exists() else Registry()
    records = dict(reg.clients)
    taken = {r.index for r in records.values() if r.index is not None}
    for cid in clients:
        cdir = out / cid
        if (cdir / "client.pem").exists() and cid in records:
            rep.kept.append(cid)
            continue
        cdir.mkdir(mode=0o700, exist_ok=True)
        key = _new_key()
        token = secrets.token_urlsafe(32)
        _write(cdir / "client.key", _key_pem(key), private=True)
        _write(cdir / "client.pem", _cert_pem(_cert(cid, key, ca_cert, ca_key, days, client=True)),
               private=False)
        _write(cdir / "ca.pem", ca_pem, private=False)
        _write(cdir / "token", (token + "\n").encode(), private=True)
        _write(cdir / "client_id", (cid + "\n").encode(), private=False)
        index = records[cid].index if cid in records else None
        if index is None:  # the lowest free one, in the order of --clients
            index = min(set(range(len(taken) + 1)) - taken)
            taken.add(index)
        records[cid] = ClientRecord(cid, hash_token(token), False, index)
        rep.created.append(cid)
    _write(reg_path, render_registry(Registry(records)).encode(), private=True)
    if owner is not None:
        for p in [out, *out.rglob("*")]:
            os.chown(p, *owner)
    return rep


def revoke_client(out: str | Path, client_id: str, revoked: bool = True) -> None:
    """Mark ``client_id`` (un)revoked in ``out/server/clients.toml``, atomically."""
    reg_path = Path(out) / "server" / "clients.toml"
    reg = load_registry(reg_path)
    if client_id not in reg.clients:
        raise CredentialsError(f"{reg_path}: no client {client_id!r} (clients: "
                               f"{', '.join(sorted(reg.clients)) or 'none'})")
    records = dict(reg.clients)
    old = records[client_id]
    records[client_id] = ClientRecord(old.client_id, old.token_sha256, revoked, old.index)
    st = reg_path.stat()
    _write(reg_path, render_registry(Registry(records)).encode(), private=True)
    os.chown(reg_path, st.st_uid, st.st_gid)


def certificate_cn(pem: bytes) -> str:
    """The common name of a PEM certificate (the identity mutual TLS proves)."""
    cert = x509.load_pem_x509_certificate(pem)
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


# -- signing with a site's credential (secure aggregation's adverts) ------------------------
MAX_CERT_BYTES = 8192
"""The largest site certificate (DER) an advert may carry."""


def site_certificate(cert_pem: bytes) -> bytes:
    """The DER of the first (leaf) certificate of a PEM chain: what an advert carries."""
    try:
        return x509.load_pem_x509_certificate(cert_pem).public_bytes(serialization.Encoding.DER)
    except ValueError as e:
        raise CredentialsError(f"the client certificate cannot be read: {e}") from None


def sign_as_site(key_pem: bytes, message: bytes) -> bytes:
    """``message`` signed with a site's private key (PEM): ECDSA-SHA256 for EC keys (what
    ``fml credentials init`` makes), Ed25519 as is."""
    try:
        key = serialization.load_pem_private_key(key_pem, password=None)
    except (ValueError, TypeError) as e:
        raise CredentialsError(f"the client private key cannot be read: {e}") from None
    if isinstance(key, ec.EllipticCurvePrivateKey):
        return key.sign(message, ec.ECDSA(hashes.SHA256()))
    if isinstance(key, ed25519.Ed25519PrivateKey):
        return key.sign(message)
    raise CredentialsError(f"a {type(key).__name__} cannot sign adverts (EC or Ed25519 keys only)")


def verify_site_signature(cert_der: bytes, signature: bytes, message: bytes, client_id: str,
                          ca_pem: bytes | None) -> None:
    """Refuse (:class:`CredentialsError` naming ``client_id``) a signature of ``message`` unless
    it verifies under a certificate that the run's CA (``ca_pem``; None: the chain is not
    checked) issued, now valid, for TLS clients, to exactly ``client_id``, a site's id (not the
    server's or the health probe's)."""
    who = f"site {client_id[:40]!r}"
    if not cert_der or not signature:
        raise CredentialsError(f"{who}: the advert is not signed")
    if len(cert_der) > MAX_CERT_BYTES or len(signature) > 512:
        raise CredentialsError(f"{who}: a certificate of {len(cert_der)} bytes or a signature of "
                               f"{len(signature)} (at most {MAX_CERT_BYTES} and 512)")
    try:
        cert = x509.load_der_x509_certificate(cert_der)
        cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        ca = cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except (ValueError, x509.ExtensionNotFound) as e:
        raise CredentialsError(f"{who}: not a site certificate: {e}") from None
    cn = str(cns[0].value) if cns else ""
    if cn != client_id or cn in ("server", HEALTH_CN):
        raise CredentialsError(f"{who}: the certificate is {cn[:40]!r}'s")
    if ca or ExtendedKeyUsageOID.CLIENT_AUTH not in eku:
        raise CredentialsError(f"{who}: the certificate is not a TLS client's")
    now = dt.datetime.now(dt.UTC)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise CredentialsError(f"{who}: the certificate is not valid now")
    try:
        if ca_pem is not None:
            cert.verify_directly_issued_by(x509.load_pem_x509_certificate(ca_pem))
        key = cert.public_key()
        if isinstance(key, ec.EllipticCurvePublicKey):
            key.verify(signature, message, ec.ECDSA(hashes.SHA256()))
        elif isinstance(key, ed25519.Ed25519PublicKey):
            key.verify(signature, message)
        else:
            raise CredentialsError(f"{who}: a {type(key).__name__} cannot sign adverts")
    except InvalidSignature:
        raise CredentialsError(f"{who}: the signature does not verify (keys substituted, or a "
                               "certificate the run's CA did not issue)") from None
    except (ValueError, TypeError) as e:
        raise CredentialsError(f"{who}: the certificate's issuer is not the run's CA: {e}") from None
