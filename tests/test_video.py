"""``recede demo --video``: offscreen frames at real-time rate, a following camera, traces, errors.

Rendering runs on EGL here (Mesa's software driver on CI: no GPU needed); videos are decoded
back with imageio.
"""

from __future__ import annotations

import ctypes.util
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from recede.protocol.state import State
from recede.server.engine.agent import Agent
from recede.server.engine.registry import load_task
from recede.server.tools import video
from recede.server.tools.cli import main
from recede.server.tools.demo import plot_figure, run_closed_loop, state_names

imageio = pytest.importorskip("imageio.v2")

# A red ball on a free joint, far from anything else in view (a grey floor), lit from above.
BALL_XML = """
<mujoco model="ball">
  <!-- A stated framing (the default camera looks at the centre from 1.5 extents), so the
       floor's size does not decide how big the ball looks. -->
  <statistic center="0 0 0" extent="2"/>
  <option gravity="0 0 0"/>
  <visual><headlight ambient="0.6 0.6 0.6"/></visual>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1" pos="0 0 -1" rgba="0.5 0.5 0.5 1"/>
    <body name="ball">
      <freejoint name="root"/>
      <geom type="sphere" size="0.3" rgba="1 0 0 1"/>
    </body>
    <geom name="marker" type="box" size="0.05 0.05 0.05" pos="0 0 -0.95" rgba="0 0 1 1"/>
  </worldbody>
  <!-- Actuated, so the ball is a robot to follow, not an object a robot handles. -->
  <actuator><motor joint="root" gear="1 0 0 0 0 0"/></actuator>
</mujoco>
"""
# Pixels of the centroid's distance from the image centre that still count as centred (the
# ball's radius on screen is about 40 pixels at 320 x 240).
CENTRED_PX = 6
SMALL = (320, 240)


def _ball_state(model: mujoco.MjModel, x: float) -> State:
    data = mujoco.MjData(model)
    data.qpos[0] = x
    return State.from_data(data)


def _red_centroid(image: np.ndarray) -> np.ndarray:
    """(column, row) of the pixels that are clearly red (the ball)."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    rows, cols = np.nonzero((r > 120) & (g < 60) & (b < 60))
    assert rows.size > 50, "the ball is not in view"
    return np.array([cols.mean(), rows.mean()])


def test_camera_follows_the_free_body():
    model = mujoco.MjModel.from_xml_string(BALL_XML)
    assert video.free_body(model) == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "ball")
    centre = np.array(SMALL) / 2
    with video.SceneRenderer(model, *SMALL) as following:
        for x in (0.0, 1.5, 3.0):
            offset = _red_centroid(following.render(_ball_state(model, x))) - centre
            assert np.all(np.abs(offset) < CENTRED_PX), (x, offset)
    # The same moves seen by a camera that stays put: the ball leaves the centre, so the test
    # above measures the following, not a ball that never moved on screen.
    still = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, still)
    with video.SceneRenderer(model, *SMALL, camera=still) as fixed:
        moved = _red_centroid(fixed.render(_ball_state(model, 1.0))) - centre
    assert np.max(np.abs(moved)) > 5 * CENTRED_PX


def test_a_model_without_a_free_robot_is_framed_not_tracked():
    slide = BALL_XML.replace('<freejoint name="root"/>', '<joint name="root" type="slide"/>')
    slide = slide.replace('gear="1 0 0 0 0 0"', 'gear="1"')
    unactuated = BALL_XML.replace("<actuator>", "<!--").replace("</actuator>", "-->")
    for xml in (slide, unactuated):  # no free joint; a free object nothing drives (a cube)
        model = mujoco.MjModel.from_xml_string(xml)
        assert video.free_body(model) is None
        assert video.default_camera(model).type == mujoco.mjtCamera.mjCAMERA_FREE


def test_the_tasks_robots_are_followed_and_handled_objects_are_not():
    def followed(name: str) -> str | None:
        model = load_task(name).model
        body = video.free_body(model)
        return None if body is None else mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body)

    assert followed("humanoid_stand") == "torso"
    assert followed("hand") is None and followed("cartpole") is None


def test_traces_are_drawn_in_their_colour():
    model = mujoco.MjModel.from_xml_string(BALL_XML)
    state = _ball_state(model, 0.0)
    # A path from the ball out to the side, in front of the floor.
    trace = np.stack([np.linspace(0.4, 1.5, 12), np.zeros(12), np.zeros(12)], axis=1)[:, None]
    colour = (np.array(video.TRACE_COLOURS[0][:3]) * 255).astype(int)

    def coloured(image: np.ndarray) -> int:
        return int(np.sum(np.all(np.abs(image.astype(int) - colour) < 40, axis=-1)))

    with video.SceneRenderer(model, *SMALL) as renderer:
        plain = renderer.render(state)
        traced = renderer.render(state, trace)
    assert coloured(plain) == 0
    assert coloured(traced) > 50


def _frames(path) -> list[np.ndarray]:
    with imageio.get_reader(str(path), format="FFMPEG") as reader:
        return [np.asarray(f) for f in reader]


def test_demo_video_has_real_time_frames_that_differ(tmp_path, capsys):
    out = tmp_path / "particle.mp4"
    code = main(["demo", "particle", "--duration", "1.5", "--seed", "3", "--video", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    frames = _frames(out)
    # 30 frames per simulated second: 1.5 s is 45 frames, whatever the machine's speed.
    assert len(frames) == video.frame_count(1.5, video.DEFAULT_FPS) == 45
    assert frames[0].shape == (video.DEFAULT_HEIGHT, video.DEFAULT_WIDTH, 3)
    # The particle moves to its goal: consecutive frames differ, and the end is not the start.
    changed = [np.mean(np.abs(a.astype(int) - b.astype(int))) for a, b in zip(frames, frames[1:])]
    assert sum(c > 0.05 for c in changed) >= len(changed) // 2, changed
    assert np.mean(np.abs(frames[0].astype(int) - frames[-1].astype(int))) > 0.5
    assert f"video: {out}, 45 frames" in err


def test_frames_follow_simulated_time():
    # A frame each 1/fps s from the start: frame_count is the ceiling of duration * fps, and a
    # recorder stops there even if the run goes on.
    assert video.frame_count(1.0, 30) == 30
    assert video.frame_count(0.5, 30) == 15
    assert video.frame_count(0.01, 30) == 1
    assert video.frame_count(1.01, 30) == 31


def test_video_of_a_remote_demo(tmp_path, capsys):
    from recede.client import start_server

    proc, address = start_server("--no-zenoh")
    try:
        out = tmp_path / "remote.mp4"
        code = main(["demo", "particle", "--server", address, "--duration", "0.5",
                     "--video", str(out)])
        err = capsys.readouterr().err
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert code in (0, 1), err  # 0.5 s may be too short for the goal: the video is the point
    frames = _frames(out)
    assert len(frames) == 15
    assert np.mean(np.abs(frames[0].astype(int) - frames[-1].astype(int))) > 0.1


def test_missing_extra_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import now raises ImportError
    out = tmp_path / "never.mp4"
    code = main(["demo", "particle", "--duration", "0.2", "--video", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert "pip install 'recede[video]'" in err and "Traceback" not in err
    assert not out.exists()


def test_video_into_a_missing_folder_is_a_usage_error(tmp_path, capsys):
    code = main(["demo", "particle", "--duration", "0.2", "--video",
                 str(tmp_path / "nowhere" / "run.mp4")])
    assert code == 2 and "no such folder" in capsys.readouterr().err


def test_backend_choice(monkeypatch):
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert video.gl_backend() == "osmesa"  # asked for by name
    monkeypatch.delenv("MUJOCO_GL")
    found = {"EGL": None, "OSMesa": "libOSMesa.so.8"}
    monkeypatch.setattr(ctypes.util, "find_library", found.get)
    assert video.gl_backend() == "osmesa"  # no EGL: the fallback
    found["EGL"] = "libEGL.so.1"
    assert video.gl_backend() == "egl"
    found.update(EGL=None, OSMesa=None)
    with pytest.raises(video.VideoError, match="EGL or OSMesa"):
        video.gl_backend()
    monkeypatch.setenv("MUJOCO_GL", "disable")
    with pytest.raises(video.VideoError, match="MUJOCO_GL"):
        video.gl_backend()


def test_failed_context_is_a_clear_error():
    model = mujoco.MjModel.from_xml_string(BALL_XML)
    with pytest.raises(video.VideoError, match="cannot create an offscreen OpenGL context"):
        video.SceneRenderer(model, *SMALL, backend="no_such_backend")


def test_plot_has_state_panels():
    with Agent("cartpole", seed=1) as agent:
        result = run_closed_loop(agent, 0.2)
        qpos_names, qvel_names = state_names(agent.model)
    assert qpos_names == result.qpos_names and len(qpos_names) == agent.model.nq
    fig = plot_figure(result)
    ax_qpos, ax_qvel = fig.axes[2], fig.axes[3]
    assert ax_qpos.get_ylabel() == "position (qpos)" and ax_qvel.get_ylabel() == "velocity (qvel)"
    assert [line.get_label() for line in ax_qpos.get_lines()] == list(qpos_names)
    assert len(ax_qvel.get_lines()) == agent.model.nv
    np.testing.assert_array_equal(ax_qpos.get_lines()[1].get_ydata(), result.log.qpos[:, 1])


def test_state_names_of_free_and_ball_joints():
    model = mujoco.MjModel.from_xml_string(
        BALL_XML.replace('<geom type="sphere"', '<body><joint name="b" type="ball"/>'
                         '<geom type="box" size="0.1 0.1 0.1"/></body><geom type="sphere"'))
    qpos, qvel = state_names(model)
    assert qpos == ("root.x", "root.y", "root.z", "root.qw", "root.qx", "root.qy", "root.qz",
                    "b.qw", "b.qx", "b.qy", "b.qz")
    assert qvel == ("root.x", "root.y", "root.z", "root.wx", "root.wy", "root.wz",
                    "b.wx", "b.wy", "b.wz")
    assert (len(qpos), len(qvel)) == (model.nq, model.nv)


def test_cli_renders_with_mujoco_gl_unset(tmp_path):
    # A fresh process, as a user runs it: MUJOCO_GL unset (mujoco picks GLFW at import, which
    # has no display here), and the recorder still makes its own offscreen context.
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = tmp_path / "fresh.mp4"
    proc = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "demo", "particle",
                           "--duration", "0.3", "--video", str(out)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode in (0, 1), proc.stderr
    assert len(_frames(out)) == 9
