"""``recede bench planners``: every planner on the small and medium tasks, in closed loop.

For each task x planner: a closed-loop run (:func:`recede.server.tools.demo.run_closed_loop`)
from the task's ``home`` state for its demo duration (unless given), with the planner's own
defaults and the task's ``agent_*`` settings (what ``recede demo TASK --planner NAME`` gives),
a fixed budget of planner iterations per control step. It reports the task's success verdict,
planner iterations per second of wall time, the real-time factor and the mean and final cost.
Results go to a marked section of ``BENCHMARKS.md`` and to a JSON file, with the machine. A
task's settings tuned for its default planner (``sampling_*`` numerics, say) reach only that
planner: the table shows what each planner does out of the box.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

from recede.server.engine.agent import Agent
from recede.server.engine.planners import PLANNERS
from recede.server.tools.bench import machine, publish, task_names
from recede.server.tools.demo import ProgressBar, run_closed_loop

BEGIN = "<!-- recede bench planners: begin -->"
END = "<!-- recede bench planners: end -->"
# Small and medium tasks: the humanoids, the quadrupeds, the hand and the arm take minutes per
# planner on 2 cores and are left to `recede bench tasks` with their default planners.
DEFAULT_TASKS = ("particle", "cartpole", "acrobot", "swimmer", "quadrotor")
COLUMNS = ("task", "planner", "success", "iterations/s", "real-time factor", "mean cost",
           "final cost", "wall (s)")


def bench_planners(tasks: Sequence[str] = DEFAULT_TASKS, planners: Sequence[str] | None = None,
                   duration: float | None = None, iterations: int = 1, seed: int = 0,
                   progress: bool = True) -> list[dict]:
    """Runs each task with each planner in closed loop; returns one row per pair.

    Args:
        tasks: task names.
        planners: planner names (default: every registered planner).
        duration: sim seconds per run (default: each task's ``demo_duration``).
        iterations: planner iterations per control step.
        seed: the agents' seed.
        progress: a progress bar per run on stderr.
    """
    rows = []
    for task in tasks:
        for planner in planners or sorted(PLANNERS):
            with Agent(task, planner=planner, seed=seed) as agent:
                span = duration if duration is not None else agent.task.demo_duration
                bar = ProgressBar(label=f"{task:<12} {planner:<16} ") if progress else None
                result = run_closed_loop(agent, span, iterations, progress=bar)
            verdict = result.success
            rows.append({
                "task": result.task, "planner": result.planner,
                "success": None if verdict is None else bool(verdict.success),
                "reason": None if verdict is None else verdict.reason,
                "iterations": result.iterations, "sim_time": result.sim_time,
                "wall_time": result.wall_time,
                "iterations_per_second": result.iterations / max(result.wall_time, 1e-9),
                "realtime_factor": result.realtime_factor,
                "mean_cost": result.mean_cost, "final_cost": result.final_cost,
                "iterations_per_step": iterations,
            })
            if progress:
                r = rows[-1]
                print(f"  {task} {planner}: success {r['success']}, "
                      f"{r['iterations_per_second']:.0f} it/s, {r['realtime_factor']:.2f}x real "
                      f"time, mean cost {r['mean_cost']:.4g}", file=sys.stderr)
    return rows


def _cells(r: dict) -> list[str]:
    verdict = "-" if r["success"] is None else ("yes" if r["success"] else "**no**")
    return [r["task"], r["planner"], verdict, f"{r['iterations_per_second']:.0f}",
            f"{r['realtime_factor']:.2f}", f"{r['mean_cost']:.4g}", f"{r['final_cost']:.4g}",
            f"{r['wall_time']:.1f}"]


def markdown(rows: Sequence[dict], host: dict, date: str) -> list[str]:
    """The BENCHMARKS.md section of a run."""
    budget = rows[0]["iterations_per_step"] if rows else 1
    lines = [
        BEGIN,
        "## Planners x tasks in closed loop (`recede bench planners`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; Python {host['python']}, MuJoCo "
        f"{host['mujoco']}; run on {date}. Each task runs from its `home` keyframe for its demo "
        f"duration with {budget} planner iteration(s) per control step (seed 0), each planner "
        "with its own default settings and the task's `agent_*` settings (as `recede demo TASK "
        "--planner NAME`): a task's settings tuned for its default planner reach that planner "
        "only. Iterations/s is planner iterations over the run's wall time (physics and cost "
        "included).",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in rows]
    lines += ["", "Success criteria as judged:", ""]
    lines += [f"- {r['task']} ({r['planner']}): {r['reason']}" for r in rows if r["reason"]]
    lines += ["", END]
    return lines


def main(args) -> int:
    """``recede bench planners`` (see ``recede bench planners --help``)."""
    given = task_names(args.tasks, "recede bench planners") if args.tasks else (
        list(DEFAULT_TASKS), [])
    if given is None:
        return 2
    unknown = [p for p in args.planners if p.lower() not in PLANNERS]
    if unknown:
        print(f"recede bench planners: unknown planner(s) {', '.join(unknown)}; planners: "
              f"{', '.join(sorted(PLANNERS))}", file=sys.stderr)
        return 2
    planners = [p.lower() for p in args.planners] or None
    rows = bench_planners(given[0], planners, args.duration, args.iterations, args.seed)
    host, date = machine(), time.strftime("%Y-%m-%d")
    publish(markdown(rows, host, date), 0, args.output, args.json,
            {"machine": host, "date": date, "runs": rows}, BEGIN, END)
    return 0
