"""The ``recede`` command line: list tasks and run closed-loop demos."""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import sys
import traceback
from collections.abc import Sequence
from typing import NoReturn

from recede.server.engine.background import BACKGROUND_RESERVED_CPUS
from recede.server.engine.errors import RecedeError
from recede.server.engine.spec import TaskSpecError
from recede.server.rpc.client_models import DEFAULT_MAX_MODEL_MIB, MIB

# Exit codes, the same for every command (also in `recede --help`, and the README).
EXIT_FAILED = 1       # a task failed: its success criterion, a conformance check, not SERVING
EXIT_USAGE = 2        # the command cannot run as asked: bad options or input, unreachable server
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT), as shells report it
EXIT_CODES = f"""exit codes:
  0    done: a demo, bench or check that passed; serve and watch stopped by Ctrl-C or
       SIGTERM (their normal end)
  {EXIT_FAILED}    a task failed: its success criterion (demo, bench), a conformance check
       (tasks --check), or not SERVING (health)
  {EXIT_USAGE}    usage error: bad options or input (unknown task, malformed endpoint, port
       in use), or a server that cannot be reached
  {EXIT_INTERRUPTED}  interrupted (Ctrl-C) before a demo, bench or check finished
"""


def _parse_set(items: Sequence[str]) -> dict[str, list[float]]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            _usage_error(f"--set takes NAME=VALUE[,VALUE], got '{item}'")
        try:
            out[name.strip()] = [float(v) for v in value.split(",")]
        except ValueError:
            _usage_error(f"--set {name}: values must be numbers, got '{value}'")
    return out


def _usage_error(message: str) -> NoReturn:
    """Says what is wrong with the command line and exits with :data:`EXIT_USAGE`."""
    print(f"recede: {message}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


def _cmd_tasks(args: argparse.Namespace) -> int:
    from recede.server.engine.planners import planner_class
    from recede.server.engine.registry import task_definitions

    if args.check:
        return _check_tasks(args)
    rows = []
    for name, definition in task_definitions().items():
        task = definition.load()
        agent = task.spec.agent
        planner = planner_class(agent.planner).name
        terms = ", ".join(f"{t.name}[{t.dim}]" for t in task.spec.terms)
        if args.verbose:
            terms += f"  ({definition.source}: {definition.xml_path})"
        rows.append((name, planner, f"{agent.horizon:g} s", terms))
    width = max(len(r[0]) for r in rows)
    print(f"{'task':<{width}}  {'planner':<9} {'horizon':<8} terms")
    for name, planner, horizon, terms in rows:
        print(f"{name:<{width}}  {planner:<9} {horizon:<8} {terms}")
    return 0


def _check_tasks(args: argparse.Namespace) -> int:
    from recede.server.engine.registry import task_definitions
    from recede.server.tools.conformance import ConformanceError, check_task

    names = args.names or sorted(task_definitions())
    failed = 0
    for name in names:
        try:
            report = check_task(name)
        except (ConformanceError, RecedeError, TaskSpecError) as e:
            print(f"FAIL {name}: {e}", flush=True)
            failed += 1
            continue
        except Exception as e:  # the task's own code failed: report it, check the next task
            print(f"FAIL {name}: {type(e).__name__}: {e}", flush=True)
            if args.verbose:
                traceback.print_exc()
            failed += 1
            continue
        print(f"ok   {name}: {report.planner}, {report.terms} terms, one iteration "
              f"{1e3 * report.iteration_seconds:.1f} ms", flush=True)
    return EXIT_FAILED if failed else 0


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
        ("--action-per-step", args.action_per_step), ("--token-file", bool(args.token_file)),
        ("--tls-ca", bool(args.tls_ca)), ("--tls", args.tls),
        ("--tls-client-cert", bool(args.tls_client_cert))) if given]
    if remote_only:
        # A local demo is synchronous (see the README): these would be silently ignored.
        verb = "needs" if len(remote_only) == 1 else "need"
        print(f"recede: {' and '.join(remote_only)} {verb} --server ADDRESS", file=sys.stderr)
        return EXIT_USAGE
    agent = Agent(args.task, planner=args.planner, settings=_parse_set(args.set), seed=args.seed)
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

    from recede.client import Agent as RemoteAgent
    from recede.client import AgentError
    from recede.server.engine.registry import load_task
    from recede.server.tools.demo import ProgressBar, run_closed_loop, seeded_start
    from recede.server.tools.live import TransportError, remote_plant

    if args.zenoh and not _ENDPOINT.match(args.zenoh):
        print(f"recede: --zenoh {args.zenoh}: not a Zenoh endpoint; expected PROTOCOL/ADDRESS, "
              "e.g. tcp/127.0.0.1:7447", file=sys.stderr)
        return EXIT_USAGE
    task = load_task(args.task)
    try:
        client = RemoteAgent(task.name, server_address=args.server, planner=args.planner,
                             settings=_parse_set(args.set), seed=args.seed,
                             **_client_security(args))
    except AgentError as e:
        print(f"recede: {e}", file=sys.stderr)
        return EXIT_USAGE
    with client, contextlib.ExitStack() as stack:
        zenoh = args.zenoh is not None or bool(args.zenoh_config)
        try:
            plant = stack.enter_context(remote_plant(
                client, task, zenoh=zenoh, connect=args.zenoh or None,
                config_file=args.zenoh_config, background=args.background,
                realtime=args.realtime, policy=not args.action_per_step))
        except TransportError as e:
            print(f"recede: {_zenoh_words(e)}", file=sys.stderr)
            return EXIT_USAGE
        duration = args.duration if args.duration is not None else task.demo_duration
        mode = "background planning" if args.background else (
            f"{args.iterations} planner iteration(s) per control step")
        if zenoh:
            mode = ("background planning, states and actions over Zenoh "
                    f"({plant.streams.server})")
        print(f"recede demo: {task.name} on {args.server} ({plant.planner.name}, {mode}) "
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


# PROTOCOL/ADDRESS[?metadata][#config], as Zenoh writes endpoints (tcp/127.0.0.1:7447).
_ENDPOINT = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*/\S+$")


def _zenoh_words(error: Exception) -> str:
    """Zenoh's message without its Rust source locations (`` at /.../x.rs:12.``)."""
    return re.sub(r" at \S+\.rs:\d+\.?", "", str(error))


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
    tls, token = _server_security(args)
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


def _server_security(args: argparse.Namespace):
    """``recede serve``'s TLS credentials and token (None, None: plaintext, no token)."""
    from recede.server.rpc.auth import load_token, server_credentials

    if (args.tls_cert is None) != (args.tls_key is None):
        _usage_error("--tls-cert and --tls-key go together")
    if args.tls_client_ca is not None and args.tls_cert is None:
        _usage_error("--tls-client-ca needs --tls-cert and --tls-key (mutual TLS is TLS)")
    tls = None
    if args.tls_cert is not None:
        tls = server_credentials(args.tls_cert, args.tls_key, args.tls_client_ca)
    return tls, load_token(args.token_file)


def _client_security(args: argparse.Namespace) -> dict:
    """The token and certificates a gRPC client command was given, as ``Agent`` keywords."""
    from recede.client.channel import read_token

    if (args.tls_client_cert is None) != (args.tls_client_key is None):
        _usage_error("--tls-client-cert and --tls-client-key go together")
    try:
        token = read_token(args.token_file)
    except ValueError as e:
        _usage_error(str(e))
    return {"token": token, "root_certificates": args.tls_ca, "tls": args.tls or None,
            "private_key": args.tls_client_key, "certificate_chain": args.tls_client_cert}


def _cmd_health(args: argparse.Namespace) -> int:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from recede.client.channel import open_channel

    try:
        channel = open_channel(args.address, **_client_security(args))
    except ValueError as e:
        _usage_error(str(e))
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


def _closed_loop_bench_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the options the closed-loop benches share (None: nothing)."""
    if args.iterations < 1:
        return f"--iterations must be >= 1, got {args.iterations}"
    if args.seeds < 1:
        return f"--seeds must be >= 1, got {args.seeds}"
    return None


def _cmd_bench_tasks(args: argparse.Namespace) -> int:
    from recede.server.tools.bench import main as bench

    if (error := _closed_loop_bench_error(args)) is not None:
        print(f"recede: {error}", file=sys.stderr)
        return EXIT_USAGE
    return bench(args)


def _cmd_bench_planners(args: argparse.Namespace) -> int:
    from recede.server.tools.bench_planners import main as bench_planners

    if (error := _closed_loop_bench_error(args)) is not None:
        print(f"recede: {error}", file=sys.stderr)
        return EXIT_USAGE
    return bench_planners(args)


def _cmd_bench_live(args: argparse.Namespace) -> int:
    from recede.server.tools.live import main as bench_live

    return bench_live(args)


def _cmd_watch(args: argparse.Namespace) -> int:
    from recede.client.watch import watch

    return watch(args)


def _cmd_view(args: argparse.Namespace) -> int:
    from recede.client.viewer.command import view

    return view(args, _client_security(args))


def _demo_view(args: argparse.Namespace) -> int:
    """``recede demo TASK --view``: the demo on a private server, shown in a web page."""
    from recede.client.viewer.command import demo_view

    if args.server or args.zenoh is not None or args.zenoh_config:
        _usage_error("--view runs the demo on a server of its own; to watch a demo on another "
                     "server, run 'recede view --server HOST:PORT' beside 'recede demo --server'")
    return demo_view(args, _demo_remote)


def _task_paths(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", action="append", default=[], metavar="PATH",
                   help="also load the user's tasks from PATH: a task folder (task.xml + "
                   "residual.py), a folder of them, a .py file or a module name (repeatable); "
                   "installed plugins (entry points 'recede.tasks') load by themselves")


def _add_tasks(sub: argparse._SubParsersAction) -> None:
    """``recede tasks``: list (or check) the registered tasks."""
    p = sub.add_parser("tasks", help="list the registered tasks", description="List the tasks: "
                       "name, default planner, horizon and cost terms.")
    _task_paths(p)
    p.add_argument("--verbose", "-v", action="store_true", help="also say where each comes from")
    p.add_argument("--check", action="store_true",
                   help="run the conformance checks (home keyframe, names, residual shapes, "
                   "costs, one iteration and one step); exit 1 if any task fails")
    p.add_argument("names", nargs="*", metavar="TASK", help="with --check: only these tasks")
    p.set_defaults(run=_cmd_tasks)


def _add_demo(sub: argparse._SubParsersAction) -> None:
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
    _task_paths(p)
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
    p.add_argument("--action-per-step", action="store_true",
                   help="with --server: ask the server for every physics step's action "
                   "(GetAction, or over Zenoh the action stream), as MJPC's clients do, instead "
                   "of evaluating its policy at the plant")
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
    _client_security_options(p, "with --server: ")
    p.set_defaults(run=_cmd_demo)


def _client_security_options(p: argparse.ArgumentParser, prefix: str = "") -> None:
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


def _add_serve(sub: argparse._SubParsersAction) -> None:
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
    _task_paths(p)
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


def _add_bench(sub: argparse._SubParsersAction) -> None:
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
    _closed_loop_bench_options(q, "task", "benchmarks/results/tasks.json")
    q.set_defaults(run=_cmd_bench_tasks)
    lv = bench.add_parser(
        "live",
        help="every task in wall-clock real time through the service, over gRPC and Zenoh",
        description="For each task, start a 'recede serve' subprocess on this machine and run a "
        "local plant from its home keyframe paced to the wall clock, with the server planning "
        "in the background: once over gRPC (as 'recede demo --background --realtime') and once "
        "over Zenoh (as 'recede demo --zenoh --realtime'). Per run: success (the task's "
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
        "the final cost's range. Writes a section of BENCHMARKS.md and a JSON file. A planner "
        "that fails a task it is not meant for is a result, not an error; exits 1 when one "
        "succeeds on fewer than 9 seeds in 10 on a task the README says it suits.",
    )
    pl.add_argument("--tasks", nargs="+", default=[], metavar="NAME_OR_PATH",
                    help="tasks to run (default: particle cartpole acrobot swimmer quadrotor)")
    pl.add_argument("--planners", nargs="+", default=[], metavar="NAME",
                    help="planners to run (default: every registered planner)")
    _closed_loop_bench_options(pl, "planner", "benchmarks/results/planners.json")
    pl.set_defaults(run=_cmd_bench_planners)


def _closed_loop_bench_options(p: argparse.ArgumentParser, section: str, results: str) -> None:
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


def _add_health(sub: argparse._SubParsersAction) -> None:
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
    _client_security_options(p)
    p.set_defaults(run=_cmd_health)


def _add_watch(sub: argparse._SubParsersAction) -> None:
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


def _add_view(sub: argparse._SubParsersAction) -> None:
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
    _client_security_options(p)
    z = p.add_argument_group("zenoh security", "For a router with a TLS listener and user/password "
                             "authentication (see docker/zenoh/secure/); or use --zenoh-config.")
    z.add_argument("--zenoh-tls-ca", metavar="FILE",
                   help="trust the CA certificates in FILE (PEM) for a tls/ Zenoh endpoint")
    z.add_argument("--zenoh-user", metavar="USER", help="Zenoh user name (usrpwd)")
    z.add_argument("--zenoh-password-file", metavar="FILE",
                   help="its password, in FILE (default: $RECEDE_ZENOH_PASSWORD, if set)")
    p.set_defaults(run=_cmd_view)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``recede``."""
    parser = argparse.ArgumentParser(
        prog="recede", description="Receding-horizon control with MuJoCo: tasks, planners, demos, "
        "the agent server and its streams.", epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"recede {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_tasks, _add_demo, _add_serve, _add_bench, _add_health, _add_watch,
                _add_view):
        add(sub)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("recede")
    except PackageNotFoundError:  # a source tree that was never installed
        return "(not installed)"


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


if __name__ == "__main__":
    sys.exit(main())
