"""What several commands share: option groups, their parsing and the usage error."""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from typing import NoReturn

from recede.server.tools.exit_codes import EXIT_USAGE


def parse_set(items: Sequence[str]) -> dict[str, list[float]]:
    """Settings of ``--set NAME=VALUE[,VALUE]`` options (a usage error if malformed)."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            usage_error(f"--set takes NAME=VALUE[,VALUE], got '{item}'")
        try:
            out[name.strip()] = [float(v) for v in value.split(",")]
        except ValueError:
            usage_error(f"--set {name}: values must be numbers, got '{value}'")
    return out

def usage_error(message: str) -> NoReturn:
    """Says what is wrong with the command line and exits with :data:`EXIT_USAGE`."""
    print(f"recede: {message}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)

def task_paths(p: argparse.ArgumentParser) -> None:
    """``--tasks PATH``: the user's tasks, loaded before the command runs."""
    p.add_argument("--tasks", action="append", default=[], metavar="PATH",
                   help="also load the user's tasks from PATH: a task folder (task.xml + "
                   "residual.py), a folder of them, a .py file or a module name (repeatable); "
                   "installed plugins (entry points 'recede.tasks') load by themselves")

def client_security_options(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """A gRPC client's token and TLS options (``demo --server``, ``health``)."""
    g = p.add_argument_group("security", "For a server started with --token-file (or "
                             "$RECEDE_TOKEN) and --tls-cert (see 'recede serve --help').")
    g.add_argument("--token-file", metavar="FILE",
                   help=f"{prefix}send the token in FILE as 'authorization: Bearer <token>' "
                   "(default: $RECEDE_TOKEN, if set)")
    g.add_argument("--tls-ca", metavar="FILE",
                   help=f"{prefix}connect with TLS, trusting the CA certificates in FILE (PEM)")
    g.add_argument("--tls", action="store_true",
                   help=f"{prefix}connect with TLS, trusting the system's CAs")
    g.add_argument("--tls-client-cert", metavar="FILE",
                   help=f"{prefix}present this certificate (PEM) to a server that wants one "
                   "(--tls-client-ca there); with --tls-client-key")
    g.add_argument("--tls-client-key", metavar="FILE", help="the key of --tls-client-cert")

def client_security(args: argparse.Namespace) -> dict:
    """The token and certificates a gRPC client command was given, as ``Agent`` keywords."""
    from recede.client.channel import read_token

    if (args.tls_client_cert is None) != (args.tls_client_key is None):
        usage_error("--tls-client-cert and --tls-client-key go together")
    try:
        token = read_token(args.token_file)
    except ValueError as e:
        usage_error(str(e))
    return {"token": token, "root_certificates": args.tls_ca, "tls": args.tls or None,
            "private_key": args.tls_client_key, "certificate_chain": args.tls_client_cert}

def server_security(args: argparse.Namespace):
    """``recede serve``'s TLS credentials and token (None, None: plaintext, no token)."""
    from recede.server.rpc.auth import load_token, server_credentials

    if (args.tls_cert is None) != (args.tls_key is None):
        usage_error("--tls-cert and --tls-key go together")
    if args.tls_client_ca is not None and args.tls_cert is None:
        usage_error("--tls-client-ca needs --tls-cert and --tls-key (mutual TLS is TLS)")
    tls = None
    if args.tls_cert is not None:
        tls = server_credentials(args.tls_cert, args.tls_key, args.tls_client_ca)
    return tls, load_token(args.token_file)

# PROTOCOL/ADDRESS[?metadata][#config], as Zenoh writes endpoints (tcp/127.0.0.1:7447).
ENDPOINT = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*/\S+$")

def zenoh_words(error: Exception) -> str:
    """Zenoh's message without its Rust source locations (`` at /.../x.rs:12.``)."""
    return re.sub(r" at \S+\.rs:\d+\.?", "", str(error))
