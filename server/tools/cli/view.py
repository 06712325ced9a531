"""``recede view``: a web page that shows and steers a server's agents."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Iterator

from recede.server.tools.cli.options import client_security, client_security_options
from recede.server.tools.exit_codes import EXIT_USAGE


def add(sub: argparse._SubParsersAction) -> None:
    """``recede view``: a web page that shows and steers a server's agents."""
    p = sub.add_parser(
        "view",
        help="show a server's agents in a web page (scene, plans, plots, controls)",
        description="Serve a web page (viser) that draws an agent of the server: its model, "
        "moved by the Zenoh state stream, the plan's traces, cost, action and planner plots, "
        "and controls (weights, parameters, mode, planner, background planning, reset, mocap "
        "goals) that call the gRPC API. Agents appear in a selector as they come and go. Binds "
        "loopback unless --host says otherwise; prints 'recede view: URL' once serving. Runs "
        "until Ctrl-C or SIGTERM. Needs pip install 'recede[view]'.",
    )
    p.add_argument("--server", metavar="HOST:PORT", default="127.0.0.1:50051",
                   help="the server's gRPC address (default 127.0.0.1:50051)")
    p.add_argument("--agent", metavar="ID", help="agent to show first (default: the first alive)")
    p.add_argument("--connect", metavar="ENDPOINT",
                   help="Zenoh endpoint of the server or a router (default: the server's own "
                   "listener, from GetServerInfo)")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config instead")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the page binds (default 127.0.0.1; reach it from elsewhere "
                   "through an SSH tunnel, see the README)")
    p.add_argument("--port", type=int, default=8080,
                   help="the page's port (default 8080; the next free one if taken; 0 picks one)")
    p.add_argument("--fps", type=float, default=60.0,
                   help="frames per second at most (default 60; states in between are skipped)")
    client_security_options(p)
    z = p.add_argument_group("zenoh security", "For a router with a TLS listener and user/password "
                             "authentication (see docker/zenoh/secure/); or use --zenoh-config.")
    z.add_argument("--zenoh-tls-ca", metavar="FILE",
                   help="trust the CA certificates in FILE (PEM) for a tls/ Zenoh endpoint")
    z.add_argument("--zenoh-user", metavar="USER", help="Zenoh user name (usrpwd)")
    z.add_argument("--zenoh-password-file", metavar="FILE",
                   help="its password, in FILE (default: $RECEDE_ZENOH_PASSWORD, if set)")
    p.set_defaults(run=_cmd_view)

def missing_viser() -> str | None:
    """Why the viewer cannot run here (viser is not installed), or None."""
    try:
        import viser  # noqa: F401
    except ImportError:
        return 'the viewer needs viser: pip install "recede[view]"'
    return None


@contextlib.contextmanager
def _until_stopped() -> Iterator[threading.Event]:
    """An event set by SIGTERM (Ctrl-C raises KeyboardInterrupt as usual)."""
    stop = threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        yield stop
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _cmd_view(args: argparse.Namespace) -> int:
    """Runs ``recede view`` (see ``recede view --help``) until Ctrl-C or SIGTERM."""
    missing = missing_viser()
    if missing:
        print(f"recede: {missing}", file=sys.stderr)
        return EXIT_USAGE
    if args.connect and args.zenoh_config:
        print("recede: --connect and --zenoh-config exclude each other", file=sys.stderr)
        return EXIT_USAGE
    if not 0 <= args.port <= 65535:
        print(f"recede: --port must be in 0..65535, got {args.port}", file=sys.stderr)
        return EXIT_USAGE
    from recede.client.viewer.app import Viewer, ViewerError
    from recede.client.watch import zenoh_password

    try:
        password = zenoh_password(args.zenoh_password_file)
        if (args.zenoh_user is None) != (password is None):
            raise ValueError("--zenoh-user needs a password (--zenoh-password-file or "
                             "$RECEDE_ZENOH_PASSWORD), and a password needs --zenoh-user")
        zenoh = {"tls_ca": args.zenoh_tls_ca, "user": args.zenoh_user, "password": password}
        viewer = Viewer(args.server, agent_id=args.agent, connect=args.connect,
                        zenoh_config=args.zenoh_config, host=args.host, port=args.port,
                        fps=args.fps, security=client_security(args), zenoh_security=zenoh)
    except (ViewerError, ValueError, RuntimeError) as e:  # RuntimeError: Zenoh refused
        print(f"recede: {e}", file=sys.stderr)
        return EXIT_USAGE
    with viewer, _until_stopped() as stop:
        # The first line is the page's address (tests and scripts read it).
        print(f"recede view: {viewer.url}", flush=True)
        print(f"recede view: following {args.server} (server id {viewer.server_id}); Ctrl-C "
              "stops", file=sys.stderr, flush=True)
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    return 0
