"""``fml-client``: take part in a federated run with one private shard.

    fml-client --data shard.npz --server HOST:PORT --credentials DIR [--env ENV]
               [--client-id ID] [--index I] [--seed S]

``--credentials DIR`` is this client's directory from ``fml credentials init`` (CA, its
certificate and key for mutual TLS, its token, its id, which is the default ``--client-id``);
``--ca``/``--cert``/``--key``/``--token-file`` name the files one by one. Plaintext only with
``--insecure``. A server that refuses our credentials (UNAUTHENTICATED, PERMISSION_DENIED)
ends the client with status 1 and the server's reason.

The shard is loaded and checked against the environment before anything is sent; a bad shard
exits with status 2 and one line naming the file and the field. ``--env`` defaults to the
shard's ``meta.env_id``. The server assigns every client_id a stable index i (the lowest free
one, or ``--index``) and the client seeds its learner with ``client_seed(seed, i)``, exactly as
client i of ``fml simulate``; a client that rejoins (after its own or the server's restart)
keeps its index. The run seed and every learner setting come from the server (``--seed`` only
checks it).

``--max-epsilon E`` gives the client a privacy budget of its own, whatever the server says: a
ledger (``--privacy-ledger FILE``, default ``DATA.privacy-ledger.json`` beside the shard; strict
JSON, tied to the shard by its SHA-256) counts every noisy reward step its demonstrations went
through, in this run and earlier ones, with the mechanism of each (noise multiplier, sample rate,
clip), and epsilon at ``--dp-delta`` (1e-5) by this client's ``--dp-accountant`` (pld) for
replace-one neighbours (irl/dp.py). The client refuses a run without DP, one whose declared
target is beyond E, or whose first round would spend beyond E, and leaves the run before any
round that would. Exit status: 0 when the run finished, 1 when the server refused us or stayed
unreachable, or this client's budget refused the run or its next round, 2 for a bad shard,
ledger or flags, 130 after Ctrl-C and 143 after SIGTERM (``docker stop``), both of which send
Leave first.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import socket
import sys
from pathlib import Path

from fmlirl.common.signals import exit_status, stop_on_sigterm, stopped_by

LOG_LEVELS = ("debug", "info", "warning", "error")


class _Defaults(argparse.HelpFormatter):
    """Every flag's help ends with its default, where it has one and the help does not say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default not in (None, False, argparse.SUPPRESS) and "default" not in text:
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fml-client", description="F-ML-IRL federation client",
                                formatter_class=_Defaults)
    p.add_argument("--data", required=True, help="this client's demonstration shard (.npz)")
    p.add_argument("--server", required=True, help="HOST:PORT of fml-server")
    p.add_argument("--env", help="environment id (default: the shard's meta.env_id)")
    p.add_argument("--client-id", help="stable id of this client (default: the credentials' "
                   "client_id, else HOST-PID)")
    p.add_argument("--index", type=int, help="ask for client index I (seed slot seed*1000+I)")
    p.add_argument("--seed", type=int, help="expected run seed (checked against the server's)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu",
                   help="where SAC and the reward net compute (auto: cuda if torch sees one); "
                   "what goes on the wire is the same on every device")
    p.add_argument("--give-up-s", type=float, default=120.0,
                   help="stop retrying an unreachable server after this long")
    p.add_argument("--log-level", default="info", choices=LOG_LEVELS, help="log level")
    p.add_argument("--insecure", action="store_true",
                   help="plaintext gRPC (no TLS); only for loopback tests and demos")
    p.add_argument("--credentials", metavar="DIR",
                   help="this client's directory from `fml credentials init`")
    p.add_argument("--ca", help="CA certificate (PEM) the server's certificate must chain to")
    p.add_argument("--cert", help="client certificate (PEM), for mutual TLS")
    p.add_argument("--key", help="client private key (PEM), for mutual TLS")
    p.add_argument("--token-file", help="file holding this client's bearer token")
    p.add_argument("--tls-server-name", help="name the server's certificate must carry, when it "
                   "differs from the host in --server")
    p.add_argument("--max-epsilon", type=float, help="this client's own privacy budget: refuse "
                   "any run or round that would take its demonstrations' epsilon beyond it")
    p.add_argument("--dp-delta", type=float, default=1e-5,
                   help="the delta of --max-epsilon (default 1e-5)")
    p.add_argument("--dp-accountant", choices=("pld", "rdp"), default="pld",
                   help="how this client computes its epsilon (default pld, the tighter)")
    p.add_argument("--privacy-ledger", metavar="FILE", help="this client's privacy ledger "
                   "(default: DATA.privacy-ledger.json beside the shard)")
    return p


def main(argv: list[str] | None = None) -> int:
    stop_on_sigterm()  # docker stop / Kubernetes: Leave, as on Ctrl-C
    try:
        return _main(argv)
    except KeyboardInterrupt as e:  # before joining (loading, checking): nothing to leave
        print(f"fml-client: {stopped_by(e)}", file=sys.stderr)
        return exit_status(e)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    # start-up: fml-client --help and a bad flag answer at once, not after torch, gymnasium and
    # grpc load (~2.5 s), so the rest is imported here, once the flags are known
    import grpc
    import torch
    from gymnasium import error as gym_error

    from fmlirl.client.security import SecurityError, resolve_client_security
    from fmlirl.client.session import Backoff, ClientError, Session, run_client
    from fmlirl.common.logs import configure_logging
    from fmlirl.common.shards import ShardError, load_shard
    from fmlirl.common.wire import WireError
    from fmlirl.irl.device import DeviceUnavailableError, use_device
    from fmlirl.irl.dp import LedgerError, PrivacyBudget
    from fmlirl.irl.factory import space_spec

    torch.set_num_threads(args.threads)
    configure_logging(args.log_level)
    try:
        use_device(args.device)
    except DeviceUnavailableError as e:
        print(f"fml-client: error: {e}", file=sys.stderr)
        return 2
    try:
        shard = load_shard(args.data)
        env_id = args.env or shard.meta["env_id"]
        try:
            space = space_spec(env_id)
        except (gym_error.Error, ValueError) as e:
            raise ShardError(args.data, None if args.env else "meta",
                             f"env_id {env_id!r}{' (--env)' if args.env else ''} is not a known "
                             f"environment ({e})") from None
        shard = load_shard(args.data, space)
    except ShardError as e:
        print(f"fml-client: error: {e}", file=sys.stderr)
        return 2
    if args.index is not None and args.index < 0:
        print("fml-client: error: --index must be >= 0", file=sys.stderr)
        return 2
    try:
        security = resolve_client_security(args.insecure, args.credentials, args.ca, args.cert,
                                           args.key, args.token_file, args.tls_server_name)
    except SecurityError as e:
        print(f"fml-client: error: {e}", file=sys.stderr)
        return 2
    if security.insecure:
        print("fml-client: warning: plaintext gRPC (--insecure): the models and the token travel "
              "unencrypted", file=sys.stderr)
    budget = None
    if args.max_epsilon is not None or args.privacy_ledger:
        if args.max_epsilon is None or not args.max_epsilon > 0 or not 0 < args.dp_delta < 1:
            print("fml-client: error: --max-epsilon must be given and positive with "
                  "--privacy-ledger, and 0 < --dp-delta < 1", file=sys.stderr)
            return 2
        data = Path(args.data)
        ledger = Path(args.privacy_ledger or data.with_name(data.name + ".privacy-ledger.json"))
        try:
            budget = PrivacyBudget(ledger, args.max_epsilon, args.dp_delta, args.dp_accountant,
                                   hashlib.sha256(data.read_bytes()).hexdigest())
        except LedgerError as e:
            print(f"fml-client: error: {e}", file=sys.stderr)
            return 2
    client_id = args.client_id or security.client_id or f"{socket.gethostname()}-{os.getpid()}"
    session = Session(args.server, client_id, shard, space, args.index,
                      Backoff(give_up_s=args.give_up_s), security=security)
    try:
        return run_client(session, env_id, args.seed, budget)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (common/signals.py)
        # Leave, so that the server stops waiting for this site instead of showing it training
        how = stopped_by(e)
        if not session.session_id:  # stopped before the server's Join reply came
            print(f"fml-client: {how} before joining the run on {args.server}", file=sys.stderr)
        else:
            left = "left" if session.leave(how) else "could not tell the server it left"
            print(f"fml-client: {how}; {left} the run on {args.server} (start it again to rejoin "
                  "with the same index)", file=sys.stderr)
        return exit_status(e)
    except (ClientError, WireError, grpc.RpcError) as e:
        if isinstance(e, grpc.RpcError):
            code = e.code()
            detail = f"server {args.server}: {code.name}: {e.details()}"
            if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                detail += f" (gave up after --give-up-s {args.give_up_s:g})"
        else:
            detail = str(e)
        print(f"fml-client: error: {detail}", file=sys.stderr)
        return 1
    finally:
        session.close()


if __name__ == "__main__":
    raise SystemExit(main())
