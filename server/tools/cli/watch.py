"""``recede watch``: what agents stream over Zenoh, per agent and stream."""

from __future__ import annotations

import argparse
import sys
import time as _time
from pathlib import Path

from recede.server.tools.exit_codes import EXIT_USAGE


def add(sub: argparse._SubParsersAction) -> None:
    """``recede watch``: what agents stream over Zenoh."""
    p = sub.add_parser(
        "watch",
        help="show what agents stream over Zenoh (rates, cost, plan horizon)",
        description="Subscribe to recede/SERVER/AGENT/... and show, per agent and stream, the "
        "message rate and the latest values; agents appear and disappear with their liveliness "
        "tokens. Refreshes once a second until Ctrl-C (or --duration).",
    )
    p.add_argument("--connect", metavar="ENDPOINT", default="tcp/127.0.0.1:7447",
                   help="Zenoh endpoint of the server or a router (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config instead")
    p.add_argument("--server", default="*", help="server id (default: every server)")
    p.add_argument("--agent", default="*", help="agent id (default: every agent)")
    p.add_argument("--key", action="append", default=[], metavar="STREAM",
                   help="streams to show, e.g. --key plan --key stats (default: all)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--interval", type=float, default=1.0, help="refresh period (default 1 s)")
    g = p.add_argument_group(
        "security", "For a router with a TLS listener and user/password authentication (see "
        "docker/zenoh/secure/); the same can go in --zenoh-config instead.")
    g.add_argument("--tls-ca", metavar="FILE",
                   help="trust the CA certificates in FILE (PEM) for a tls/ endpoint")
    g.add_argument("--zenoh-user", metavar="USER", help="Zenoh user name (usrpwd)")
    g.add_argument("--zenoh-password-file", metavar="FILE",
                   help="its password, in FILE (default: $RECEDE_ZENOH_PASSWORD, if set)")
    p.set_defaults(run=_cmd_watch)

def _cmd_watch(args: argparse.Namespace) -> int:
    """Runs ``recede watch`` (see ``recede watch --help``)."""
    # Here, not at the top: every other command would load the Zenoh client with the parser.
    from recede.client.stream import Streams
    from recede.client.watch import PASSWORD_ENV, Board, zenoh_password
    from recede.protocol.streams import OUTPUT_STREAMS, ROOT

    streams = tuple(args.key) or OUTPUT_STREAMS
    unknown = [s for s in streams if s not in OUTPUT_STREAMS]
    if unknown:
        print(f"recede watch: unknown stream(s) {', '.join(unknown)}; streams: "
              f"{', '.join(OUTPUT_STREAMS)}", file=sys.stderr)
        return EXIT_USAGE
    if not args.interval > 0:
        print("recede watch: --interval must be > 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        password = zenoh_password(getattr(args, "zenoh_password_file", None))
    except ValueError as e:
        print(f"recede watch: {e}", file=sys.stderr)
        return EXIT_USAGE
    user = getattr(args, "zenoh_user", None)
    if (user is None) != (password is None):
        print("recede watch: --zenoh-user needs a password (--zenoh-password-file or "
              f"${PASSWORD_ENV}), and a password needs --zenoh-user", file=sys.stderr)
        return EXIT_USAGE
    tls_ca = getattr(args, "tls_ca", None)
    if tls_ca is not None and not Path(tls_ca).is_file():
        print(f"recede watch: --tls-ca: no such file: {tls_ca}", file=sys.stderr)
        return EXIT_USAGE
    board = Board()
    tty = sys.stdout.isatty()
    with Streams(args.connect, config_file=args.zenoh_config, server=args.server,
                 tls_ca=tls_ca, user=user, password=password) as session:
        for stream in streams:
            session.subscribe(args.agent, stream, callback=board.on_sample)
        # "recede/<server>/**" matches the server's own token and its agents' tokens.
        liveliness = session.session.liveliness().declare_subscriber(
            f"{ROOT}/{args.server}/**", board.on_liveliness, history=True)
        start = last = _time.perf_counter()
        previous: dict = {}
        lines_drawn = 0
        try:
            while True:
                wait = args.interval
                if args.duration is not None:
                    wait = min(wait, max(0.0, start + args.duration - _time.perf_counter()))
                _time.sleep(wait)
                now = _time.perf_counter()
                view, previous = board.render(streams, now - last, previous)
                last = now
                if tty and lines_drawn:
                    sys.stdout.write(f"\x1b[{lines_drawn}F\x1b[J")
                sys.stdout.write(view + "\n" + ("" if tty else "\n"))
                sys.stdout.flush()
                lines_drawn = view.count("\n") + 1
                if args.duration is not None and now - start >= args.duration:
                    break
        except KeyboardInterrupt:
            pass
        finally:
            liveliness.undeclare()
    return 0
