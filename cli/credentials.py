"""``fml credentials``: make and manage the certificates and tokens of a deployment.

    fml credentials init --out DIR --clients client0,client1 [--server-names server,localhost]
                         [--days 365] [--owner UID[:GID]]
    fml credentials revoke --out DIR CLIENT_ID [--undo]
    fml credentials show --out DIR

The layout is described in ``fmlirl.common.credentials``; ``init`` only creates what is missing,
so it is safe to run at every deployment start (the compose file's ``credentials`` service does).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fmlirl.common.credentials import (
    CredentialsError,
    certificate_cn,
    init_deployment,
    load_registry,
    revoke_client,
)


def _list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _owner(text: str) -> tuple[int, int]:
    uid, _, gid = text.partition(":")
    try:
        return int(uid), int(gid or uid)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--owner {text!r}: expected UID or UID:GID") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True)
    i = sub.add_parser("init", help="create the CA, the server's and the clients' credentials "
                       "(only what is missing)")
    i.add_argument("--out", required=True, help="deployment directory")
    i.add_argument("--clients", type=_list, required=True, help="comma-separated client ids")
    i.add_argument("--server-names", type=_list, default=[],
                   help="DNS names / IPs in the server certificate (default: localhost,127.0.0.1,"
                   "server); only used when the server certificate is made")
    i.add_argument("--days", type=int, default=365, help="certificate validity (CA: 10x)")
    i.add_argument("--owner", type=_owner, help="chown everything to UID[:GID] (for containers)")
    r = sub.add_parser("revoke", help="mark a client revoked in the server's registry (a running "
                       "server refuses it from its next call)")
    r.add_argument("--out", required=True)
    r.add_argument("client_id")
    r.add_argument("--undo", action="store_true", help="admit the client again")
    s = sub.add_parser("show", help="list the registry's clients")
    s.add_argument("--out", required=True)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        if args.action == "init":
            rep = init_deployment(args.out, args.clients, args.server_names, args.days, args.owner)
            print(f"fml credentials: {args.out}: created {', '.join(rep.created) or 'nothing'}"
                  + (f"; kept {', '.join(rep.kept)}" if rep.kept else ""))
            print(f"  server: fml-server --credentials-dir {args.out}/server ...")
            print(f"  client: fml-client --credentials {args.out}/<client id> --data SHARD ...")
            print(f"  keep {args.out}/ca.key off the hosts; give each host only its own directory")
        elif args.action == "revoke":
            revoke_client(args.out, args.client_id, revoked=not args.undo)
            print(f"fml credentials: {args.client_id} {'admitted' if args.undo else 'revoked'}")
        else:
            reg = load_registry(Path(args.out) / "server" / "clients.toml")
            for cid, rec in sorted(reg.clients.items()):
                pem = Path(args.out) / cid / "client.pem"
                cn = certificate_cn(pem.read_bytes()) if pem.is_file() else "-"
                print(f"{cid}\t{'revoked' if rec.revoked else 'admitted'}\t"
                      f"token={'yes' if rec.token_sha256 else 'no'}\tcert_cn={cn}")
    except (CredentialsError, OSError) as e:
        print(f"fml credentials: error: {e}", file=sys.stderr)
        return 2
    return 0
