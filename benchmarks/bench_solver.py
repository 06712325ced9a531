"""Cheaper planning models: iteration cost and closed-loop success per constraint-solver budget.

The planner rolls out a copy of the task's model (the plant keeps the original);
``agent_solver_iterations`` and ``agent_ls_iterations`` cap that copy's constraint solver. For
each task with its default planner and settings, this measures the median planner iteration
time at each budget (one rollout thread, after warm-up iterations, from the ``home`` state),
and with ``--closed-loop`` the success of the task's demo run (1 iteration per control step,
``--seeds`` seeds as ``recede bench tasks`` runs them) at each budget. Writes its section of
BENCHMARKS.md (between markers) and ``benchmarks/results/solver.json``.

    python benchmarks/bench_solver.py [--tasks hand,walker] [--closed-loop] [--seeds 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bench_robust import iteration_ms  # the same measure: median after warm-up, 1 thread

from recede.server.engine.agent import Agent
from recede.server.engine.registry import task_definitions
from recede.server.tools.bench import machine
from recede.server.tools.demo import run_closed_loop, seeded_start
from recede.server.tools.report import write_section

ROOT = Path(__file__).resolve().parent.parent
BEGIN = "<!-- bench_solver: begin -->"
END = "<!-- bench_solver: end -->"
#: Solver budgets: (agent_solver_iterations, agent_ls_iterations); 0 keeps the model's.
BUDGETS = ((0, 0), (8, 8), (4, 4), (2, 2), (1, 1))


def _label(budget: tuple[int, int]) -> str:
    return "model's" if budget == (0, 0) else f"{budget[0]}/{budget[1]}"


def _settings(budget: tuple[int, int]) -> dict:
    return {} if budget == (0, 0) else {"agent_solver_iterations": budget[0],
                                        "agent_ls_iterations": budget[1]}


def closed_loop(task: str, budget: tuple[int, int], seeds: int) -> tuple[int, int]:
    """``(successes, runs)`` of the task's demo at ``budget`` over seeds ``0..seeds-1``."""
    ok = 0
    for seed in range(seeds):
        with Agent(task, settings=_settings(budget), seed=seed) as agent:
            seeded_start(agent, seed)
            verdict = run_closed_loop(agent, agent.task.demo_duration).success
            ok += bool(verdict is not None and verdict.success)
    return ok, seeds


def bench(tasks: list[str], repeats: int, seeds: int) -> dict:
    """Per task: the model's own budget, and per budget the iteration time (and successes)."""
    out = {}
    for task in tasks:
        with Agent(task) as agent:
            opt = agent.model.opt
            row = {"planner": agent.planner_name,
                   "model": [int(opt.iterations), int(opt.ls_iterations)], "budgets": {}}
        for budget in BUDGETS:
            cell = {"iteration_ms": iteration_ms(task, _settings(budget), repeats)}
            if seeds:
                cell["successes"] = closed_loop(task, budget, seeds)
            row["budgets"][_label(budget)] = cell
            print(f"{task} {_label(budget)}: {cell}", file=sys.stderr, flush=True)
        out[task] = row
    return out


def markdown(results: dict, host: dict, date: str, seeds: int) -> list[str]:
    """The BENCHMARKS.md section."""
    labels = [_label(b) for b in BUDGETS]
    lines = [
        BEGIN,
        "## Cheaper planning models: the solver budget (`benchmarks/bench_solver.py`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; run on {date}. Each task with its default "
        "planner and settings, one rollout thread, median planner iteration time after warm-up "
        "from `home`, with the planning copy's constraint solver capped at `agent_solver_"
        "iterations`/`agent_ls_iterations` (the plant keeps the model's own, given in the "
        "second column). The ratio is the cheapest budget's time over the model's."
        + (f" Successes: the task's demo run at 1 iteration per control step, seeds 0-"
           f"{seeds - 1}." if seeds else ""),
        "",
        "| task | planner | model's iterations/ls | " + " | ".join(f"{x} (ms)" for x in labels)
        + " | 1/1 vs model's |" + ("".join(f" {x} successes |" for x in labels) if seeds else ""),
        "|" + "---|" * (4 + len(labels) + (len(labels) if seeds else 0)),
    ]
    for task, row in results.items():
        cells = row["budgets"]
        times = [cells[x]["iteration_ms"] for x in labels]
        line = (f"| {task} | {row['planner']} | {row['model'][0]}/{row['model'][1]} | "
                + " | ".join(f"{t:.2f}" for t in times) + f" | {times[-1] / times[0]:.2f} |")
        if seeds:
            line += "".join(" {}/{} |".format(*cells[x]["successes"]) for x in labels)
        lines.append(line)
    return [*lines, "", END]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="", help="comma-separated tasks (default: all)")
    parser.add_argument("--closed-loop", action="store_true",
                        help="also run each task's demo at each budget (slow)")
    parser.add_argument("--seeds", type=int, default=3, help="closed-loop seeds (default 3)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    parser.add_argument("--output", default=str(ROOT / "BENCHMARKS.md"),
                        help="markdown file whose section is replaced ('' to skip)")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "solver.json"),
                        help="JSON results ('' to skip)")
    args = parser.parse_args()
    known = sorted(task_definitions())
    tasks = [t for t in args.tasks.split(",") if t] or known
    unknown = [t for t in tasks if t not in known]
    if unknown:
        print(f"bench_solver: unknown task(s) {', '.join(unknown)}; tasks: {', '.join(known)}",
              file=sys.stderr)
        return 2
    seeds = args.seeds if args.closed_loop else 0
    results = bench(tasks, 5 if args.quick else 30, seeds)
    host, date = machine(), time.strftime("%Y-%m-%d")
    section = markdown(results, host, date, seeds)
    print("\n".join(section))
    if args.output:
        write_section(Path(args.output), section, BEGIN, END)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"machine": host, "date": date, "seeds": seeds,
                                               "tasks": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
