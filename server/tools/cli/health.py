"""``recede health``: a server's gRPC health."""

from __future__ import annotations

import argparse
import sys

from recede.server.tools.cli.options import client_security, client_security_options, usage_error
from recede.server.tools.exit_codes import EXIT_FAILED, EXIT_USAGE


def add(sub: argparse._SubParsersAction) -> None:
    """``recede health``: a server's gRPC health."""
    p = sub.add_parser(
        "health",
        help="check a server's gRPC health (exit 0 when serving)",
        description="Call grpc.health.v1.Health/Check on ADDRESS. Exit 0 when SERVING, 1 when "
        "not, 2 when unreachable. Docker's HEALTHCHECK uses it.",
    )
    p.add_argument("address", nargs="?", default="127.0.0.1:50051",
                   help="HOST:PORT (default 127.0.0.1:50051)")
    p.add_argument("--service", default="",
                   help="service to check: '' (the server), recede.v1.Agent, or "
                   "recede.v1.Agent/AGENT_ID")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds (default 5)")
    client_security_options(p)
    p.set_defaults(run=_cmd_health)

def _cmd_health(args: argparse.Namespace) -> int:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from recede.client.channel import open_channel

    try:
        channel = open_channel(args.address, **client_security(args))
    except ValueError as e:
        usage_error(str(e))
    with channel:
        stub = health_pb2_grpc.HealthStub(channel)
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=args.service),
                               timeout=args.timeout)
        except grpc.RpcError as e:
            print(f"recede health: {args.address}: {e.code().name}: {e.details()}",
                  file=sys.stderr)
            return EXIT_USAGE
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    print(f"{args.address} {args.service or '(server)'}: {status}")
    return 0 if reply.status == health_pb2.HealthCheckResponse.SERVING else EXIT_FAILED
