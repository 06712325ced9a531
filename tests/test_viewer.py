"""The browser viewer (issue 14): GetModel, the scene, frame dropping, and a real headless browser.

The browser tests drive Debian's Chromium through playwright (its own browser download is not
used), with WebGL in software (SwiftShader), against a live server, agent and viewer; they skip
only where no Chromium is installed (CI installs it).
"""

from __future__ import annotations

import io
import re
import shutil
import subprocess
import sys
import time
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from conftest import wait_until

from recede.client import Agent, start_server
from recede.client.viewer import Viewer
from recede.client.viewer.scene import Kinematics, geom_meshes
from recede.protocol.zenoh_config import free_loopback_port

DEADLINE = 30.0  # s: generous, for a loaded 2-core CI machine (and software WebGL)
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

SHAPES_XML = """
<mujoco>
  <asset>
    <mesh name="tetra" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/>
    <hfield name="hill" nrow="3" ncol="4" size="1 2 0.5 0.1"
            elevation="0 0 0 0  0 1 1 0  0 0 0 0"/>
    <material name="red" rgba="1 0 0 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1"/>
    <geom name="hill" type="hfield" hfield="hill" pos="5 0 0"/>
    <body name="b" pos="0 0 1">
      <freejoint/>
      <geom name="sphere" type="sphere" size="0.1" material="red"/>
      <geom name="capsule" type="capsule" size="0.05 0.2" pos="0.5 0 0"/>
      <geom name="ellipsoid" type="ellipsoid" size="0.1 0.2 0.3" pos="1 0 0"/>
      <geom name="cylinder" type="cylinder" size="0.1 0.3" pos="1.5 0 0"/>
      <geom name="box" type="box" size="0.1 0.2 0.3" pos="2 0 0" euler="0 0 30"/>
      <geom name="mesh" type="mesh" mesh="tetra" pos="2.5 0 0"/>
      <geom name="hidden" type="sphere" size="0.1" group="4"/>
      <geom name="clear" type="sphere" size="0.1" rgba="1 1 1 0"/>
    </body>
  </worldbody>
</mujoco>
"""


# -- GetModel ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server():
    """A ``recede serve`` streaming on a free loopback port (server id "view")."""
    port = free_loopback_port()
    proc, address = start_server("--zenoh-port", str(port), "--server-id", "view")
    yield SimpleNamespace(address=address, endpoint=f"tcp/127.0.0.1:{port}")
    proc.terminate()
    proc.wait(timeout=30)


def test_get_model_returns_the_agents_model_and_description(server):
    from recede.server import task_definition

    own = mujoco.MjModel.from_xml_path(str(task_definition("cartpole").xml_path))
    with Agent("cartpole", server_address=server.address) as agent, \
            Agent(agent_id=agent.agent_id, server_address=server.address) as attached:
        assert attached.description is None
        model = attached.get_model()
        assert (model.nq, model.ngeom, model.nbody) == (own.nq, own.ngeom, own.nbody)
        np.testing.assert_array_equal(model.geom_size, own.geom_size)
        np.testing.assert_array_equal(model.geom_rgba, own.geom_rgba)
        # The attached client learns what the creator was told.
        assert attached.description.agent_id == agent.agent_id
        assert attached.description.cost_terms == agent.description.cost_terms
        assert attached.description.stream_key == agent.description.stream_key


def test_get_model_returns_a_client_sent_model(server):
    from recede.server import task_definition

    model = mujoco.MjModel.from_xml_path(str(task_definition("cartpole").xml_path))
    model.geom_rgba[:] = [0.1, 0.2, 0.3, 1.0]  # unlike the task's own colours
    with Agent("cartpole", model=model, server_address=server.address) as agent:
        np.testing.assert_allclose(agent.get_model().geom_rgba, model.geom_rgba)


# -- the scene ------------------------------------------------------------------------------------


def _outward(vertices: np.ndarray, faces: np.ndarray, centre: np.ndarray) -> float:
    """Share of faces whose normal points away from ``centre`` (1.0 for a closed convex shape)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    return float(np.mean(np.einsum("ij,ij->i", normals, (a + b + c) / 3 - centre) > 0))


def test_every_kind_of_geom_becomes_a_mesh_of_its_size():
    model = mujoco.MjModel.from_xml_string(SHAPES_XML)
    meshes = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, m.geom): m
              for m in geom_meshes(model)}
    assert set(meshes) == {"floor", "hill", "sphere", "capsule", "ellipsoid", "cylinder", "box",
                           "mesh"}  # hidden group and transparent geoms are not drawn
    half = {"sphere": [0.1] * 3, "capsule": [0.05, 0.05, 0.25], "ellipsoid": [0.1, 0.2, 0.3],
            "cylinder": [0.1, 0.1, 0.3], "box": [0.1, 0.2, 0.3]}
    for name, extent in half.items():
        v, f = meshes[name].vertices, meshes[name].faces
        np.testing.assert_allclose(np.abs(v).max(axis=0), extent, atol=1e-9, err_msg=name)
        assert _outward(v, f, np.zeros(3)) == 1.0, name
        assert f.max() < len(v)
    np.testing.assert_allclose(meshes["sphere"].rgba, [1, 0, 0, 1])  # the material's colour
    # The height field spans its size, its top at size[2] above the geom's frame.
    hill = meshes["hill"].vertices
    np.testing.assert_allclose([hill[:, 0].max(), hill[:, 1].max(), hill[:, 2].max()],
                               [1.0, 2.0, 0.5])
    a, b, c = (hill[meshes["hill"].faces[:, i]] for i in range(3))
    assert np.all(np.cross(b - a, c - a)[:, 2] > 0)  # facing up
    assert np.ptp(meshes["floor"].vertices[:, 0]) > 5  # an infinite plane is drawn wide
    assert len(meshes["mesh"].faces) == 4


def test_kinematics_put_bodies_where_mujoco_does():
    model = mujoco.MjModel.from_xml_string(SHAPES_XML)
    data = mujoco.MjData(model)
    data.qpos[:] = [0.3, -0.2, 1.5, np.cos(0.4), np.sin(0.4), 0, 0]
    mujoco.mj_forward(model, data)
    positions, quats = Kinematics(model).bodies(data.qpos.copy())
    np.testing.assert_allclose(positions, data.xpos, atol=1e-12)
    np.testing.assert_allclose(quats, data.xquat, atol=1e-12)


# -- the viewer without a browser -----------------------------------------------------------------


def test_frames_are_capped_and_the_newest_state_is_drawn(server):
    fps = 10.0
    with Agent("cartpole", server_address=server.address) as agent, \
            Viewer(server.address, agent_id=agent.agent_id, port=0, fps=fps) as viewer:
        wait_until(lambda: viewer.agent_id == agent.agent_id, DEADLINE, "the agent shown")
        wait_until(lambda: viewer.counters.frames, DEADLINE, "a first frame")
        states, frames = viewer.counters.states, viewer.counters.frames
        start = time.monotonic()
        for k in range(400):  # states far faster than frames: most must be skipped
            agent.set_state(time=0.001 * k, qpos=[0.001 * k, 0.0], qvel=[0.0, 0.0])
        wait_until(lambda: viewer.counters.states - states >= 300, DEADLINE, "the states")
        elapsed = time.monotonic() - start
        drawn = viewer.counters.frames - frames
        assert 1 <= drawn <= fps * elapsed + 3, (drawn, elapsed)
        # The last state is the one on the page.
        cart = viewer._view._bodies[1]  # body 1: the cart
        wait_until(lambda: abs(cart.position[0] - 0.399) < 1e-9, DEADLINE, "the newest pose")


@pytest.mark.parametrize("K, T, ntrace, drawn", [(64, 36, 5, 5), (64, 36, 1, 29), (8, 6, 1, 8)])
def test_a_plan_draws_a_bounded_number_of_candidate_segments(K, T, ntrace, drawn):
    # A quadruped's 32 x 5 candidate paths, 15 times a second, were more than a browser drawing
    # in software could keep up with: the drawn plan fell seconds behind the robot.
    from recede.client.stream import Traces
    from recede.client.viewer.app import MAX_CANDIDATE_SEGMENTS, AgentView

    got = {}
    lines = lambda name: SimpleNamespace(set=lambda segments: got.__setitem__(name, segments))  # noqa: E731
    view = SimpleNamespace(_best=lines("best"), _candidates=lines("candidates"),
                           viewer=SimpleNamespace(counters=SimpleNamespace(traces=0)))
    rng = np.random.default_rng(0)
    best, candidates = rng.normal(size=(T, ntrace, 3)), rng.normal(size=(K, T, ntrace, 3))
    AgentView._draw_traces(view, Traces(1, ("trace",) * ntrace, best, candidates))
    assert got["best"].shape == (ntrace * (T - 1), 2, 3)
    np.testing.assert_array_equal(got["best"][0], best[:2, 0])  # the first path's first segment
    assert got["candidates"].shape == (drawn * ntrace * (T - 1), 2, 3)
    assert len(got["candidates"]) <= max(MAX_CANDIDATE_SEGMENTS, ntrace * (T - 1))
    np.testing.assert_array_equal(got["candidates"][0], candidates[0, :2, 0])
    assert view.viewer.counters.traces == 1


def test_agents_come_and_go_in_the_selector(server):
    with Agent("cartpole", server_address=server.address) as first, \
            Viewer(server.address, agent_id=first.agent_id, port=0) as viewer:
        wait_until(lambda: viewer.agent_id == first.agent_id, DEADLINE, "the first agent")
        with Agent("particle", server_address=server.address) as second:
            wait_until(lambda: second.agent_id in viewer.agents, DEADLINE, "the second agent")
        wait_until(lambda: second.agent_id not in viewer.agents, DEADLINE, "it to go")
        assert viewer.agent_id == first.agent_id


def test_controls_reach_the_agent_and_others_changes_show_up(server):
    with Agent("particle", server_address=server.address) as agent, \
            Viewer(server.address, agent_id=agent.agent_id, port=0) as viewer:
        wait_until(lambda: viewer.agent_id == agent.agent_id, DEADLINE, "the agent shown")
        view = viewer._view
        # A gizmo dragged on the page moves the mocap goal (through Update).
        goal = agent.description.model.mocap_bodies[0]
        view._mover(goal)(np.array([0.1, -0.2, 0.01]), np.array([1.0, 0.0, 0.0, 0.0]))
        np.testing.assert_allclose(agent.get_state().mocap_pos[0], [0.1, -0.2, 0.01])
        # Another client's weight and parameter show on the page's controls.
        agent.start_planning()
        agent.set_cost_weights({"Position": 7.5})
        agent.set_task_parameter("Goal speed", 0.5)
        wait_until(lambda: view._weight_sliders["Position"].value == 7.5, DEADLINE,
                   "the weight slider at the new weight")
        wait_until(lambda: view._parameters["Goal speed"].value == 0.5, DEADLINE,
                   "the parameter slider at the new value")
        # The plan is drawn from the traces stream, starting at the particle.
        wait_until(lambda: viewer.counters.traces, DEADLINE, "a plan drawn")
        first = np.asarray(view._best._handle.points)[0, 0]
        assert np.linalg.norm(first[:2] - agent.get_state().qpos[:2]) < 0.05
        agent.stop_planning()


def test_view_command_exits_2_for_a_server_that_is_not_there():
    out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "view", "--server",
                          f"127.0.0.1:{free_loopback_port()}", "--port", "0"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.startswith("recede: no recede server answered at")


def test_view_command_serves_the_page_on_loopback_until_sigterm(server):
    import urllib.request

    with Agent("cartpole", server_address=server.address):
        proc = subprocess.Popen([sys.executable, "-m", "recede.server.tools.cli", "view",
                                 "--server", server.address, "--port", "0"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = proc.stdout.readline()
            assert line.startswith("recede view: http://127.0.0.1:"), line
            url = line.split("recede view: ", 1)[1].strip()
            with urllib.request.urlopen(url, timeout=DEADLINE) as reply:
                assert reply.status == 200 and b"<html" in reply.read().lower()
            proc.terminate()  # SIGTERM: its normal way to stop
            assert proc.wait(timeout=DEADLINE) == 0, proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_demo_view_runs_the_demo_on_a_page():
    out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "demo", "particle",
                          "--view", "0", "--duration", "1"],
                         capture_output=True, text=True, timeout=120)
    assert "recede demo: watch it at http://127.0.0.1:" in out.stderr, out.stderr
    assert "background planning" in out.stderr  # it ran on its own server, in real time
    assert out.returncode in (0, 1), out.stderr  # 1: particle's criterion may fail in 1 s


# -- in a real browser ----------------------------------------------------------------------------

browser_only = pytest.mark.skipif(CHROMIUM is None,
                                  reason="no chromium on this machine (apt-get install chromium)")

# WebGL without a GPU: SwiftShader, Chromium's software renderer.
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist", "--no-sandbox"]


@pytest.fixture(scope="module")
def live(server):
    """A planning cartpole agent, a viewer showing it, and a headless Chromium on the page."""
    from playwright import sync_api  # the test extra has it; the browser is the system's
    agent = Agent("cartpole", server_address=server.address)
    viewer = Viewer(server.address, agent_id=agent.agent_id, port=0, fps=30)
    wait_until(lambda: viewer.agent_id == agent.agent_id, DEADLINE, "the agent shown")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(viewer.url)
        page.get_by_text(agent.agent_id).first.wait_for(timeout=DEADLINE * 1e3)
        # The "software WebGL" toast covers a corner of the scene: close it.
        for button in page.locator(".mantine-Notification-closeButton").all():
            button.click()
        try:
            yield SimpleNamespace(agent=agent, viewer=viewer, page=page, server=server)
        finally:
            browser.close()
            viewer.close()
            agent.close()


def _canvas(page) -> np.ndarray:
    """The 3D view's pixels (H, W, 3), left of the control panel."""
    from PIL import Image

    shot = page.locator("canvas").first.screenshot()
    pixels = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"), dtype=float)
    return pixels[:, : int(0.6 * pixels.shape[1])]


@browser_only
def test_the_page_connects_and_shows_the_agent(live):
    wait_until(lambda: live.viewer.page.clients() >= 1, DEADLINE, "the browser connected")
    live.page.get_by_text(live.agent.agent_id).first.wait_for(timeout=DEADLINE * 1e3)


@browser_only
def test_the_control_panel_sits_beside_the_3d_view_not_over_it(live):
    # A person saw a followed robot half behind a floating panel: the panel is docked, so the
    # canvas (whose centre the camera follows) ends where the panel begins.
    canvas = live.page.locator("canvas").first.bounding_box()
    label = live.page.get_by_text("plan in background", exact=True).first.bounding_box()
    assert canvas["x"] + canvas["width"] <= label["x"] + 1.0, (canvas, label)
    assert canvas["width"] > 0.5 * 1280  # the view keeps most of the window


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """Share of pixels that differ visibly between two pictures."""
    return float(np.mean(np.abs(a - b).max(axis=2) > 30))


def _settled(page) -> np.ndarray:
    """The canvas once two pictures in a row agree (what it was sent is painted)."""
    pictures = [_canvas(page)]

    def same() -> bool:
        pictures.append(_canvas(page))
        return _changed(pictures[-2], pictures[-1]) == 0.0

    wait_until(same, DEADLINE, "the canvas to settle", interval=0.2)
    return pictures[-1]


@browser_only
def test_the_canvas_is_drawn_and_follows_the_agent(live):
    live.agent.set_state(qpos=[-1.0, 0.0], qvel=[0.0, 0.0])
    wait_until(lambda: abs(live.viewer._view._bodies[1].position[0] + 1.0) < 1e-9, DEADLINE,
               "the cart at -1 m")
    before = _settled(live.page)
    assert before.std() > 5.0, "the canvas is blank"
    live.agent.set_state(qpos=[1.0, 1.5], qvel=[0.0, 0.0])
    # The share of pixels that changed (a moving cart: about 1 %; nothing drawn: 0).
    wait_until(lambda: _changed(before, _canvas(live.page)) > 1e-3, DEADLINE,
               "the picture to change as the agent moved", interval=0.2)


def _row(page, label: str):
    """The control panel's row holding the input labelled ``label``."""
    # viser lays a control out as row > label column > text > <label for=input>.
    exact = re.compile(f"^{re.escape(label)}$")
    return page.locator("label").filter(has_text=exact).locator("xpath=../../..").first


@browser_only
def test_a_weight_slider_sets_the_agents_weight(live):
    upper = next(t.weight_upper for t in live.agent.description.cost_terms
                 if t.name == "Centered")
    slider = _row(live.page, "Centered").get_by_role("slider").first
    slider.focus()
    slider.press("End")  # the slider's maximum: the term's upper weight bound
    wait_until(lambda: live.agent.get_cost_weights()["Centered"] == upper, DEADLINE,
               "the weight read back over gRPC")


@browser_only
def test_the_planner_dropdown_switches_the_planner(live):
    row = _row(live.page, "planner")
    row.locator("input").first.click()
    live.page.get_by_role("option", name="ilqg", exact=True).click()
    wait_until(lambda: live.agent.get_planner_settings()["planner"] == "ilqg", DEADLINE,
               "the planner read back over gRPC")


@browser_only
def test_the_settings_panel_sets_a_planner_setting_and_follows_the_planner(live):
    # The panel is built from ListPlanners' declarations: sampling_representation's choices
    # make a dropdown; picking one sets it over gRPC (the other settings kept).
    # The planner as this test needs it (the dropdown test before it switched to iLQG); the
    # panel follows a switch made elsewhere.
    live.agent.set_planner("sampling")
    title = live.page.get_by_text("Planner settings: sampling", exact=True)
    title.wait_for(timeout=DEADLINE * 1e3)
    title.click()  # expand it
    row = _row(live.page, "sampling_representation")

    def pick() -> bool:
        # The panel redraws as plots update, which can close an open dropdown: open and pick
        # again until the click lands.
        try:
            row.scroll_into_view_if_needed(timeout=2000)  # the last folder, below the plots
            row.locator("input").first.click(timeout=2000)  # redrawn meanwhile: try again
            live.page.get_by_role("option", name="linear", exact=True).click(timeout=2000)
        except Exception:  # playwright's TimeoutError: closed or redrawn before the click
            live.page.keyboard.press("Escape")
            return False
        return True

    wait_until(pick, DEADLINE, "the option picked", interval=0.2)
    wait_until(lambda: live.agent.get_planner_settings()["settings"][
        "sampling_representation"] == (1.0,), DEADLINE, "the setting read back over gRPC")
    assert live.agent.get_planner_settings()["planner"] == "sampling"
    # Another client switches the planner: the panel follows with the new planner's settings.
    live.agent.set_planner("gradient")
    live.page.get_by_text("Planner settings: gradient", exact=True).wait_for(
        timeout=DEADLINE * 1e3)


@browser_only
def test_a_second_agent_appears_in_the_selector(live):
    with Agent("particle", server_address=live.server.address) as second:
        row = _row(live.page, "agent")
        def offered() -> bool:
            row.locator("input").first.click()
            found = live.page.get_by_role("option", name=second.agent_id).count() > 0
            live.page.keyboard.press("Escape")
            return found

        wait_until(offered, DEADLINE, "the second agent in the selector", interval=0.5)
