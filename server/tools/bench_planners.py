"""``recede bench planners``: every planner on the small and medium tasks, in closed loop.

For each task x planner: a closed-loop run (:func:`recede.server.tools.demo.run_closed_loop`)
from the task's ``home`` state for its demo duration (unless given), with the planner's own
defaults and the task's ``agent_*`` settings (what ``recede demo TASK --planner NAME`` gives),
a fixed budget of planner iterations per control step, once per seed (``--seeds N``). It
reports how many seeds met the task's success criterion, whether the README says the planner
suits the task (:data:`SUITS`: those pairs must succeed on :data:`MIN_SUCCESS_RATE` of the
seeds, else the bench exits 1), planner iterations per second of wall time, the real-time
factor and the median mean and final cost with the final cost's range.
Results go to a marked section of ``BENCHMARKS.md`` and to a JSON file, with the machine; a
run of some tasks or planners keeps the other pairs' rows
(:class:`recede.server.tools.report.Report`). A task's settings tuned for its default planner
(``sampling_*`` numerics, say) reach only that planner: the table shows what each planner does
out of the box.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

from recede.server.engine.agent import Agent
from recede.server.engine.planners import PLANNERS
from recede.server.tools.bench import (
    SEEDS_NOTE,
    cost_range_cell,
    machine,
    run_seeds,
    seed_list,
    seeds_text,
    successes_cell,
    summarise,
    task_names,
)
from recede.server.tools.exit_codes import EXIT_FAILED, EXIT_USAGE
from recede.server.tools.report import Report, kept_note, publish

BEGIN = "<!-- recede bench planners: begin -->"
END = "<!-- recede bench planners: end -->"
# Small and medium tasks: the humanoids, the quadrupeds, the hand and the arm take minutes per
# planner on 2 cores and are left to `recede bench tasks` with their default planners.
DEFAULT_TASKS = ("particle", "cartpole", "acrobot", "swimmer", "quadrotor")
COLUMNS = ("task", "planner", "suits", "successes", "iterations/s", "real-time factor",
           "mean cost", "final cost", "final cost range", "wall (s)", "date")


# The tasks each planner is meant for (of DEFAULT_TASKS), as the README's "Which planner for
# which task" says (tests/test_bench_planners.py keeps the two the same). The bench holds each
# pair to MIN_SUCCESS_RATE of its seeds; the other pairs it runs and shows, unheld.
SUITS = {
    "sampling": ("particle", "cartpole", "acrobot", "swimmer", "quadrotor"),
    "gradient": ("particle", "cartpole", "swimmer", "quadrotor"),
    "ilqg": ("particle", "swimmer", "quadrotor"),
    "ilqs": ("particle", "cartpole", "swimmer", "quadrotor"),
    "robust_sampling": ("particle", "cartpole", "acrobot", "swimmer"),
    "cross_entropy": ("particle", "cartpole", "acrobot", "swimmer"),
    "sample_gradient": ("particle", "cartpole"),
    "mppi": ("particle", "cartpole", "acrobot", "swimmer"),
}
MIN_SUCCESS_RATE = 0.9


def suits(planner: str, task: str) -> bool:
    """Whether the README says ``planner`` is meant for ``task``."""
    return task in SUITS.get(planner, ())


def bench_planners(tasks: Sequence[str] = DEFAULT_TASKS, planners: Sequence[str] | None = None,
                   duration: float | None = None, iterations: int = 1,
                   seeds: Sequence[int] = (0,), progress: bool = True) -> list[dict]:
    """Runs each task with each planner in closed loop, once per seed; one row per pair.

    Args:
        tasks: task names.
        planners: planner names (default: every registered planner).
        duration: sim seconds per run (default: each task's ``demo_duration``).
        iterations: planner iterations per control step.
        seeds: the seeds (:func:`recede.server.tools.bench.run_seeds`).
        progress: a progress bar per run on stderr.

    Returns:
        One :func:`recede.server.tools.bench.summarise` row per pair, with ``suits``
        (:func:`suits`) and ``held``: for a pair it suits, whether at least
        :data:`MIN_SUCCESS_RATE` of the seeds succeeded (None for the others).
    """
    rows = []
    for task in tasks:
        for planner in planners or sorted(PLANNERS):
            runs = run_seeds(lambda seed, t=task, p=planner: Agent(t, planner=p, seed=seed),
                             seeds, duration, iterations, label=f"{task:<12} {planner:<16}",
                             progress=progress)
            row = judged(summarise(runs, iterations))
            rows.append(row)
            if progress:
                print(f"  {task} {planner}: success {successes_cell(row)}, "
                      f"{row['iterations_per_second']:.0f} it/s, {row['realtime_factor']:.2f}x "
                      f"real time, mean cost {row['mean_cost']:.4g}", file=sys.stderr)
    return rows


def judged(row: dict) -> dict:
    """``row`` with ``suits`` (:func:`suits`) and ``held``.

    ``held``: for a pair it suits, whether at least :data:`MIN_SUCCESS_RATE` of the seeds
    succeeded (None for the others).
    """
    row["suits"] = suits(row["planner"], row["task"])
    row["held"] = None
    if row["suits"] and row.get("successes") is not None:
        row["held"] = row["successes"] >= MIN_SUCCESS_RATE * len(row.get("seeds", [0]))
    return row


def _cells(r: dict) -> list[str]:
    successes = successes_cell(r).strip("*")
    if r["held"] is False or (r["held"] is None and r["success"] is False):
        successes = f"**{successes}**"  # a claim that failed, or a failure where none is claimed
    return [r["task"], r["planner"], "yes" if r["suits"] else "no", successes,
            f"{r['iterations_per_second']:.0f}", f"{r['realtime_factor']:.2f}",
            f"{r['mean_cost']:.4g}", f"{r['final_cost']:.4g}", cost_range_cell(r),
            f"{r['wall_time']:.1f}"]


def _order(key: tuple[str, ...]) -> tuple:
    """Rows in :data:`DEFAULT_TASKS`' order (other tasks after, by name), then by planner."""
    task, planner = key
    return (DEFAULT_TASKS.index(task) if task in DEFAULT_TASKS else len(DEFAULT_TASKS), task,
            planner)


REPORT = Report(BEGIN, END, COLUMNS, ("task", "planner"), "runs", _cells, _order)


def markdown(rows: Sequence[dict], host: dict, date: str,
             kept: Sequence[dict] = ()) -> list[str]:
    """The BENCHMARKS.md section of a run, with ``kept`` rows of earlier runs beside it."""
    budget = rows[0]["iterations_per_step"] if rows else 1
    # Kept result rows (from the JSON file) are judged by today's claims too.
    judged_rows = [*rows, *(r for r in kept if "suits" in r)]
    claimed = [r for r in judged_rows if r["suits"]]
    held = sum(bool(r["held"]) for r in claimed)
    lines = [
        BEGIN,
        "## Planners x tasks in closed loop (`recede bench planners`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; Python {host['python']}, MuJoCo "
        f"{host['mujoco']}; run on {date}. Each task runs for its demo duration with {budget} "
        f"planner iteration(s) per control step, once per seed ({seeds_text(rows)}), each "
        "planner with its own default settings and the task's `agent_*` settings (as `recede "
        "demo TASK --planner NAME`): a task's settings tuned for its default planner reach that "
        f"planner only. {SEEDS_NOTE} Iterations/s is planner iterations over the run's wall "
        "time (physics and cost included). *Suits*: the README says the planner is meant for "
        f"the task, and the bench holds it to at least {MIN_SUCCESS_RATE:.0%} of the seeds "
        f"({held} of {len(claimed)} such pairs held); in bold, a held pair that "
        "fell short, or a failure elsewhere." + kept_note(kept),
        "",
        *REPORT.table(rows, date, kept),
        "",
        END,
    ]
    return lines


def main(args) -> int:
    """``recede bench planners`` (see ``recede bench planners --help``)."""
    given = task_names(args.tasks, "recede bench planners") if args.tasks else (
        list(DEFAULT_TASKS), [])
    if given is None:
        return EXIT_USAGE
    unknown = [p for p in args.planners if p.lower() not in PLANNERS]
    if unknown:
        print(f"recede bench planners: unknown planner(s) {', '.join(unknown)}; planners: "
              f"{', '.join(sorted(PLANNERS))}", file=sys.stderr)
        return EXIT_USAGE
    planners = [p.lower() for p in args.planners] or None
    rows = bench_planners(given[0], planners, args.duration, args.iterations,
                          seed_list(args.seed, args.seeds))
    host, date = machine(), time.strftime("%Y-%m-%d")
    for r in rows:
        r["date"] = date
    # A run of some tasks or planners keeps the other pairs' results, each with its own date.
    earlier, kept = REPORT.kept(rows, args.output, args.json,
                                partial=bool(args.tasks or args.planners))
    for r in earlier:  # judged by today's claims (rows as written keep their cells)
        judged(r)
    merged = sorted(earlier + rows, key=lambda r: _order(REPORT.key(r)))
    publish(markdown(rows, host, date, kept), len(kept), args.output, args.json,
            {"machine": host, "date": date, "runs": merged}, BEGIN, END)
    short = [f"{r['planner']} on {r['task']} ({successes_cell(r).strip('*')})"
             for r in rows if r["held"] is False]
    if short:
        print(f"recede bench planners: below {MIN_SUCCESS_RATE:.0%} where the README says the "
              f"planner suits the task: {', '.join(short)}", file=sys.stderr)
    return EXIT_FAILED if short else 0
