"""``recede demo``: a task in closed loop, locally, against a server, or shown in a web page."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys

from recede.server.tools.cli.options import (
    ENDPOINT,
    client_security,
    client_security_options,
    parse_set,
    task_paths,
    usage_error,
    zenoh_words,
)
from recede.server.tools.cli.view import missing_viser
from recede.server.tools.exit_codes import EXIT_FAILED, EXIT_USAGE


def add(sub: argparse._SubParsersAction) -> None:
    """``recede demo``: a task in closed loop, locally or against a server."""
    p = sub.add_parser(
        "demo",
        help="run a task in closed loop and report cost and speed",
        description="Run TASK in closed loop from its home state: plan, act, step the plant. "
        "Each control step (one planning timestep) runs --iterations planner iterations, then "
        "steps the plant with the new policy. Prints a report; exits 1 if the task's success "
        "criterion fails.",
    )
    p.add_argument("task", help="task name (see 'recede tasks')")
    task_paths(p)
    p.add_argument("--planner", help="planner name (default: the task's agent_planner)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the task's)")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed (default 0): the planner's, and beyond 0 a small random "
                   "start velocity as well (N(0, 0.01) per degree of freedom)")
    p.add_argument("--iterations", type=int, default=1,
                   help="planner iterations per control step (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a setting, e.g. --set sampling_trajectories=32 (repeatable)")
    p.add_argument("--json", metavar="FILE", help="also write the summary as JSON")
    p.add_argument("--plot", metavar="FILE",
                   help="also write a PNG of costs, controls and states")
    p.add_argument("--video", metavar="FILE",
                   help="also write an mp4 of the run, rendered offscreen (EGL or OSMesa) at 30 "
                   "frames per simulated second, with the plan's traces (needs "
                   "pip install 'recede[video]')")
    p.add_argument("--server", metavar="ADDRESS",
                   help="plan on a running 'recede serve' at HOST:PORT; the plant runs locally")
    p.add_argument("--background", action="store_true",
                   help="with --server: let the server plan continuously instead of per step")
    p.add_argument("--realtime", action="store_true",
                   help="with --server: pace the plant to wall-clock time")
    p.add_argument("--slowdown", type=float, default=1.0, metavar="S",
                   help="with --server --realtime: run the plant at 1/S of real time, which gives "
                   "the planner S times the compute per simulated second (a machine S times "
                   "faster; default 1)")
    p.add_argument("--action-per-step", action="store_true",
                   help="with --server: ask the server for every physics step's action "
                   "(GetAction, or over Zenoh the action stream), as MJPC's clients do, instead "
                   "of evaluating its policy at the plant")
    p.add_argument("--stream", action="store_true",
                   help="with --server: one gRPC Control stream instead of calls per control "
                   "step: the plant's state every physics step, the server's newest policy back, "
                   "no round trips (the server plans in the background)")
    p.add_argument("--zenoh", nargs="?", const="", default=None, metavar="ENDPOINT",
                   help="with --server: exchange states and actions over Zenoh instead of gRPC "
                   "(the server plans in the background); ENDPOINT defaults to the server's own")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="with --server: like --zenoh, with a Zenoh JSON5 config (e.g. client "
                   "mode to a router)")
    p.add_argument("--view", nargs="?", type=int, const=8080, default=None, metavar="PORT",
                   help="show the run in a web page at http://127.0.0.1:PORT/ (default 8080), "
                   "in real time: the demo plans on a private 'recede serve' in the background "
                   "(needs pip install 'recede[view]')")
    client_security_options(p, "with --server: ")
    p.set_defaults(run=_cmd_demo)

def _cmd_demo(args: argparse.Namespace) -> int:
    from recede.server.engine.agent import Agent
    from recede.server.tools.demo import ProgressBar, run_closed_loop, seeded_start

    if args.view is not None:
        return _demo_view(args)
    if args.server:
        return _demo_remote(args)
    remote_only = [flag for flag, given in (
        ("--zenoh", args.zenoh is not None), ("--zenoh-config", bool(args.zenoh_config)),
        ("--background", args.background), ("--realtime", args.realtime),
        ("--action-per-step", args.action_per_step), ("--slowdown", args.slowdown != 1.0),
        ("--stream", args.stream),
        ("--token-file", bool(args.token_file)),
        ("--tls-ca", bool(args.tls_ca)), ("--tls", args.tls),
        ("--tls-client-cert", bool(args.tls_client_cert))) if given]
    if remote_only:
        # A local demo is synchronous (see the README): these would be silently ignored.
        verb = "needs" if len(remote_only) == 1 else "need"
        print(f"recede: {' and '.join(remote_only)} {verb} --server ADDRESS", file=sys.stderr)
        return EXIT_USAGE
    agent = Agent(args.task, planner=args.planner, settings=parse_set(args.set), seed=args.seed)
    with agent:
        duration = args.duration if args.duration is not None else agent.task.demo_duration
        substeps = max(1, round(agent.settings.timestep / agent.model.opt.timestep))
        print(
            f"recede demo: {agent.task.name} with {agent.planner.name} for {duration:g} s; "
            f"{args.iterations} planner iteration(s) every {substeps} physics step(s) "
            f"({substeps * agent.model.opt.timestep:g} s)",
            file=sys.stderr,
        )
        seeded_start(agent, args.seed)
        with _video(args, agent, duration) as video:
            result = run_closed_loop(
                agent, duration, args.iterations, progress=ProgressBar(label=f"{agent.task.name} "),
                on_step=video,
            )
        if video is not None:
            print(video.summary(), file=sys.stderr)
    return _report(args, result)

def _video(args: argparse.Namespace, plant, duration: float) -> contextlib.AbstractContextManager:
    """``--video``'s recorder for the run (its ``on_step``), or None without ``--video``."""
    if not args.video:
        return contextlib.nullcontext()
    from recede.server.tools.video import DemoVideo

    return DemoVideo(plant, args.video, duration)

def _demo_remote(args: argparse.Namespace) -> int:
    import numpy as np

    from recede.client import AgentError, RemoteAgent
    from recede.server.engine.registry import load_task
    from recede.server.tools.demo import ProgressBar, run_closed_loop, seeded_start
    from recede.server.tools.plants import TransportError, remote_plant

    if args.zenoh and not ENDPOINT.match(args.zenoh):
        print(f"recede: --zenoh {args.zenoh}: not a Zenoh endpoint; expected PROTOCOL/ADDRESS, "
              "e.g. tcp/127.0.0.1:7447", file=sys.stderr)
        return EXIT_USAGE
    if not (math.isfinite(args.slowdown) and args.slowdown > 0):
        print(f"recede: --slowdown {args.slowdown:g}: expected a number > 0 (1 is real time)",
              file=sys.stderr)
        return EXIT_USAGE
    if args.stream and (args.zenoh is not None or args.zenoh_config or args.action_per_step):
        print("recede: --stream is gRPC's own loop: not with --zenoh, --zenoh-config or "
              "--action-per-step", file=sys.stderr)
        return EXIT_USAGE
    if args.slowdown != 1.0 and not args.realtime:
        print("recede: --slowdown needs --realtime (without it the plant is not paced)",
              file=sys.stderr)
        return EXIT_USAGE
    task = load_task(args.task)
    try:
        client = RemoteAgent(task.name, server_address=args.server, planner=args.planner,
                             settings=parse_set(args.set), seed=args.seed,
                             **client_security(args))
    except AgentError as e:
        print(f"recede: {e}", file=sys.stderr)
        return EXIT_USAGE
    with client, contextlib.ExitStack() as stack:
        zenoh = args.zenoh is not None or bool(args.zenoh_config)
        try:
            plant = stack.enter_context(remote_plant(
                client, task, zenoh=zenoh, connect=args.zenoh or None,
                config_file=args.zenoh_config, background=args.background,
                realtime=args.realtime, policy=not args.action_per_step,
                slowdown=args.slowdown, stream=args.stream))
        except TransportError as e:
            print(f"recede: {zenoh_words(e)}", file=sys.stderr)
            return EXIT_USAGE
        duration = args.duration if args.duration is not None else task.demo_duration
        mode = "background planning" if args.background else (
            f"{args.iterations} planner iteration(s) per control step")
        if args.stream:
            mode = "background planning, states and policies on one Control stream"
        if zenoh:
            mode = ("background planning, states and actions over Zenoh "
                    f"({plant.streams.server})")
        pace = f", at 1/{args.slowdown:g} of real time" if args.slowdown != 1.0 else ""
        print(f"recede demo: {task.name} on {args.server} ({plant.planner.name}, {mode}{pace}) "
              f"for {duration:g} s", file=sys.stderr)
        seeded_start(plant, args.seed)
        video = stack.enter_context(_video(args, plant, duration))  # closed before the plant
        result = run_closed_loop(plant, duration, args.iterations,
                                 progress=ProgressBar(label=f"{task.name} "), on_step=video)
        stack.close()  # the plant and its session, before the report
        if video is not None:
            print(video.summary(), file=sys.stderr)
        if zenoh and plant.round_trips:
            trips = np.asarray(plant.round_trips) * 1e3
            print(f"zenoh state-in to action-out: p50 {np.percentile(trips, 50):.2f} ms, "
                  f"p99 {np.percentile(trips, 99):.2f} ms over {len(trips)} steps",
                  file=sys.stderr)
    return _report(args, result)

def _report(args: argparse.Namespace, result) -> int:
    from recede.server.tools.demo import format_report, plot

    print(format_report(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result.to_json(), f, indent=2)
            f.write("\n")
    if args.plot:
        plot(result, args.plot)
    return 0 if result.success is None or result.success.success else EXIT_FAILED

def _demo_view(args: argparse.Namespace) -> int:
    """``recede demo TASK --view``: the demo on a private server, shown in a web page."""
    if args.server or args.zenoh is not None or args.zenoh_config:
        usage_error("--view runs the demo on a server of its own; to watch a demo on another "
                     "server, run 'recede view --server HOST:PORT' beside 'recede demo --server'")
    return _view_demo(args)


def _view_demo(args: argparse.Namespace) -> int:
    """``recede demo TASK --view``: the demo on a private server, shown on the page.

    The demo runs as ``recede demo TASK --server ADDRESS --background --realtime`` against a
    ``recede serve`` of its own (so the page is a client of the public API, as for any other
    server), paced to the wall clock so that a person can watch (``--duration`` makes it
    longer). The page closes with the demo's agent, at the end of the run.

    Args:
        args: ``recede demo``'s arguments (``view`` is the page's port).
    """
    missing = missing_viser()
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
            return _demo_remote(args)
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except Exception:  # subprocess.TimeoutExpired: it will not go quietly
            process.kill()
