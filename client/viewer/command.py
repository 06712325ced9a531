"""``recede view`` and ``recede demo TASK --view``: the viewer from the command line."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator

EXIT_USAGE = 2  # as recede's other commands (recede.server.tools.cli.EXIT_USAGE)


def _missing_viser() -> str | None:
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


def view(args: argparse.Namespace, security: dict) -> int:
    """Runs ``recede view`` (see ``recede view --help``) until Ctrl-C or SIGTERM."""
    missing = _missing_viser()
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
                        fps=args.fps, security=security, zenoh_security=zenoh)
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


def demo_view(args: argparse.Namespace, run_remote: Callable[[argparse.Namespace], int]) -> int:
    """``recede demo TASK --view``: the demo on a private server, shown on the page.

    The demo runs as ``recede demo TASK --server ADDRESS --background --realtime`` against a
    ``recede serve`` of its own (so the page is a client of the public API, as for any other
    server), paced to the wall clock so that a person can watch (``--duration`` makes it
    longer). The page closes with the demo's agent, at the end of the run.

    Args:
        args: ``recede demo``'s arguments (``view`` is the page's port).
        run_remote: runs the demo against ``args.server`` (``recede demo --server``).
    """
    missing = _missing_viser()
    if missing:
        print(f"recede: {missing}", file=sys.stderr)
        return EXIT_USAGE
    from recede.client.agent import start_server
    from recede.client.viewer.app import Viewer, ViewerError

    server_args = [a for path in args.tasks for a in ("--tasks", path)]
    process, address = start_server(*server_args)
    try:
        try:
            viewer = Viewer(address, port=args.view, fps=60.0)  # shows the first agent to appear
        except ViewerError as e:
            print(f"recede: {e}", file=sys.stderr)
            return EXIT_USAGE
        with viewer:
            print(f"recede demo: watch it at {viewer.url}", file=sys.stderr, flush=True)
            args.server, args.background, args.realtime = address, True, True
            return run_remote(args)
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except Exception:  # subprocess.TimeoutExpired: it will not go quietly
            process.kill()
