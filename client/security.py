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

from fmlirl.common.credentials import CredentialsError, credential_file, read_credential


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


def resolve_client_security(insecure: bool, credentials: str | None = None, ca: str | None = None,
                            cert: str | None = None, key: str | None = None,
                            token_file: str | None = None,
                            server_name: str | None = None) -> ClientSecurity:
    """Read the files the flags name; raises :class:`SecurityError` naming the file."""
    d = Path(credentials) if credentials else None
    if d is not None and not d.is_dir():
        raise SecurityError(f"--credentials {d}: not a directory (one client's directory made by "
                            "`fml credentials init`)")

    try:
        return _resolve(insecure, d, ca, cert, key, token_file, server_name)
    except CredentialsError as e:
        raise SecurityError(str(e)) from None


def _resolve(insecure: bool, d: Path | None, ca: str | None, cert: str | None, key: str | None,
             token_file: str | None, server_name: str | None) -> ClientSecurity:
    ca_p, cert_p = credential_file(ca, d, "ca.pem"), credential_file(cert, d, "client.pem")
    key_p, token_p = credential_file(key, d, "client.key"), credential_file(token_file, d, "token")
    id_p = credential_file(None, d, "client_id")
    token = None
    if token_p is not None:
        try:
            token = read_credential(token_p, "token", pem=False).decode().strip()
        except UnicodeDecodeError:
            raise SecurityError(f"{token_p}: the token is not text") from None
        if not token or any(c.isspace() for c in token):
            raise SecurityError(f"{token_p}: the token must be one word")
    client_id = None
    if id_p is not None:
        client_id = read_credential(id_p, "client id", pem=False).decode(errors="replace").strip() or None
    if insecure:
        if ca_p or cert_p:
            raise SecurityError("--insecure together with TLS files: choose one")
        return ClientSecurity(True, token=token, client_id=client_id)
    if ca_p is None:
        raise SecurityError("fml-client needs TLS: --credentials DIR (made by `fml credentials "
                            "init`) or --ca CA.pem; plaintext only with --insecure")
    if (cert_p is None) != (key_p is None):
        raise SecurityError("--cert and --key go together (mutual TLS)")
    return ClientSecurity(False, read_credential(ca_p, "CA certificate"),
                          read_credential(cert_p, "client certificate") if cert_p else None,
                          read_credential(key_p, "client private key") if key_p else None,
                          token, client_id, server_name)
