"""``recede bench tasks``: every task in closed loop at a fixed planning budget.

For each task: a closed-loop run (:func:`recede.server.tools.demo.run_closed_loop`) of a fixed sim
duration (the task's ``demo_duration`` unless given) from its ``home`` state, with its default
planner and settings, and a fixed budget of planner iterations per control step. It reports the
task's success verdict, mean and final weighted cost, and the real-time factor at that budget
(sim time / wall time: above 1, the loop plans faster than real time). Results go to a section of
``BENCHMARKS.md`` (between markers, so the rest of the file stays) and to a JSON file, with the
machine's description. A run of some tasks (``--tasks``) updates their rows and keeps the other
tasks' rows as they were (in the markdown section and in the JSON file), each with the date it
ran on; the new rows are marked ``(new)``. Only the new rows go to stdout.
"""

from __future__ import annotations

import json
import os
import platform
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from recede.server.engine.agent import Agent
from recede.server.engine.registry import task_definitions
from recede.server.engine.rollout import available_cpus
from recede.server.tools.demo import ProgressBar, run_closed_loop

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


COLUMNS = ("task", "planner", "control step (s)", "sim (s)", "wall (s)", "real-time factor",
           "mean cost", "final cost", "success", "date")
NEW = " (new)"


def _cells(r: dict) -> list[str]:
    """A result row's table cells, :data:`COLUMNS` but the date."""
    verdict = "-" if r["success"] is None else ("yes" if r["success"] else "**no**")
    return [r["task"], r["planner"], f"{r['control_timestep']:g}", f"{r['sim_time']:.2f}",
            f"{r['wall_time']:.2f}", f"{r['realtime_factor']:.2f}", f"{r['mean_cost']:.4g}",
            f"{r['final_cost']:.4g}", verdict]


def section_table(path: Path, begin: str, end: str) -> tuple[list[dict[str, str]], str]:
    """The table of a marked markdown section as written, and the section's text.

    Returns:
        One dict per table row (header cell -> cell; a short row lacks the missing columns), and
        the text between the markers ("" when the file or the section is missing).
    """
    text = path.read_text() if path.exists() else ""
    if begin not in text or end not in text:
        return [], ""
    body = text.split(begin, 1)[1].split(end, 1)[0]
    header, rows = None, []
    for line in body.splitlines():
        if not line.startswith("|") or set(line) <= set("|-: "):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
        else:
            rows.append(dict(zip(header, cells, strict=False)))
    return rows, body


def section_rows(path: Path, begin: str = BEGIN, end: str = END) -> dict[str, dict]:
    """The rows of the task section of a markdown file as it is: task -> row.

    Each row is ``{"task", "cells", "date", "reason"}``: its cells in :data:`COLUMNS` order (the
    date apart; a column the file lacks reads "-"), the date it ran on (its own column, else the
    section's "run on" date) and its line under "Success criteria as judged" (or None).
    """
    table, body = section_table(path, begin, end)
    run_on = re.search(r"run on (\d{4}-\d{2}-\d{2})", body)
    rows = {}
    for row in table:
        if "task" not in row:
            continue
        row_date = row.get("date", run_on.group(1) if run_on else "-").removesuffix(NEW)
        rows[row["task"]] = {"task": row["task"], "cells": [row.get(c, "-") for c in COLUMNS[:-1]],
                             "date": row_date, "reason": None}
    for line in body.splitlines():
        task, sep, reason = line.removeprefix("- ").partition(": ")
        if line.startswith("- ") and sep and task in rows:
            rows[task]["reason"] = reason
    return rows


def task_names(items: Sequence[str], command: str) -> tuple[list[str], list[str]] | None:
    """The task names a bench's ``--tasks`` gives, and the paths among them.

    A path (a folder, a ``.py`` file) loads the user's tasks from it; a name is matched
    case-insensitively. An unknown name is reported on stderr (as ``command``) and gives None.
    """
    from recede.server.engine.registry import add_tasks

    names, paths = [], []
    for item in items:
        if os.path.sep in item or item.endswith(".py") or Path(item).is_dir():
            names += add_tasks(item)
            paths.append(item)
        else:
            names.append(item)
    known = {n.lower(): n for n in task_definitions()}
    unknown = [n for n in names if n.lower() not in known]
    if unknown:
        print(f"{command}: unknown task(s) {', '.join(unknown)}; tasks: "
              f"{', '.join(sorted(known.values()))}", file=sys.stderr)
        return None
    return [known[n.lower()] for n in names], paths


def publish(section: Sequence[str], kept: int, output: str, json_path: str, payload: dict,
            begin: str = BEGIN, end: str = END) -> None:
    """Prints a bench's new rows, then writes its section and its JSON file (where given).

    Args:
        section: the markdown section (:func:`markdown`'s lines).
        kept: how many rows of earlier runs are in it (then only the new rows are printed).
        output: the markdown file ("" to skip).
        json_path: the JSON file ("" to skip).
        payload: what the JSON file holds.
        begin: the marker line that opens the section.
        end: the marker line that closes it.
    """
    table = [line for line in section if line.startswith("|")]
    print("\n".join(table[:2] + [line for line in table[2:] if NEW in line or not kept]))
    if kept:
        print(f"(kept {kept} row(s) of earlier runs)")
    if output:
        write_section(Path(output), section, begin, end)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(payload, indent=2) + "\n")
    if output or json_path:
        print(f"wrote {' and '.join(x for x in (output, json_path) if x)}", file=sys.stderr)


def markdown(rows: Sequence[dict], host: dict, date: str,
             kept: Sequence[dict] = ()) -> list[str]:
    """The BENCHMARKS.md section of a run.

    Args:
        rows: this run's results (:func:`bench_tasks`).
        host: the machine (:func:`machine`).
        date: this run's date.
        kept: rows of earlier runs to keep (as :func:`section_rows` gives them, or results with
            their ``date``); with any, this run's rows are marked ``(new)``.
    """
    mark = NEW if kept else ""
    table = [(_cells(r), date + mark, r["reason"]) for r in rows]
    for r in kept:
        cells = r["cells"] if "cells" in r else _cells(r)
        table.append((cells, r.get("date") or "-", r.get("reason")))
    table.sort(key=lambda t: t[0][0])
    lines = [
        BEGIN,
        "## Tasks in closed loop (`recede bench tasks`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; Python {host['python']}, MuJoCo "
        f"{host['mujoco']}; run on {date}. Each task runs from its `home` keyframe with its "
        "default planner and settings (seed 0) for its demo duration, with "
        f"{rows[0]['iterations_per_step'] if rows else 1} planner iteration(s) per control step. "
        "Targets: every task meets its success criterion; "
        f"{', '.join(SMALL_TASKS[:-1])} and {SMALL_TASKS[-1]} run faster than real time."
        + (f" Rows marked `{NEW.strip()}` ran on this date and machine; the others are kept "
           "from earlier runs, on the dates shown." if kept else ""),
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join([*cells, when]) + " |" for cells, when, _ in table]
    lines += ["", "Success criteria as judged:", ""]
    lines += [f"- {cells[0]}: {reason}" for cells, _, reason in table if reason]
    lines += ["", END]
    return lines


def write_section(path: Path, lines: Sequence[str], begin: str = BEGIN, end: str = END) -> None:
    """Replaces (or appends) a marked section of a markdown file (default: the task bench's).

    Args:
        path: the markdown file (created if missing).
        lines: the section, its ``begin`` and ``end`` marker lines included.
        begin: the marker line that opens the section in the file.
        end: the marker line that closes it.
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
    given = task_names(args.tasks, "recede bench")
    if given is None:
        return 2
    names = given[0]
    rows = bench_tasks(names or None, args.duration, args.iterations, args.seed)
    host, date = machine(), time.strftime("%Y-%m-%d")
    for r in rows:
        r["date"] = date
    fresh = {r["task"] for r in rows}
    earlier = []  # a partial run keeps the other tasks' results, each with its own date
    if names and args.json and Path(args.json).is_file():
        last = json.loads(Path(args.json).read_text())
        earlier = [{**r, "date": r.get("date", last.get("date", "-"))}
                   for r in last.get("tasks", []) if r["task"] not in fresh]
    kept = {}
    if names and args.output:
        kept = {t: r for t, r in section_rows(Path(args.output)).items() if t not in fresh}
    kept.update({r["task"]: r for r in earlier if r["task"] not in kept})
    section = markdown(rows, host, date, kept=list(kept.values()))
    merged = sorted(earlier + rows, key=lambda r: r["task"])
    publish(section, len(kept), args.output, args.json,
            {"machine": host, "date": date, "tasks": merged})
    failed = [r["task"] for r in rows if r["success"] is False]
    return 1 if failed else 0
