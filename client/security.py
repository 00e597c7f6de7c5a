"""A client's transport credentials: the CA it trusts, its certificate and its bearer token.

``--credentials DIR`` is the client directory made by ``fml credentials init`` (``ca.pem``,
``client.pem``, ``client.key``, ``token``, ``client_id``); ``--ca``/``--cert``/``--key``/
``--token-file`` name the files one by one and override the directory's. Plaintext only with
``--insecure``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import grpc


class SecurityError(ValueError):
    """Client credentials that cannot be used; the message names the file."""


@dataclass(frozen=True)
class ClientSecurity:
    insecure: bool
    root_ca: bytes | None = None
    cert_chain: bytes | None = None
    private_key: bytes | None = None
    token: str | None = None
    client_id: str | None = None
    """The id the credentials were issued for (``client_id`` file), if known."""
    server_name: str | None = None
    """Name to check the server's certificate against, when it differs from the target host."""

    def channel_credentials(self) -> grpc.ChannelCredentials | None:
        if self.insecure:
            return None
        return grpc.ssl_channel_credentials(root_certificates=self.root_ca,
                                            private_key=self.private_key,
                                            certificate_chain=self.cert_chain)

    def metadata(self) -> tuple[tuple[str, str], ...]:
        return (("authorization", f"Bearer {self.token}"),) if self.token else ()


def _read(path: Path, what: str, pem: bool = True) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SecurityError(f"{path}: cannot read the {what}: {e.strerror or e}") from None
    if pem and b"-----BEGIN " not in data:
        raise SecurityError(f"{path}: the {what} is not PEM")
    return data


def resolve_client_security(insecure: bool, credentials: str | None = None, ca: str | None = None,
                            cert: str | None = None, key: str | None = None,
                            token_file: str | None = None,
                            server_name: str | None = None) -> ClientSecurity:
    """Read the files the flags name; raises :class:`SecurityError` naming the file."""
    d = Path(credentials) if credentials else None
    if d is not None and not d.is_dir():
        raise SecurityError(f"--credentials {d}: not a directory (one client's directory made by "
                            "`fml credentials init`)")

    def pick(explicit: str | None, name: str) -> Path | None:
        if explicit:
            return Path(explicit)
        if d is not None and (d / name).exists():
            return d / name
        return None

    ca_p, cert_p, key_p = pick(ca, "ca.pem"), pick(cert, "client.pem"), pick(key, "client.key")
    token_p, id_p = pick(token_file, "token"), pick(None, "client_id")
    token = None
    if token_p is not None:
        try:
            token = _read(token_p, "token", pem=False).decode().strip()
        except UnicodeDecodeError:
            raise SecurityError(f"{token_p}: the token is not text") from None
        if not token or any(c.isspace() for c in token):
            raise SecurityError(f"{token_p}: the token must be one word")
    client_id = None
    if id_p is not None:
        client_id = _read(id_p, "client id", pem=False).decode(errors="replace").strip() or None
    if insecure:
        if ca_p or cert_p:
            raise SecurityError("--insecure together with TLS files: choose one")
        return ClientSecurity(True, token=token, client_id=client_id)
    if ca_p is None:
        raise SecurityError("fml-client needs TLS: --credentials DIR (made by `fml credentials "
                            "init`) or --ca CA.pem; plaintext only with --insecure")
    if (cert_p is None) != (key_p is None):
        raise SecurityError("--cert and --key go together (mutual TLS)")
    return ClientSecurity(False, _read(ca_p, "CA certificate"),
                          _read(cert_p, "client certificate") if cert_p else None,
                          _read(key_p, "client private key") if key_p else None,
                          token, client_id, server_name)
