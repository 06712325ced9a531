"""``recede bench tasks``, ``recede bench planners`` and ``recede bench live``."""

from __future__ import annotations

import argparse
import sys

from recede.server.tools.exit_codes import EXIT_USAGE


def add(sub: argparse._SubParsersAction) -> None:
    """``recede bench``: the benchmarks (``bench tasks``)."""
    p = sub.add_parser("bench", help="benchmarks ('recede bench tasks --help', 'bench live', "
                       "'bench planners')",
                       description="Benchmarks of the installed recede.")
    bench = p.add_subparsers(dest="bench", required=True, metavar="WHAT")
    q = bench.add_parser(
        "tasks",
        help="every task in closed loop at a fixed planning budget",
        description="Run each task in closed loop from its home keyframe with its default "
        "planner, a fixed number of planner iterations per control step, for a fixed sim "
        "duration; report success, mean and final cost and the real-time factor. Writes a "
        "section of BENCHMARKS.md and a JSON file. Exits 1 if a task fails its criterion.",
    )
    q.add_argument("--tasks", nargs="+", default=[], metavar="NAME_OR_PATH",
                   help="tasks to run (default: all); a path loads the user's tasks from it")
    closed_loop_bench_options(q, "task", "benchmarks/results/tasks.json")
    q.set_defaults(run=_cmd_bench_tasks)
    lv = bench.add_parser(
        "live",
        help="every task in wall-clock real time through the service, over gRPC and Zenoh",
        description="For each task, start a 'recede serve' subprocess on this machine and run a "
        "local plant from its home keyframe paced to the wall clock, with the server planning "
        "in the background: once over gRPC on one Control stream (as 'recede demo --stream "
        "--realtime') and once over Zenoh (as 'recede demo --zenoh --realtime'), the plant's "
        "state sent every physics step. Per run: success (the task's "
        "criterion), real-time factor, planner iterations per second and per control step, the "
        "age of the applied plan (p50/p99), round trips and states sent per physics step, "
        "server CPU. Writes a section of BENCHMARKS.md and a JSON "
        "file; a subset replaces its rows and keeps the others. Exits 1 if a run fails.",
    )
    lv.add_argument("--tasks", nargs="+", default=[], metavar="NAME_OR_PATH",
                    help="tasks to run (default: all); a path loads the user's tasks from it, "
                    "here and on the server")
    lv.add_argument("--transport", choices=("grpc", "zenoh", "both"), default="both",
                    help="which loop to run (default both)")
    lv.add_argument("--duration", type=float,
                    help="sim seconds per run (default: the task's demo duration)")
    lv.add_argument("--seed", type=int, default=0, help="the agents' random seed (default 0)")
    lv.add_argument("--slowdown", type=float, nargs="+", default=[1.0], metavar="S",
                    help="run the plant at 1/S of real time, which gives the planner S times the "
                    "compute per simulated second (a machine S times faster); several: each run "
                    "tries them from the smallest until one succeeds, and the table reports the "
                    "smallest S that did, e.g. --slowdown 1 1.5 2 3 4 (default 1)")
    lv.add_argument("--output", default="BENCHMARKS.md",
                    help="markdown file whose live section is replaced (default BENCHMARKS.md; "
                    "'' to skip)")
    lv.add_argument("--json", default="benchmarks/results/live.json",
                    help="JSON results (default benchmarks/results/live.json; '' to skip)")
    lv.set_defaults(run=_cmd_bench_live)
    pl = bench.add_parser(
        "planners",
        help="every planner on the small and medium tasks in closed loop",
        description="Run each task with each registered planner in closed loop from its home "
        "keyframe, the planner's own default settings, a fixed number of planner iterations per "
        "control step, for the task's demo duration, once per seed; report the seeds that "
        "succeeded, planner iterations per second, real-time factor, mean and final cost and "
        "the final cost's range. Writes a section of BENCHMARKS.md and a JSON file; a run of some "
        "tasks or planners updates their rows and keeps the others, each with its date. A "
        "planner that fails a task it is not meant for is a result, not an error; exits 1 when one "
        "succeeds on fewer than 9 seeds in 10 on a task the README says it suits.",
    )
    pl.add_argument("--tasks", nargs="+", default=[], metavar="NAME_OR_PATH",
                    help="tasks to run (default: particle cartpole acrobot swimmer quadrotor)")
    pl.add_argument("--planners", nargs="+", default=[], metavar="NAME",
                    help="planners to run (default: every registered planner)")
    closed_loop_bench_options(pl, "planner", "benchmarks/results/planners.json")
    pl.set_defaults(run=_cmd_bench_planners)

def closed_loop_bench_options(p: argparse.ArgumentParser, section: str, results: str) -> None:
    """The options the closed-loop benches share: budget, seed, and where results go."""
    p.add_argument("--duration", type=float, help="sim seconds per run (default: the task's)")
    p.add_argument("--iterations", type=int, default=1,
                   help="planner iterations per control step (default 1)")
    p.add_argument("--seed", type=int, default=0, help="the first seed (default 0)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="runs per row, with seeds SEED to SEED+N-1 (default 1); rows report "
                   "the seeds that succeeded and the final cost's range")
    p.add_argument("--output", default="BENCHMARKS.md",
                   help=f"markdown file whose {section} section is replaced (default "
                   "BENCHMARKS.md; '' to skip)")
    p.add_argument("--json", default=results,
                   help=f"JSON results (default {results}; '' to skip)")

def closed_loop_bench_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the options the closed-loop benches share (None: nothing)."""
    if args.iterations < 1:
        return f"--iterations must be >= 1, got {args.iterations}"
    if args.seeds < 1:
        return f"--seeds must be >= 1, got {args.seeds}"
    return None

def _cmd_bench_tasks(args: argparse.Namespace) -> int:
    from recede.server.tools.bench import main as bench

    if (error := closed_loop_bench_error(args)) is not None:
        print(f"recede: {error}", file=sys.stderr)
        return EXIT_USAGE
    return bench(args)

def _cmd_bench_planners(args: argparse.Namespace) -> int:
    from recede.server.tools.bench_planners import main as bench_planners

    if (error := closed_loop_bench_error(args)) is not None:
        print(f"recede: {error}", file=sys.stderr)
        return EXIT_USAGE
    return bench_planners(args)

def _cmd_bench_live(args: argparse.Namespace) -> int:
    from recede.server.tools.live import main as bench_live

    return bench_live(args)
