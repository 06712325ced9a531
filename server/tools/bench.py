"""``recede bench tasks``: every task in closed loop at a fixed planning budget.

For each task: a closed-loop run (:func:`recede.server.tools.demo.run_closed_loop`) of a fixed sim
duration (the task's ``demo_duration`` unless given) from its ``home`` state, with its default
planner and settings, and a fixed budget of planner iterations per control step, once per seed
(``--seeds N``: the seeds vary the planner's randomness and, beyond seed 0, the start:
:func:`recede.server.tools.demo.seeded_start`). It reports how many seeds met the task's
success criterion, the median mean and final weighted cost with the final cost's range, and the
real-time factor at that budget (sim time / wall time: above 1, the loop plans faster than real
time). Results go to a section of
``BENCHMARKS.md`` (between markers, so the rest of the file stays) and to a JSON file, with the
machine's description. A run of some tasks (``--tasks``) updates their rows and keeps the other
tasks' rows as they were (in the markdown section and in the JSON file), each with the date it
ran on; the new rows are marked ``(new)``. Only the new rows go to stdout.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import mujoco
import numpy as np

from recede.server.engine.agent import Agent
from recede.server.engine.registry import task_definitions
from recede.server.engine.rollout import available_cpus
from recede.server.tools.demo import START_QVEL_STD, ProgressBar, run_closed_loop, seeded_start
from recede.server.tools.exit_codes import EXIT_FAILED, EXIT_USAGE
from recede.server.tools.report import Report, kept_note, publish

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


def seed_list(seed: int = 0, seeds: int = 1) -> list[int]:
    """The seeds a bench runs: ``seeds`` of them from ``seed`` on."""
    if seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    return list(range(seed, seed + seeds))


def run_seeds(make_agent: Callable[[int], Agent], seeds: Sequence[int], duration: float | None,
              iterations: int, label: str = "", progress: bool = True) -> list[dict]:
    """One closed-loop run per seed (:func:`~recede.server.tools.demo.seeded_start`).

    Args:
        make_agent: builds the agent of a seed (``Agent(..., seed=seed)``).
        seeds: the seeds.
        duration: sim seconds per run (default: the task's ``demo_duration``).
        iterations: planner iterations per control step.
        label: the progress bar's label.
        progress: a progress bar per run on stderr.

    Returns:
        One dict per run: ``seed``, ``task``, ``planner``, ``success`` (None without a
        criterion), ``reason``, ``sim_time``, ``wall_time``, ``realtime_factor``,
        ``iterations``, ``iterations_per_second``, ``control_timestep``, ``mean_cost`` and
        ``final_cost``.
    """
    runs = []
    for seed in seeds:
        with make_agent(seed) as agent:
            seeded_start(agent, seed)
            span = duration if duration is not None else agent.task.demo_duration
            tag = f" seed {seed}" if len(seeds) > 1 else ""
            bar = ProgressBar(label=f"{label}{tag} ") if progress else None
            result = run_closed_loop(agent, span, iterations, progress=bar)
        verdict = result.success
        runs.append({
            "seed": seed, "task": result.task, "planner": result.planner,
            "success": None if verdict is None else bool(verdict.success),
            "reason": None if verdict is None else verdict.reason,
            "sim_time": result.sim_time, "wall_time": result.wall_time,
            "realtime_factor": result.realtime_factor, "iterations": result.iterations,
            "iterations_per_second": result.iterations / max(result.wall_time, 1e-9),
            "control_timestep": result.control_timestep,
            "mean_cost": result.mean_cost, "final_cost": result.final_cost,
        })
    return runs


def summarise(runs: Sequence[dict], iterations: int) -> dict:
    """One bench row from the runs of one task (and planner) over seeds.

    Costs and rates are medians over the seeds, with the final cost's range; ``successes``
    counts the seeds that met the criterion (None without one) and ``success`` is whether all
    did. ``reason`` is the first seed's verdict, then each failed seed's; ``runs`` keeps every
    run.
    """
    first = runs[0]
    verdicts = [r["success"] for r in runs]
    judged = first["success"] is not None
    failed = [r for r in runs if r["success"] is False]
    reason = first["reason"]
    if len(runs) > 1 and judged:
        reason = f"seed {first['seed']}: {reason}" + "".join(
            f"; failed seed {r['seed']}: {r['reason']}" for r in failed if r is not first)
    finals = [r["final_cost"] for r in runs]

    def median(key: str) -> float:
        return float(np.median([r[key] for r in runs]))

    return {
        "task": first["task"], "planner": first["planner"], "seeds": [r["seed"] for r in runs],
        "successes": sum(bool(v) for v in verdicts) if judged else None,
        "success": (not failed) if judged else None, "reason": reason,
        "sim_time": median("sim_time"), "wall_time": median("wall_time"),
        "realtime_factor": median("realtime_factor"),
        "iterations_per_second": median("iterations_per_second"),
        "iterations_per_step": iterations, "control_timestep": first["control_timestep"],
        "mean_cost": median("mean_cost"), "final_cost": float(np.median(finals)),
        "final_cost_min": min(finals), "final_cost_max": max(finals), "runs": list(runs),
    }


def successes_cell(r: dict) -> str:
    """``k/N`` seeds that met the criterion, in bold when one did not ("-" without one)."""
    if r.get("successes") is None:
        if r.get("success") is None:
            return "-"
        return "yes" if r["success"] else "**no**"  # a row of one seed, written before --seeds
    cell = f"{r['successes']}/{len(r['seeds'])}"
    return cell if r["success"] else f"**{cell}**"


def cost_range_cell(r: dict) -> str:
    """The final cost's range over the seeds (its value with one seed)."""
    low, high = r.get("final_cost_min", r["final_cost"]), r.get("final_cost_max", r["final_cost"])
    return f"{low:.4g}" if low == high else f"{low:.4g} to {high:.4g}"


# How a bench's seeds differ (the markdown sections of both closed-loop benches say it).
SEEDS_NOTE = ("Seed 0 starts at the `home` keyframe exactly; seed k > 0 adds a start velocity "
              f"drawn from N(0, {START_QVEL_STD:g}) per degree of freedom and seeds the planner "
              "with k, standing for the rounding another processor or MuJoCo release makes. "
              "Costs are medians over the seeds; the range is the final cost's over the seeds.")


def seeds_text(rows: Sequence[dict]) -> str:
    """The seeds the rows ran, as ``seeds 0-4`` or ``seed 0``."""
    seeds = sorted({s for r in rows for s in r.get("seeds", [0])}) or [0]
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{len(seeds)} seeds, {seeds[0]}-{seeds[-1]}"
    return "seeds " + ", ".join(map(str, seeds))


def bench_tasks(names: Sequence[str] | None = None, duration: float | None = None,
                iterations: int = 1, seeds: Sequence[int] = (0,),
                progress: bool = True) -> list[dict]:
    """Runs each task in closed loop, once per seed; returns one row per task.

    Args:
        names: tasks to run (default: every registered task).
        duration: sim seconds per task (default: each task's ``demo_duration``).
        iterations: planner iterations per control step (the planning budget).
        seeds: the seeds (each the agent's seed and its start's: :func:`run_seeds`).
        progress: show a progress bar per run on stderr.

    Returns:
        One :func:`summarise` row per task.
    """
    rows = []
    for name in names or sorted(task_definitions()):
        runs = run_seeds(lambda seed, name=name: Agent(name, seed=seed), seeds, duration,
                         iterations, label=f"{name:<15}", progress=progress)
        rows.append(summarise(runs, iterations))
        if progress:
            r = rows[-1]
            print(f"  {r['task']}: {r['realtime_factor']:.2f}x real time, success "
                  f"{successes_cell(r)} ({r['reason']})", file=sys.stderr)
    return rows


COLUMNS = ("task", "planner", "control step (s)", "sim (s)", "wall (s)", "real-time factor",
           "mean cost", "final cost", "final cost range", "successes", "date")


def _cells(r: dict) -> list[str]:
    """A result row's table cells, :data:`COLUMNS` but the date."""
    return [r["task"], r["planner"], f"{r['control_timestep']:g}", f"{r['sim_time']:.2f}",
            f"{r['wall_time']:.2f}", f"{r['realtime_factor']:.2f}", f"{r['mean_cost']:.4g}",
            f"{r['final_cost']:.4g}", cost_range_cell(r), successes_cell(r)]


REPORT = Report(BEGIN, END, COLUMNS, ("task",), "tasks", _cells)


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


def markdown(rows: Sequence[dict], host: dict, date: str,
             kept: Sequence[dict] = ()) -> list[str]:
    """The BENCHMARKS.md section of a run.

    Args:
        rows: this run's results (:func:`bench_tasks`).
        host: the machine (:func:`machine`).
        date: this run's date.
        kept: rows of earlier runs to keep (as :meth:`Report.kept` gives them: results with
            their ``date``, or rows as written); with any, this run's rows are marked ``(new)``.
    """
    lines = [
        BEGIN,
        "## Tasks in closed loop (`recede bench tasks`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; Python {host['python']}, MuJoCo "
        f"{host['mujoco']}; run on {date}. Each task runs with its default planner and "
        f"settings for its demo duration, with {rows[0]['iterations_per_step'] if rows else 1} "
        f"planner iteration(s) per control step, once per seed ({seeds_text(rows)}). "
        + SEEDS_NOTE + " Targets: every task meets its success criterion on every seed; "
        f"{', '.join(SMALL_TASKS[:-1])} and {SMALL_TASKS[-1]} run faster than real time."
        + kept_note(kept),
        "",
        *REPORT.table(rows, date, kept),
        "",
        END,
    ]
    return lines


def main(args) -> int:
    """``recede bench tasks`` (see ``recede bench tasks --help``)."""
    given = task_names(args.tasks, "recede bench")
    if given is None:
        return EXIT_USAGE
    names = given[0]
    rows = bench_tasks(names or None, args.duration, args.iterations,
                       seed_list(args.seed, args.seeds))
    host, date = machine(), time.strftime("%Y-%m-%d")
    for r in rows:
        r["date"] = date
    # A run of some tasks keeps the other tasks' results, each with its own date.
    earlier, kept = REPORT.kept(rows, args.output, args.json, partial=bool(names))
    section = markdown(rows, host, date, kept=kept)
    merged = sorted(earlier + rows, key=lambda r: r["task"])
    publish(section, len(kept), args.output, args.json,
            {"machine": host, "date": date, "tasks": merged}, BEGIN, END)
    failed = [r["task"] for r in rows if r["success"] is False]
    return EXIT_FAILED if failed else 0
