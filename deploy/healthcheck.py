#!/usr/bin/env python3
"""Exit 0 when the gRPC server at HOST:PORT (default 127.0.0.1:50051) reports SERVING.

    fml-healthcheck [HOST:PORT] [--credentials DIR] [--server-name NAME] [--timeout S]

The standard gRPC health service (grpc.health.v1), which ``fml-server`` registers; installed in
the image as ``/usr/local/bin/fml-healthcheck`` and used by the compose file's healthcheck.
``--credentials DIR`` is the server's directory from ``fml credentials init``: the probe trusts
its ``ca.pem`` and, for mutual TLS, presents ``health.pem``/``health.key`` (a certificate the
registry does not list: the Federation service refuses it, only health answers). Without it the
probe speaks plaintext (a server started with ``--insecure``).
Exit status: 0 serving, 1 not serving or unreachable, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml-healthcheck", description=__doc__.splitlines()[0])
    p.add_argument("target", nargs="?", default="127.0.0.1:50051", help="HOST:PORT")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the answer")
    p.add_argument("--credentials", metavar="DIR", help="the server's credentials directory")
    p.add_argument("--server-name", help="name the server certificate must carry (default: the host)")
    args = p.parse_args(argv)

    options = [("grpc.ssl_target_name_override", args.server_name)] if args.server_name else []
    if args.credentials:
        d = Path(args.credentials)
        try:
            ca = (d / "ca.pem").read_bytes()
            key, cert = ((d / "health.key").read_bytes(), (d / "health.pem").read_bytes()) if (
                d / "health.pem").is_file() else (None, None)
        except OSError as e:
            print(f"fml-healthcheck: {d}: {e.strerror or e}", file=sys.stderr)
            return 2
        creds = grpc.ssl_channel_credentials(ca, key, cert)
    try:
        with (grpc.secure_channel(args.target, creds, options) if args.credentials
              else grpc.insecure_channel(args.target, options)) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=""), timeout=args.timeout)
    except grpc.RpcError as e:
        print(f"fml-healthcheck: {args.target}: {e.code().name}", file=sys.stderr)
        return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    print(f"fml-healthcheck: {args.target}: {status}")
    return 0 if reply.status == health_pb2.HealthCheckResponse.SERVING else 1


if __name__ == "__main__":
    raise SystemExit(main())
