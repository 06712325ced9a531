"""Robust planning's cost: planner iteration time per randomised copy of the planning model.

For cartpole and quadruped_flat with predictive sampling (their own settings), the median
iteration time with robust planning off and with K = 1, 2, 4, 8 copies (masses scaled in
[0.8, 1.2]), one rollout thread, after warm-up iterations. Writes its section of BENCHMARKS.md
(between markers) and ``benchmarks/results/robust.json``.

    python benchmarks/bench_robust.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from recede.server.engine.agent import Agent
from recede.server.tools.bench import machine
from recede.server.tools.report import write_section

ROOT = Path(__file__).resolve().parent.parent
BEGIN = "<!-- bench_robust: begin -->"
END = "<!-- bench_robust: end -->"
TASKS = ("cartpole", "quadruped_flat")
COPIES = (1, 2, 4, 8)


def iteration_ms(task: str, settings: dict, repeats: int) -> float:
    """Median planner iteration time (ms) of ``task`` with ``settings``, one rollout thread."""
    with Agent(task, settings=settings, nthread=1) as agent:
        agent.planner_step(3)  # warm-up: buffers, the execution choice
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            agent.planner_step()
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def bench(quick: bool = False) -> dict:
    """Iteration times without robust planning and at each K."""
    repeats = 10 if quick else 40
    out = {}
    for task in TASKS:
        base = iteration_ms(task, {}, repeats)
        rows = {"off": base}
        for k in COPIES:
            rows[str(k)] = iteration_ms(task, {"robust_repetitions": k,
                                               "robust_mass": [0.8, 1.2]}, repeats)
        out[task] = rows
        print(f"{task}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in rows.items()), file=sys.stderr)
    return out


def markdown(results: dict, host: dict, date: str) -> list[str]:
    """The BENCHMARKS.md section."""
    lines = [
        BEGIN,
        "## Robust planning: iteration time per randomised copy (`benchmarks/bench_robust.py`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; run on {date}. Predictive sampling with "
        "the task's settings, one rollout thread, median of the iterations after warm-up; each "
        "candidate rolled out on K copies of the planning model (masses scaled in [0.8, 1.2]).",
        "",
        "| task | off (ms) | " + " | ".join(f"K = {k} (ms)" for k in COPIES) +
        " | per extra copy (ms) |",
        "|" + "---|" * (len(COPIES) + 3),
    ]
    for task, rows in results.items():
        slope = np.polyfit(COPIES, [rows[str(k)] for k in COPIES], 1)[0]
        lines.append(f"| {task} | {rows['off']:.2f} | "
                     + " | ".join(f"{rows[str(k)]:.2f}" for k in COPIES) + f" | {slope:.2f} |")
    return [*lines, "", END]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    parser.add_argument("--output", default=str(ROOT / "BENCHMARKS.md"),
                        help="markdown file whose section is replaced ('' to skip)")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "robust.json"),
                        help="JSON results ('' to skip)")
    args = parser.parse_args()
    results = bench(args.quick)
    host, date = machine(), time.strftime("%Y-%m-%d")
    section = markdown(results, host, date)
    print("\n".join(section))
    if args.output:
        write_section(Path(args.output), section, BEGIN, END)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"machine": host, "date": date,
                                               "iteration_ms": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
