"""The ``recede`` command line: one module per command, one table of exit codes.

``build_parser`` gathers each command module's ``add(sub)``; each command's ``run`` returns its
exit code (:mod:`recede.server.tools.exit_codes`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from recede.protocol.version import package_version
from recede.server.engine.errors import RecedeError
from recede.server.engine.spec import TaskSpecError
from recede.server.tools.cli import bench, demo, health, serve, tasks, view, watch
from recede.server.tools.exit_codes import (
    EXIT_CODES,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
)

__all__ = ["EXIT_CODES", "EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_USAGE", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``recede``."""
    parser = argparse.ArgumentParser(
        prog="recede", description="Receding-horizon control with MuJoCo: tasks, planners, demos, "
        "the agent server and its streams.", epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"recede {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in (tasks, demo, serve, bench, health, watch, view):
        command.add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``recede`` command; returns its exit code (see :data:`EXIT_CODES`)."""
    args = build_parser().parse_args(argv)
    if getattr(args, "iterations", 1) < 1:
        print("recede: --iterations must be >= 1", file=sys.stderr)
        return EXIT_USAGE
    if getattr(args, "duration", None) is not None and not args.duration > 0:
        print("recede: --duration must be > 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        if getattr(args, "tasks", None) and args.command != "bench":
            from recede.server.engine.registry import add_tasks

            for path in args.tasks:
                add_tasks(path)
        return args.run(args)
    except (RecedeError, TaskSpecError, RuntimeError) as e:
        print(f"recede: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("recede: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
