"""Makes the README's video frame: a real ``recede demo --video`` run, one frame kept as a PNG.

Usage (from the repository root, with ``pip install -e ".[video]"``)::

    python docs/make_video_frame.py [--task quadrotor] [--duration 4] [--at 3] \
        [--out docs/video-frame.png]

The demo runs as a user runs it (``recede demo TASK --duration S --seed 0 --video FILE``, in a
subprocess); the frame at ``--at`` seconds of simulated time is decoded from the mp4 and saved
with a 256-colour palette, which keeps the PNG small (well under 300 KB) for the repository.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import imageio.v2 as imageio
from PIL import Image

FPS = 30  # recede's video frame rate (recede.server.tools.video.DEFAULT_FPS)
MAX_BYTES = 300_000


def main() -> int:
    """Runs the demo, keeps one frame; returns the exit code."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="quadrotor", help="task to film (default quadrotor)")
    p.add_argument("--duration", type=float, default=4.0, help="simulated seconds (default 4)")
    p.add_argument("--at", type=float, default=3.0, help="time of the frame kept (s, default 3)")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "video-frame.png")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        video = Path(tmp) / "demo.mp4"
        cmd = [sys.executable, "-m", "recede.server.tools.cli", "demo", args.task,
               "--duration", str(args.duration), "--seed", "0", "--video", str(video)]
        print(" ".join(cmd[2:]), file=sys.stderr)
        run = subprocess.run(cmd, capture_output=True, text=True)
        sys.stderr.write(run.stderr)
        if run.returncode not in (0, 1):  # 1: the task's criterion failed; the film is still good
            return run.returncode
        with imageio.get_reader(str(video), format="FFMPEG") as reader:
            frame = reader.get_data(round(args.at * FPS))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    image = Image.fromarray(frame).quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    image.save(args.out, optimize=True)
    size = args.out.stat().st_size
    print(f"wrote {args.out} ({size / 1e3:.0f} KB)", file=sys.stderr)
    return 0 if size < MAX_BYTES else 1


if __name__ == "__main__":
    sys.exit(main())
