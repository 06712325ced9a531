"""One owner for task state: the server's transition moves goals and resets, every plant adopts.

A remote plant (``RemotePlant`` over gRPC, per control step, in the background, in real time;
``ZenohPlant`` waiting or in real time; both in :mod:`recede.server.tools.plants`) owns
its physics and sends only that; the server owns the task state (mocap, userdata) and its
transition's changes, goals and resets, must reach the plant and never be undone by it.

For every built-in task with a transition, a recipe puts the plant's physics where the transition
fires (at the goal, or dropped); the plant then steps in each mode until the change arrives. A
test-only task whose transition counts every state it sees shows that answers are adopted in
order, and ``Answers`` is checked on its own for stale answers.

The server runs in this process (gRPC and Zenoh on loopback only), so the test-only task is
registered once for both ends. Every wait is bounded by a deadline, never a bare sleep.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from conftest import point_xml

from recede.client import RemoteAgent
from recede.protocol.state import State
from recede.protocol.zenoh_config import free_loopback_port, loopback_config
from recede.server import task_definitions
from recede.server.engine import registry
from recede.server.engine.task import Task
from recede.server.tools.demo import run_closed_loop
from recede.server.tools.plants.grpc_plant import TASK_FIELDS, Answers, RemotePlant
from recede.server.tools.plants.zenoh_plant import ZenohPlant
from recede.server.tools.serve import create_server

# Deadline for a change to reach the plant (s of wall time): a hang guard on a loaded 2-core
# machine. Waiting plants get it in one step; real-time ones a few physics steps later.
ARRIVAL_S = 20.0
# Control steps run after the change arrived, during which it must not be undone.
AFTER_STEPS = 8

MODES = {
    "grpc": dict(zenoh=False, background=False, realtime=False),
    "grpc-background": dict(zenoh=False, background=True, realtime=False),
    "grpc-realtime": dict(zenoh=False, background=True, realtime=True),
    "zenoh": dict(zenoh=True, realtime=False),
    "zenoh-realtime": dict(zenoh=True, realtime=True),
}


def _transition_tasks() -> list[str]:
    """Built-in tasks whose class overrides ``Task.transition`` (found, not listed)."""
    names = []
    for name, definition in task_definitions().items():
        if definition.source == "built-in" and (
                type(definition.load()).transition is not Task.transition):
            names.append(name)
    return sorted(names)


# -- where each transition fires: the plant's physics moved there (the plant owns physics) --------


def _qpos_adr(model, joint: str) -> int:
    return int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def _sensor(model, data, name: str) -> np.ndarray:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
    return data.sensordata[model.sensor_adr[i]:model.sensor_adr[i] + model.sensor_dim[i]]


def _mocap(model, data, body: str) -> np.ndarray:
    return data.mocap_pos[model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY,
                                                                 body)]]


def _xpos(model, data, body: str) -> np.ndarray:
    return data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)]


def _shift(model, data, point, goal, dofs: list[int]) -> None:
    """Translates the plant's root (qpos at ``dofs``) so ``point()`` lands on ``goal``, at rest."""
    mujoco.mj_forward(model, data)
    data.qpos[dofs] += (np.asarray(goal) - point())[:len(dofs)]
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(point()[:len(dofs)], np.asarray(goal)[:len(dofs)], atol=1e-9)


def _particle(m, d):
    x, y = _qpos_adr(m, "root_x"), _qpos_adr(m, "root_y")
    _shift(m, d, lambda: _sensor(m, d, "position").copy(), _mocap(m, d, "goal").copy(), [x, y])


def _swimmer(m, d):
    x, y = _qpos_adr(m, "root_x"), _qpos_adr(m, "root_y")
    _shift(m, d, lambda: _sensor(m, d, "nose").copy(), _mocap(m, d, "target").copy(), [x, y])


def _quadrotor(m, d):
    root = _qpos_adr(m, "root")
    _shift(m, d, lambda: _xpos(m, d, "quadrotor").copy(), _mocap(m, d, "goal").copy(),
           [root, root + 1, root + 2])


def _quadruped(m, d):
    root = _qpos_adr(m, "root")
    _shift(m, d, lambda: _xpos(m, d, "trunk").copy(), _mocap(m, d, "goal").copy(),
           [root, root + 1])


def _hand_goal(m, d):
    cube = _qpos_adr(m, "cube")
    goal = m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "goal")]
    d.qpos[cube + 3:cube + 7] = d.mocap_quat[goal]
    d.qvel[:] = 0.0


def _hand_drop(m, d):
    d.qpos[_qpos_adr(m, "cube") + 2] = 0.02  # below the drop height: the transition resets it
    d.qvel[:] = 0.0


def _cube_up(plant) -> bool:
    """The hand's cube is back up (the server's reset reached the plant)."""
    return plant.data.qpos[_qpos_adr(plant.model, "cube") + 2] > plant.task.drop_height


# task -> (recipe name, recipe, extra check once the change arrived)
RECIPES = {
    "particle": [("goal", _particle, None)],
    "swimmer": [("target", _swimmer, None)],
    "quadrotor": [("goal", _quadrotor, None)],
    "quadruped_flat": [("goal", _quadruped, None)],
    "quadruped_hill": [("goal", _quadruped, None)],
    "hand": [("goal", _hand_goal, None), ("drop", _hand_drop, _cube_up)],
}
CASES = [(task, *recipe) for task in _transition_tasks() for recipe in RECIPES.get(
    task, [("missing", None, None)])]


# -- the server and the plants -----------------------------------------------------------------

# A test-only task whose transition runs on every state it sees: userdata[0] counts them and the
# goal moves with the count, so the plant's copy must only ever grow.
TICKER_XML = point_xml().replace('model="point"', 'model="ticker"')
TICKER_MODULE = '''
from recede.server.engine.task import Task


class Ticker(Task):
    """The point mass; its goal moves 1 mm along x at every transition."""

    name = "ticker"
    task_file = "ticker.xml"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._pos, self._goal = self.sensor("pos"), self.mocap("goal")

    def residual(self, rollout, params):
        import numpy as np

        r = np.empty(rollout.shape + (4,))
        r[..., :2] = (rollout.sensor(self._pos)[..., :2]
                      - rollout.mocap_pos[..., self._goal, :2])
        r[..., 2:] = rollout.ctrl
        return r

    def transition(self, model, data, params, rng):
        data.userdata[0] += 1
        data.mocap_pos[self._goal, 0] = 1e-3 * data.userdata[0]
        return params.mode_index
'''


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """An in-process server: gRPC and Zenoh on loopback, with the ticker task registered."""
    folder = tmp_path_factory.mktemp("ticker")
    (folder / "ticker.xml").write_text(TICKER_XML)
    (folder / "ticker_task.py").write_text(TICKER_MODULE)
    assert registry.add_tasks(Path(folder) / "ticker_task.py") == ["ticker"]
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    grpc_server = create_server("127.0.0.1", 0, zenoh_config=loopback_config(listen=[endpoint]),
                                server_id="plant")
    yield SimpleNamespace(address=f"127.0.0.1:{grpc_server.port}", endpoint=endpoint)
    grpc_server.stop(grace=None)
    with registry._user_lock:
        registry._user.pop("ticker", None)


@contextlib.contextmanager
def remote_plant(server, task: str, mode: str, **settings):
    """A plant of ``task`` in ``mode`` under an agent on ``server``; all closed on exit."""
    options = MODES[mode]
    with RemoteAgent(task, server_address=server.address, seed=0, settings=settings) as client:
        local = registry.load_task(task)
        if not options["zenoh"]:
            plant = RemotePlant(client, local, background=options["background"],
                                realtime=options["realtime"])
            try:
                yield plant
            finally:
                plant.close()
            return
        streams = client.open_streams(connect=server.endpoint)
        try:
            plant = ZenohPlant(client, local, streams, realtime=options["realtime"])
            try:
                yield plant
            finally:
                plant.close()
        finally:
            streams.close()


def _substeps(plant) -> int:
    return max(1, round(plant.settings.timestep / plant.model.opt.timestep))


def control_step(plant) -> None:
    """One control step, as :func:`run_closed_loop` runs it."""
    plant.planner_step(1)
    for _ in range(_substeps(plant)):
        plant.step()


def task_state(source) -> tuple:
    """The task state (mocap, userdata) of plant data or a State, as comparable bytes."""
    return tuple(np.asarray(getattr(source, name), dtype=float).tobytes()
                 for name in TASK_FIELDS)


def step_until(plant, predicate, what: str, timeout: float = ARRIVAL_S) -> int:
    """Runs control steps until ``predicate()``; returns how many it took."""
    end = time.monotonic() + timeout
    steps = 0
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {timeout:g} s ({steps} control steps)")
        control_step(plant)
        steps += 1
    return steps


def settle(plant) -> State:
    """Steps until the plant holds the server's task state; returns the server's state."""
    server_state = {}

    def same() -> bool:
        server_state["s"] = plant.client.get_state()
        return task_state(plant.data) == task_state(server_state["s"])

    step_until(plant, same, "the plant holds the server's task state")
    return server_state["s"]


# -- the tests ---------------------------------------------------------------------------------


def test_every_task_with_a_transition_has_a_recipe():
    tasks = _transition_tasks()
    assert {"particle", "hand", "quadrotor"} <= set(tasks)  # the finder finds them
    assert set(RECIPES) == set(tasks), "give each task with a transition a recipe above"


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("task", "recipe", "force", "check"), CASES,
                         ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_the_transition_reaches_the_plant_and_is_not_undone(server, task, recipe, force, check,
                                                            mode):
    if force is None:
        pytest.fail(f"{task} has a transition but no recipe in RECIPES")
    with remote_plant(server, task, mode) as plant:
        control_step(plant)
        before = task_state(plant.data)
        assert before == task_state(plant.client.get_state())  # adopted at the start
        force(plant.model, plant.data)
        step_until(plant, lambda: task_state(plant.data) != before,
                   f"{task} ({mode}): the transition's change reaching the plant")
        if check is not None:
            assert check(plant), f"{task} ({mode}): {recipe} did not reach the plant"
        for _ in range(AFTER_STEPS):  # the plant never sends its copy back
            control_step(plant)
            assert task_state(plant.data) != before, f"{task} ({mode}): undone"
            if check is not None:
                assert check(plant), f"{task} ({mode}): {recipe} undone"
        final = settle(plant)
        assert task_state(final) != before, f"{task} ({mode}): the server's change was undone"
        assert plant.answers.adopted > 0


@pytest.mark.parametrize("mode", MODES)
def test_a_goal_moved_on_the_server_is_adopted_not_undone(server, mode):
    # Someone else (a second client on the same agent) moves the goal: the server owns it, so
    # the plant takes it and never sends its old copy back.
    with remote_plant(server, "particle", mode) as plant:
        control_step(plant)
        other = RemoteAgent(server_address=server.address, agent_id=plant.client.agent_id)
        with other:
            goal = plant.data.mocap_pos[0].copy()
            goal[:2] = [0.2, -0.2]
            moved = other.set_mocap({"goal": (goal.tolist(), None)}).mocap_pos.copy()
        step_until(plant, lambda: np.array_equal(plant.data.mocap_pos, moved),
                   f"particle ({mode}): the moved goal reaching the plant")
        for _ in range(AFTER_STEPS):
            control_step(plant)
            np.testing.assert_array_equal(plant.data.mocap_pos, moved)
        np.testing.assert_array_equal(settle(plant).mocap_pos, moved)


@pytest.mark.parametrize("mode", MODES)
def test_a_transition_on_every_state_is_followed_in_order(server, mode):
    # The ticker's transition counts every state the server sees. The plant's copy of the count
    # only grows (an old answer never rolls it back), follows the server's, and the plant's
    # own explicit goal is what the server then counts from.
    with remote_plant(server, "ticker", mode) as plant:
        counts = [plant.data.userdata[0]]
        for _ in range(20):
            control_step(plant)
            counts.append(plant.data.userdata[0])
            assert plant.data.mocap_pos[0, 0] == pytest.approx(1e-3 * counts[-1])
        assert np.all(np.diff(counts) >= 0), counts
        assert counts[-1] >= 5, counts  # it follows (the server counted one per state)
        # Never ahead of the server (in real time a few answers behind).
        assert plant.client.get_state().userdata[0] >= plant.data.userdata[0]
        # The plant sets the task state itself: the server takes it, counts on from it, and no
        # answer to an earlier state brings the old count back.
        plant.set_state(userdata=[-100.0, 7.0])
        assert -100 < plant.data.userdata[0] < -90 and plant.data.userdata[1] == 7.0
        for _ in range(10):
            control_step(plant)
            assert plant.data.userdata[0] < -80, plant.data.userdata
        assert plant.client.get_state().userdata[1] == 7.0


def test_the_plant_sends_only_its_physics(server):
    # Over gRPC and Zenoh alike the task state is never in what the plant sends.
    sent = []
    with remote_plant(server, "particle", "grpc") as plant:
        original = plant.client.set_state

        def spy(**fields):
            sent.append({k for k, v in fields.items() if v is not None})
            return original(**fields)

        plant.client.set_state = spy
        control_step(plant)
    with remote_plant(server, "particle", "zenoh") as plant:
        publish = plant.streams.publish_state

        def spy_publish(agent, state=None, **fields):
            sent.append({f.name for f, _ in state.ListFields()})
            return publish(agent, state, **fields)

        plant.streams.publish_state = spy_publish
        control_step(plant)
    assert len(sent) >= 2, sent
    for fields in sent:
        assert {"time", "qpos", "qvel"} <= fields and not fields & set(TASK_FIELDS), sent


# -- the answers' order, on their own --------------------------------------------------------------


def _data():
    model = mujoco.MjModel.from_xml_string(point_xml())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return data


def _answer(data, time: float | None = None, **changes) -> State:
    """The state in ``data`` with ``changes``: what a server's transition would answer."""
    fields = {name: np.array(getattr(data, name), dtype=float) for name in (
        "qpos", "qvel", "act", "mocap_pos", "mocap_quat", "userdata")}
    fields.update({k: np.asarray(v, dtype=float) for k, v in changes.items()})
    return State(time=float(data.time if time is None else time), **fields)


def test_answers_adopt_the_task_state_and_only_what_a_reset_changed():
    d = _data()
    answers = Answers()
    d.qpos[:] = [0.05, -0.05]
    answers.sent(d)
    answer = _answer(d, mocap_pos=[[0.3, 0.3, 0.1]], userdata=[1, 0], qpos=[0.0, d.qpos[1]])
    d.time, d.qpos[1] = 0.5, 0.25  # the plant stepped on meanwhile
    assert answers.adopt(answer, d)
    np.testing.assert_array_equal(d.mocap_pos, [[0.3, 0.3, 0.1]])
    np.testing.assert_array_equal(d.userdata, [1, 0])
    assert d.qpos[0] == 0.0 and d.qpos[1] == 0.25 and d.time == 0.5  # the reset entry only
    assert answers.resets == 1


def test_answers_never_roll_the_plant_back():
    d = _data()
    answers = Answers()
    states = []
    for k in range(3):
        d.time = 0.01 * k
        answers.sent(d)
        states.append(_answer(d, userdata=[k + 1, 0]))
    assert answers.adopt(states[1], d) and d.userdata[0] == 2
    assert not answers.adopt(states[0], d)  # older than one adopted: stale
    assert not answers.adopt(states[1], d)  # adopted once only
    assert not answers.adopt(_answer(d, time=9.0), d)  # not an answer to anything this plant sent
    assert d.userdata[0] == 2
    assert answers.adopt(states[2], d) and d.userdata[0] == 3


def test_answers_sent_before_a_reset_do_not_undo_it():
    d = _data()
    answers = Answers()
    d.qpos[0] = 0.5
    answers.sent(d)                     # k = 0: the server resets x to 0
    d.time, d.qpos[0] = 0.01, 0.51
    answers.sent(d)                     # k = 1, sent before the reset reached the plant
    first = _answer(d, time=0.0, qpos=[0.0, d.qpos[1]], userdata=[0, 1])
    stale = _answer(d, qpos=[0.0, d.qpos[1]], userdata=[0, 2])
    d.time, d.qpos[0] = 0.02, 0.52
    assert answers.adopt(first, d) and d.qpos[0] == 0.0 and d.userdata[1] == 1
    d.qpos[0] = 0.05  # the plant moves on from the reset
    assert not answers.adopt(stale, d) and d.qpos[0] == 0.05
    d.time = 0.03
    answers.sent(d)                     # sent after the reset: its answer counts again
    assert answers.adopt(_answer(d, userdata=[0, 2]), d) and d.userdata[1] == 2
    # The plant's own reset: answers to what it sent before are stale.
    d.time = 0.04
    answers.sent(d)
    answers.restart()
    d.userdata[:] = [5, 5]
    assert not answers.adopt(_answer(d, time=0.04, userdata=[0, 3]), d)
    assert list(d.userdata) == [5, 5]


# -- the loop closes in real time over each transport -------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["grpc-realtime", "zenoh-realtime"])
def test_particle_reaches_goals_in_real_time(server, mode):
    # What the measured bug broke (0 goals over Zenoh in real time): goals that advance.
    with remote_plant(server, "particle", mode) as plant:
        result = run_closed_loop(plant, 3.0)
    assert result.success.success, result.success.reason
    remote = result.remote
    assert remote.realtime and remote.background and remote.server_iterations > 0
    assert result.iterations == remote.server_iterations
    if remote.transport == "zenoh":  # one state per physics step, never a wait
        assert (remote.round_trips, remote.states_per_physics_step) == (0, 1)
    else:  # SetState and GetPolicy per control step; actions are evaluated at the plant
        steps = round(result.sim_time / result.control_timestep)
        assert remote.round_trips == steps * 2


@pytest.mark.parametrize("mode", MODES)
def test_every_plant_is_what_the_closed_loop_drives(server, mode):
    # The Plant protocol is the seam run_closed_loop drives: the engine's agent is one, and
    # each remote plant is a ServedPlant (its summary reports what the server ran).
    from recede.server.engine.agent import Agent as LocalAgent
    from recede.server.tools.plants import Plant, ServedPlant

    with LocalAgent("particle", nthread=0) as local:
        assert isinstance(local, Plant) and not isinstance(local, ServedPlant)
    with remote_plant(server, "particle", mode) as plant:
        assert isinstance(plant, ServedPlant)
