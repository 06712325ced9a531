"""``recede bench tasks``: every task in closed loop at a fixed planning budget.

For each task: a closed-loop run (:func:`recede.server.tools.demo.run_closed_loop`) of a fixed sim
duration (the task's ``demo_duration`` unless given) from its ``home`` state, with its default
planner and settings, and a fixed budget of planner iterations per control step. It reports the
task's success verdict, mean and final weighted cost, and the real-time factor at that budget
(sim time / wall time: above 1, the loop plans faster than real time). Results go to a section of
``BENCHMARKS.md`` (between markers, so the rest of the file stays) and to a JSON file, with the
machine's description. A run of some tasks (``--tasks``) updates their rows and keeps the other
tasks' rows from the JSON file of the last run.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from recede.server.engine.agent import Agent
from recede.server.tools.demo import ProgressBar, run_closed_loop
from recede.server.engine.registry import task_definitions
from recede.server.engine.rollout import available_cpus

BEGIN = "<!-- recede bench tasks: begin -->"
END = "<!-- recede bench tasks: end -->"
# The tasks the issue holds to real time on 2 cores.
SMALL_TASKS = ("particle", "cartpole", "acrobot", "swimmer")


def machine() -> dict:
    """The machine's description: CPU model and count, versions, platform."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpus": available_cpus(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def bench_tasks(names: Sequence[str] | None = None, duration: float | None = None,
                iterations: int = 1, seed: int = 0, progress: bool = True) -> list[dict]:
    """Runs each task in closed loop; returns one row per task.

    Args:
        names: tasks to run (default: every registered task).
        duration: sim seconds per task (default: each task's ``demo_duration``).
        iterations: planner iterations per control step (the planning budget).
        seed: the agents' seed.
        progress: show a progress bar per task on stderr.
    """
    rows = []
    for name in names or sorted(task_definitions()):
        with Agent(name, seed=seed) as agent:
            span = duration if duration is not None else agent.task.demo_duration
            bar = ProgressBar(label=f"{agent.task.name:<15} ") if progress else None
            result = run_closed_loop(agent, span, iterations, progress=bar)
        rows.append({
            "task": result.task,
            "planner": result.planner,
            "sim_time": result.sim_time,
            "wall_time": result.wall_time,
            "realtime_factor": result.realtime_factor,
            "iterations_per_step": iterations,
            "control_timestep": result.control_timestep,
            "mean_cost": result.mean_cost,
            "final_cost": result.final_cost,
            "success": None if result.success is None else bool(result.success.success),
            "reason": None if result.success is None else result.success.reason,
        })
        if progress:
            print(f"  {result.task}: {result.realtime_factor:.2f}x real time, success "
                  f"{rows[-1]['success']} ({rows[-1]['reason']})", file=sys.stderr)
    return rows


def markdown(rows: Sequence[dict], host: dict, date: str) -> list[str]:
    """The BENCHMARKS.md section of a run."""
    lines = [
        BEGIN,
        "## Tasks in closed loop (`recede bench tasks`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; Python {host['python']}, MuJoCo "
        f"{host['mujoco']}; run on {date}. Each task runs from its `home` keyframe with its "
        "default planner and settings (seed 0) for its demo duration, with "
        f"{rows[0]['iterations_per_step'] if rows else 1} planner iteration(s) per control step. "
        "Targets: every task meets its success criterion; "
        f"{', '.join(SMALL_TASKS[:-1])} and {SMALL_TASKS[-1]} run faster than real time.",
        "",
        "| task | planner | control step (s) | sim (s) | wall (s) | real-time factor | mean cost "
        "| final cost | success |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        verdict = "-" if r["success"] is None else ("yes" if r["success"] else "**no**")
        lines.append(
            f"| {r['task']} | {r['planner']} | {r['control_timestep']:g} | {r['sim_time']:.2f} "
            f"| {r['wall_time']:.2f} | {r['realtime_factor']:.2f} | {r['mean_cost']:.4g} | "
            f"{r['final_cost']:.4g} | {verdict} |")
    lines += ["", "Success criteria as judged:", ""]
    lines += [f"- {r['task']}: {r['reason']}" for r in rows if r["reason"]]
    lines += ["", END]
    return lines


def write_section(path: Path, lines: Sequence[str], begin: str = BEGIN, end: str = END) -> None:
    """Replaces (or appends) a marked section of a markdown file (default: the task bench's).

    Args:
        path: the markdown file (created if missing).
        lines: the section, its ``begin`` and ``end`` marker lines included.
        begin, end: the markers that delimit the section in the file.
    """
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    section = "\n".join(lines)
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + section + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text)


def main(args) -> int:
    """``recede bench tasks`` (see ``recede bench tasks --help``)."""
    from recede.server.engine.registry import add_tasks

    names = []
    for item in args.tasks:
        if os.path.sep in item or item.endswith(".py") or Path(item).is_dir():
            names += add_tasks(item)  # a path: load the user's tasks and bench them
        else:
            names.append(item)
    known = {n.lower(): n for n in task_definitions()}
    unknown = [n for n in names if n.lower() not in known]
    if unknown:
        print(f"recede bench: unknown task(s) {', '.join(unknown)}; tasks: "
              f"{', '.join(sorted(known.values()))}", file=sys.stderr)
        return 2
    names = [known[n.lower()] for n in names]
    rows = bench_tasks(names or None, args.duration, args.iterations, args.seed)
    host, date = machine(), time.strftime("%Y-%m-%d")
    if names and args.json and Path(args.json).is_file():
        # A partial run updates its tasks' rows and keeps the others' from the last run.
        earlier = json.loads(Path(args.json).read_text()).get("tasks", [])
        fresh = {r["task"] for r in rows}
        rows = sorted([r for r in earlier if r["task"] not in fresh] + rows,
                      key=lambda r: r["task"])
    section = markdown(rows, host, date)
    print("\n".join(section[1:-1]))
    if args.output:
        write_section(Path(args.output), section)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"machine": host, "date": date, "tasks": rows},
                                              indent=2) + "\n")
    if args.output or args.json:
        print(f"wrote {' and '.join(x for x in (args.output, args.json) if x)}", file=sys.stderr)
    failed = [r["task"] for r in rows if r["success"] is False]
    return 1 if failed else 0
