"""Viewer benchmark: what an open browser viewer costs the planner.

    python benchmarks/bench_view.py [--task cartpole] [--window 4] [--windows 4] [--no-browser]
                                    # writes benchmarks/results/view.json

A ``recede serve`` subprocess plans one agent in the background while this process moves its
state at 100 Hz (``SetState``, as a plant would). Windows alternate: no viewer, then a
``recede view --fps 30`` subprocess showing the agent with a headless Chromium on its page
(software WebGL; ``--no-browser`` measures the viewer process alone), started before the window
and stopped after it, so machine noise hits both cases alike. The planner's rate is its
iteration counter (``GetPlannerStats``) over each window, and the viewer process's CPU use
(cores, from /proc) is reported with it. Target: at most 5 % slower with the viewer. Run it on
an otherwise idle machine: the results record the load average. On a 2-core machine the
browser's software rendering competes for the same cores as the planner; ``--no-browser``
separates what the viewer and its streams cost from that.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from recede.client import Agent, start_server
from recede.protocol.zenoh_config import free_loopback_port

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist", "--no-sandbox"]


def _rate(agent: Agent, seconds: float) -> float:
    """Planner iterations per second over a window (from the iteration counter)."""
    first = agent.planner_stats().iterations
    start = time.perf_counter()
    time.sleep(seconds)
    return (agent.planner_stats().iterations - first) / (time.perf_counter() - start)


class _Plant(threading.Thread):
    """Moves the agent's state at 100 Hz, so that the viewer has frames to draw."""

    def __init__(self, address: str, agent_id: str):
        super().__init__(daemon=True)
        self.client = Agent(agent_id=agent_id, server_address=address)
        self.stop = threading.Event()

    def run(self) -> None:
        k = 0
        while not self.stop.wait(0.01):
            k += 1
            self.client.set_state(time=0.01 * k, qpos=[0.5 * np.sin(0.02 * k), 3.0],
                                  qvel=[0.0, 0.0])
        self.client.close()


def _cpu_seconds(pid: int) -> float:
    """CPU time (user + system, s) a process has used (Linux: /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _open_viewer(address: str, agent_id: str, browser) -> tuple[subprocess.Popen, object]:
    """A ``recede view`` subprocess at 30 fps, and a browser page on it (or None)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "recede.server.tools.cli", "view", "--server", address,
         "--agent", agent_id, "--port", "0", "--fps", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    url = proc.stdout.readline().split("recede view: ", 1)[-1].strip()
    page = None
    if browser is not None:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.get_by_text(agent_id).first.wait_for(timeout=60_000)
    time.sleep(1.0)  # the viewer has built the scene and subscribed
    return proc, page


def bench_view(task: str, window: float, windows: int, use_browser: bool) -> dict:
    """Alternating windows without and with a viewer; returns the figures."""
    port = free_loopback_port()
    process, address = start_server("--zenoh-port", str(port), "--server-id", "bench")
    chromium = shutil.which("chromium")
    playwright = browser = None
    if use_browser and chromium:
        from playwright.sync_api import sync_playwright

        playwright = sync_playwright().start()
        browser = playwright.chromium.launch(executable_path=chromium, headless=True,
                                             args=CHROMIUM_ARGS)
    without, with_viewer, viewer_cpu = [], [], []
    try:
        with Agent(task, server_address=address) as agent:
            plant = _Plant(address, agent.agent_id)
            plant.start()
            agent.start_planning()
            time.sleep(1.0)
            for _ in range(windows):
                without.append(_rate(agent, window))
                viewer, page = _open_viewer(address, agent.agent_id, browser)
                try:
                    cpu, start = _cpu_seconds(viewer.pid), time.perf_counter()
                    with_viewer.append(_rate(agent, window))
                    viewer_cpu.append((_cpu_seconds(viewer.pid) - cpu)
                                      / (time.perf_counter() - start))
                finally:
                    if page is not None:
                        page.close()
                    viewer.terminate()
                    viewer.wait(timeout=30)
                time.sleep(0.5)
            agent.stop_planning()
            plant.stop.set()
            plant.join(timeout=5)
    finally:
        if browser is not None:
            browser.close()
            playwright.stop()
        process.terminate()
        process.wait(timeout=10)
    rate_without, rate_with = float(np.median(without)), float(np.median(with_viewer))
    return {
        "task": task,
        "browser": browser is not None,
        "fps": 30,
        "rate_without_viewer": rate_without,
        "rate_with_viewer": rate_with,
        "slowdown": 1.0 - rate_with / rate_without,
        "viewer_cpu_cores": float(np.median(viewer_cpu)),
        "load_average_1min": os.getloadavg()[0],
        "windows": {"without": without, "with": with_viewer, "seconds": window},
        "date": time.strftime("%Y-%m-%d"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="cartpole")
    parser.add_argument("--window", type=float, default=4.0, help="seconds per window")
    parser.add_argument("--windows", type=int, default=4, help="windows of each case")
    parser.add_argument("--no-browser", action="store_true",
                        help="the viewer process alone, no browser on its page")
    parser.add_argument("--json", default=str(ROOT / "benchmarks/results/view.json"))
    args = parser.parse_args()
    results = bench_view(args.task, args.window, args.windows, not args.no_browser)
    Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    print(f"{args.task}: {results['rate_without_viewer']:.1f} iterations/s without a viewer, "
          f"{results['rate_with_viewer']:.1f} with one at 30 fps"
          f"{' and a browser' if results['browser'] else ''}: "
          f"{100 * results['slowdown']:+.1f} % slower (target <= 5 %); the viewer process used "
          f"{results['viewer_cpu_cores']:.2f} cores; load average "
          f"{results['load_average_1min']:.1f}")


if __name__ == "__main__":
    main()
