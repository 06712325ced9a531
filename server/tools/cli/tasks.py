"""``recede tasks``: list the registered tasks, or check them (``--check``)."""

from __future__ import annotations

import argparse
import traceback

from recede.server.engine.errors import RecedeError
from recede.server.engine.spec import TaskSpecError
from recede.server.tools.cli.options import task_paths
from recede.server.tools.exit_codes import EXIT_FAILED


def add(sub: argparse._SubParsersAction) -> None:
    """``recede tasks``: list (or check) the registered tasks."""
    p = sub.add_parser("tasks", help="list the registered tasks", description="List the tasks: "
                       "name, default planner, horizon and cost terms.")
    task_paths(p)
    p.add_argument("--verbose", "-v", action="store_true", help="also say where each comes from")
    p.add_argument("--check", action="store_true",
                   help="run the conformance checks (home keyframe, names, residual shapes, "
                   "costs, one iteration and one step); exit 1 if any task fails")
    p.add_argument("names", nargs="*", metavar="TASK", help="with --check: only these tasks")
    p.set_defaults(run=_cmd_tasks)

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
