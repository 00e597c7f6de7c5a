#!/usr/bin/env python3
"""Exit 0 when the gRPC server at HOST:PORT (default 127.0.0.1:50051) reports SERVING.

    fml-healthcheck [HOST:PORT] [--timeout S]

The standard gRPC health service (grpc.health.v1), which ``fml-server`` registers; installed in
the image as ``/usr/local/bin/fml-healthcheck`` and used by the compose file's healthcheck.
Exit status: 0 serving, 1 not serving or unreachable, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml-healthcheck", description=__doc__.splitlines()[0])
    p.add_argument("target", nargs="?", default="127.0.0.1:50051", help="HOST:PORT")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the answer")
    args = p.parse_args(argv)

    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    try:
        with grpc.insecure_channel(args.target) as channel:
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
