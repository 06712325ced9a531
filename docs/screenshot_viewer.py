"""Makes the README's picture of the viewer from a real run: ``docs/viewer.png``.

    python docs/screenshot_viewer.py [--task quadruped_flat] [--seconds 6] [--output FILE]

A private ``recede serve`` plans the task in the background while its own plant steps at
``--pace`` times real time (``Step``, the server's plant under the published policy; half real
time by default, so that a 2-core machine plans fast enough); ``recede view``'s viewer
shows the agent and a headless Chromium (Debian's, software WebGL) takes the screenshot.
Needs ``pip install "recede[view]" playwright`` and ``chromium``.
"""

from __future__ import annotations

import argparse
import shutil
import threading
import time
from pathlib import Path

from recede.client import Agent, start_server
from recede.client.viewer import Viewer

HERE = Path(__file__).resolve().parent
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist", "--no-sandbox"]


def _run_plant(agent: Agent, stop: threading.Event, pace: float) -> None:
    """Steps the server's plant at ``pace`` times real time, one control step at a time."""
    dt = agent.description.model.planning_timestep
    steps = max(1, round(dt / agent.description.model.timestep))
    next_step = time.monotonic()
    while not stop.is_set():
        agent.step(steps=steps)
        next_step += dt / pace
        stop.wait(max(0.0, next_step - time.monotonic()))


def _shrink(path: str) -> None:
    """Re-saves the PNG with a 256-colour palette: a quarter of the size, the same picture."""
    from PIL import Image

    Image.open(path).convert("RGB").quantize(256).save(path, optimize=True)


def main() -> None:
    """Runs the task, opens the page, writes the screenshot."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="quadruped_flat")
    parser.add_argument("--seconds", type=float, default=6.0, help="wall seconds before the shot")
    parser.add_argument("--pace", type=float, default=0.5, help="sim seconds per wall second")
    parser.add_argument("--output", default=str(HERE / "viewer.png"))
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("needs Debian's chromium (apt-get install chromium)")
    process, address = start_server()
    stop = threading.Event()
    try:
        with Agent(args.task, server_address=address) as agent, \
                Viewer(address, agent_id=agent.agent_id, port=0, fps=30) as viewer:
            agent.start_planning()
            plant = threading.Thread(target=_run_plant, args=(agent, stop, args.pace), daemon=True)
            plant.start()
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, headless=True,
                                            args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1400, "height": 860})
                page.goto(viewer.url)
                page.get_by_text(agent.agent_id).first.wait_for(timeout=60_000)
                for button in page.locator(".mantine-Notification-closeButton").all():
                    button.click()  # the "software WebGL" toast: not part of the picture
                time.sleep(args.seconds)
                page.screenshot(path=args.output)
                _shrink(args.output)
                browser.close()
            stop.set()
            plant.join(timeout=10)
            agent.stop_planning()
    finally:
        stop.set()
        process.terminate()
        process.wait(timeout=10)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
