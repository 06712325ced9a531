"""``recede serve``: the agent server, with its Zenoh streams."""

from __future__ import annotations

import argparse
import sys

from recede.server.engine.background import BACKGROUND_RESERVED_CPUS
from recede.server.rpc.client_models import DEFAULT_MAX_MODEL_MIB, MIB
from recede.server.tools.cli.options import server_security, task_paths
from recede.server.tools.exit_codes import EXIT_USAGE


def add(sub: argparse._SubParsersAction) -> None:
    """``recede serve``: the agent server, with its Zenoh streams."""
    p = sub.add_parser(
        "serve",
        help="run the agent server (gRPC API, Zenoh streaming)",
        description="Serve recede.v1.Agent (plus gRPC health and reflection) until SIGTERM or "
        "SIGINT. Prints 'recede listening on HOST:PORT' once ready. Binds loopback unless told "
        "otherwise.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=50051, help="port (default 50051; 0 picks one)")
    p.add_argument("--workers", type=int, default=8, help="RPC worker threads (default 8)")
    p.add_argument("--max-agents", type=int, default=16, help="agents at once (default 16)")
    p.add_argument("--max-model-memory", type=float, default=DEFAULT_MAX_MODEL_MIB, metavar="MB",
                   help="memory (MiB) one client model sent with CreateAgent may make the server "
                   "hold, estimated from the model before it compiles; a larger one is refused "
                   f"with RESOURCE_EXHAUSTED (default {DEFAULT_MAX_MODEL_MIB})")
    p.add_argument("--reserve-cpus", type=int, default=BACKGROUND_RESERVED_CPUS, metavar="N",
                   help="CPUs background planning leaves to requests and the rest of the "
                   "machine; all agents' iterations share the others, one planning thread per "
                   f"CPU (default {BACKGROUND_RESERVED_CPUS}; 0 gives the planners every CPU, "
                   "e.g. when the simulator runs elsewhere)")
    task_paths(p)
    z = p.add_argument_group(
        "streaming", "Every agent's state, action, plan, traces, costs and stats are published "
        "over Eclipse Zenoh under recede/SERVER_ID/AGENT_ID/... (see proto/recede/v1/stream.proto)."
        " By default an embedded peer listens on tcp/127.0.0.1:ZENOH_PORT only, with multicast "
        "scouting and gossip off.")
    z.add_argument("--zenoh-port", type=int, default=7447,
                   help="loopback port of the default Zenoh peer (default 7447; 0 picks a free "
                   "one)")
    z.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh JSON5 config instead of the loopback default (e.g. client mode "
                   "to a router)")
    z.add_argument("--no-zenoh", action="store_true", help="turn streaming off")
    z.add_argument("--server-id", help="SERVER_ID in stream keys (default: the host name)")
    s = p.add_argument_group(
        "security", "TLS and a bearer token for gRPC (Zenoh's own TLS, users and access rules "
        "go in --zenoh-config: see docker/zenoh/secure/). Listening beyond loopback needs both "
        "TLS and a token, or --insecure.")
    s.add_argument("--tls-cert", metavar="FILE", help="the server's certificate chain (PEM)")
    s.add_argument("--tls-key", metavar="FILE", help="the server's private key (PEM)")
    s.add_argument("--tls-client-ca", metavar="FILE",
                   help="accept only clients with a certificate signed by these CAs (PEM; "
                   "mutual TLS)")
    s.add_argument("--token-file", metavar="FILE",
                   help="require 'authorization: Bearer <token>' (the token in FILE) on every "
                   "RPC but the health service (default: $RECEDE_TOKEN, if set)")
    s.add_argument("--insecure", action="store_true",
                   help="allow --host beyond loopback without TLS and a token (a network you "
                   "trust)")
    p.set_defaults(run=_cmd_serve)

def _cmd_serve(args: argparse.Namespace) -> int:
    from recede.protocol.zenoh_config import free_loopback_port, load_config, loopback_config
    from recede.server.tools.serve import AddressInUseError, serve

    if not 0 <= args.port <= 65535:
        print(f"recede: --port must be in 0..65535, got {args.port}", file=sys.stderr)
        return EXIT_USAGE
    if args.workers < 1 or args.max_agents < 1:
        print("recede: --workers and --max-agents must be >= 1", file=sys.stderr)
        return EXIT_USAGE
    if args.reserve_cpus < 0:
        print(f"recede: --reserve-cpus must be >= 0, got {args.reserve_cpus}", file=sys.stderr)
        return EXIT_USAGE
    if not args.max_model_memory > 0:
        print(f"recede: --max-model-memory must be > 0 (MiB), got {args.max_model_memory:g}",
              file=sys.stderr)
        return EXIT_USAGE
    if args.no_zenoh and args.zenoh_config:
        print("recede: --no-zenoh and --zenoh-config exclude each other", file=sys.stderr)
        return EXIT_USAGE
    if not 0 <= args.zenoh_port <= 65535:
        print(f"recede: --zenoh-port must be in 0..65535, got {args.zenoh_port}", file=sys.stderr)
        return EXIT_USAGE
    tls, token = server_security(args)
    config = None
    if args.zenoh_config:
        config = load_config(args.zenoh_config)
    elif not args.no_zenoh:
        port = args.zenoh_port or free_loopback_port()
        config = loopback_config(listen=[f"tcp/127.0.0.1:{port}"])
    try:
        return serve(args.host, args.port, args.workers, args.max_agents, zenoh_config=config,
                     server_id=args.server_id, reserve_cpus=args.reserve_cpus, tls=tls,
                     token=token, insecure=args.insecure,
                     mutual_tls=args.tls_client_ca is not None,
                     max_model_bytes=int(args.max_model_memory * MIB))
    except AddressInUseError as e:
        if e.transport == "gRPC":
            hint = "choose another --port, or --port 0 for a free one"
        elif args.zenoh_config:
            hint = f"change the listen endpoints in {args.zenoh_config}, or use --no-zenoh"
        else:
            hint = "use --zenoh-port 0 (a free port) or --no-zenoh"
        print(f"recede: {e} (another recede serve?); {hint}", file=sys.stderr)
        return EXIT_USAGE
