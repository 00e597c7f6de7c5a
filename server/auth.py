"""Who may call the server: transport security and the per-call identity check.

:func:`resolve_security` turns the settings into a :class:`ServerSecurity` (certificates read,
registry parsed, every problem a :class:`ConfigError` naming the file). :class:`Authenticator`
tells, for every RPC, which registered client is calling:

* with mutual TLS the handshake already proved a certificate signed by the deployment CA; its
  common name is the caller's identity;
* a bearer token (``authorization: Bearer ...`` metadata) names a registry entry by its SHA-256
  digest; with mutual TLS as well, token and certificate must name the same client;
* an identity not in the registry is refused with UNAUTHENTICATED, a revoked one with
  PERMISSION_DENIED. The servicer then refuses (PERMISSION_DENIED) a Join under another client's
  id and any session call on a session that belongs to another client.

The registry file is re-read when its modification time or size changes, so ``fml credentials
revoke`` takes effect on the next call; a registry that became unreadable keeps the last good one
(and is logged). With ``insecure`` and no registry there is no authentication at all.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path

import grpc

from fmlirl.common.config import ConfigError
from fmlirl.common.credentials import (
    CredentialsError,
    Registry,
    credential_file,
    load_registry,
    read_credential,
)
from fmlirl.common.logs import get_logger
from fmlirl.common.wire import show
from fmlirl.server.settings import ServerSettings

log = get_logger("fmlirl.server")
TOKEN_HEADER = "authorization"


class AuthError(Exception):
    """A call refused for who made it; ``code`` is the gRPC status to answer with."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class ServerSecurity:
    """What the server listens with and whom it admits."""

    insecure: bool
    cert_chain: bytes | None = None
    private_key: bytes | None = None
    client_ca: bytes | None = None
    registry_path: Path | None = None

    @property
    def mutual_tls(self) -> bool:
        return self.client_ca is not None

    def server_credentials(self) -> grpc.ServerCredentials | None:
        """TLS credentials for ``add_secure_port``; None in insecure mode."""
        if self.insecure:
            return None
        assert self.cert_chain is not None and self.private_key is not None
        return grpc.ssl_server_credentials([(self.private_key, self.cert_chain)],
                                           root_certificates=self.client_ca,
                                           require_client_auth=self.client_ca is not None)

    def describe(self) -> str:
        if self.insecure:
            auth = "tokens" if self.registry_path else "NO authentication"
            return f"plaintext (insecure), {auth}"
        return ("mutual TLS" if self.mutual_tls else "TLS") + (
            " + tokens" if self.registry_path else "")


def resolve_security(s: ServerSettings) -> ServerSecurity:
    """The server's transport and admission from its settings; ConfigError names what is wrong."""
    d = Path(s.credentials_dir) if s.credentials_dir else None
    if d is not None and not d.is_dir():
        raise ConfigError(f"credentials_dir {d}: not a directory (make one with `fml credentials "
                          "init --out DIR`; the server uses DIR/server)")

    cert = credential_file(s.tls_cert, d, "server.pem")
    key = credential_file(s.tls_key, d, "server.key")
    client_ca = credential_file(s.tls_client_ca, d, "ca.pem")
    reg_path = credential_file(s.clients_file, d, "clients.toml")
    try:
        if reg_path is not None:
            load_registry(reg_path)
        if s.insecure:
            if cert is not None or s.tls_client_ca:
                raise ConfigError("insecure=true together with TLS certificates: choose one")
            return ServerSecurity(True, registry_path=reg_path)
        if cert is None or key is None:
            raise ConfigError("fml-server needs TLS: --credentials-dir DIR/server (made by `fml "
                              "credentials init --out DIR`) or --tls-cert and --tls-key; plaintext "
                              "only with --insecure")
        if reg_path is None:
            raise ConfigError("fml-server needs a client registry to know whom to admit: "
                              "--clients-file (or clients.toml in --credentials-dir)")
        return ServerSecurity(False, read_credential(cert, "server certificate"),
                              read_credential(key, "server private key"),
                              read_credential(client_ca, "client CA certificate") if client_ca else None,
                              reg_path)
    except CredentialsError as e:
        raise ConfigError(str(e)) from None


class Authenticator:
    """Maps a call's credentials to a registered client id (thread-safe)."""

    def __init__(self, security: ServerSecurity) -> None:
        self.security = security
        self._lock = threading.Lock()
        self._stamp: tuple[int, int] | None = None
        self._registry: Registry | None = None
        if security.registry_path is not None:
            self._refresh()

    @property
    def enabled(self) -> bool:
        return self.security.registry_path is not None

    def _refresh(self) -> Registry | None:
        path = self.security.registry_path
        if path is None:
            return None
        with self._lock:
            try:
                st = os.stat(path)
                stamp = (st.st_mtime_ns, st.st_size)
            except OSError as e:
                if self._registry is None:
                    raise AuthError(grpc.StatusCode.UNAVAILABLE, "client registry unreadable") from e
                log.error("client registry unreadable; keeping the last one", path=str(path),
                          error=str(e))
                return self._registry
            if stamp != self._stamp:
                try:
                    reg = load_registry(path)
                except CredentialsError as e:
                    if self._registry is None:
                        raise
                    log.error("client registry invalid; keeping the last one", error=str(e))
                    self._stamp = stamp
                    return self._registry
                if self._registry is not None:
                    log.info("client registry reloaded", path=str(path), clients=len(reg.clients),
                             revoked=sorted(c for c, r in reg.clients.items() if r.revoked))
                self._registry, self._stamp = reg, stamp
            return self._registry

    def registered_index(self, client_id: str) -> int | None:
        """The index the client registry gives ``client_id`` (None: none given, the server
        picks the lowest free one)."""
        reg = self._refresh()
        rec = reg.clients.get(client_id) if reg is not None else None
        return rec.index if rec is not None else None

    def identify(self, context: grpc.ServicerContext) -> str | None:
        """The calling client's id, None when authentication is off; raises :class:`AuthError`."""
        reg = self._refresh()
        if reg is None:
            return None
        cert_id: str | None = None
        if self.security.mutual_tls:
            cns = context.auth_context().get("x509_common_name") or []
            if not cns:
                raise AuthError(grpc.StatusCode.UNAUTHENTICATED, "no client certificate")
            cert_id = cns[0].decode(errors="replace")
        token = None
        for k, v in context.invocation_metadata() or ():
            if k == TOKEN_HEADER:
                text = v if isinstance(v, str) else v.decode(errors="replace")
                scheme, _, token = text.partition(" ")
                if scheme.lower() != "bearer" or not token:
                    raise AuthError(grpc.StatusCode.UNAUTHENTICATED,
                                    "authorization metadata must be 'Bearer <token>'")
        if token is not None:
            rec = reg.by_token(token)
            if rec is None:
                raise AuthError(grpc.StatusCode.UNAUTHENTICATED, "unknown token")
            if cert_id is not None and cert_id != rec.client_id:
                raise AuthError(grpc.StatusCode.PERMISSION_DENIED,
                                f"the certificate names {cert_id!r}, the token {rec.client_id!r}")
        elif cert_id is not None:
            found = reg.clients.get(cert_id)
            if found is None:
                raise AuthError(grpc.StatusCode.UNAUTHENTICATED,
                                f"client {show(cert_id)} is not in the registry")
            if found.token_sha256 is not None:
                raise AuthError(grpc.StatusCode.UNAUTHENTICATED,
                                f"client {show(cert_id)} must also send its token")
            rec = found
        else:
            raise AuthError(grpc.StatusCode.UNAUTHENTICATED, "no credentials: send "
                            "'authorization: Bearer <token>'")
        if rec.revoked:
            raise AuthError(grpc.StatusCode.PERMISSION_DENIED, f"client {rec.client_id!r} is revoked")
        return rec.client_id
