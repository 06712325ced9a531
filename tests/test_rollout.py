"""The rollout engine against a plain mj_step loop: exact arrays, alignment, failures."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from conftest import make_task, point_xml
from recede.server.rollout import Execution, RolloutEngine
from recede.server.state import State

# A pendulum with an activation-dynamics actuator (act), framepos/velocimeter sensors, a mocap
# body read by a sensor, and userdata: every kind of state the engine must carry.
PENDULUM_XML = """
<mujoco>
  <option timestep="0.005"/>
  <size nuserdata="3"/>
  <worldbody>
    <body name="goal" mocap="true" pos="0.3 0 1"><geom size="0.01" contype="0" conaffinity="0"/></body>
    <body name="arm" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.03" mass="0.4"/>
      <site name="tip" pos="0 0 -0.5"/>
    </body>
  </worldbody>
  <actuator>
    <general name="m" joint="hinge" dyntype="filter" dynprm="0.05" ctrlrange="-1 1" gainprm="2"/>
  </actuator>
  <sensor>
    <framepos name="tip" objtype="site" objname="tip"/>
    <framepos name="goal" objtype="body" objname="goal"/>
    <velocimeter name="vel" site="tip"/>
    <actuatorfrc name="force" actuator="m"/>
  </sensor>
</mujoco>
"""

_EXACT = 0.0  # batched C rollouts and a Python mj_step loop must agree bit for bit


def _start(model, seed=0):
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(model)
    data.time = 0.25
    data.qpos[:] = rng.normal(size=model.nq) * 0.5
    data.qvel[:] = rng.normal(size=model.nv)
    data.act[:] = rng.normal(size=model.na) * 0.1
    data.mocap_pos[:] = [[0.1, 0.2, 0.9]]
    data.mocap_quat[:] = [[0.5, 0.5, 0.5, 0.5]]
    data.userdata[:] = [1.0, 2.0, 3.0]
    return State.from_data(data)


def _mj_step_loop(model, start, actions):
    """The oracle: knots x_t, and sensors at (x_t, u_t), by a plain Python loop."""
    data = mujoco.MjData(model)
    start.to_data(data)
    B, T, _ = actions.shape
    qpos, qvel, act = np.zeros((B, T, model.nq)), np.zeros((B, T, model.nv)), np.zeros((B, T, model.na))
    times, sensors = np.zeros((B, T)), np.zeros((B, T, model.nsensordata))
    for b in range(B):
        mujoco.mj_resetData(model, data)
        start.to_data(data)
        for t in range(T):
            qpos[b, t], qvel[b, t], act[b, t], times[b, t] = data.qpos, data.qvel, data.act, data.time
            data.ctrl[:] = actions[b, t]
            mujoco.mj_step(model, data)
            sensors[b, t] = data.sensordata  # computed at (x_t, u_t) inside this step
    return times, qpos, qvel, act, sensors


@pytest.mark.parametrize("nthread", [0, 2, None])
def test_matches_mj_step_loop_bit_for_bit(nthread):
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    start = _start(model)
    actions = np.random.default_rng(1).uniform(-1, 1, size=(5, 30, model.nu))
    engine = RolloutEngine(model, nthread=nthread)
    rollout, failed = engine.rollout(start, actions)
    times, qpos, qvel, act, sensors = _mj_step_loop(model, start, actions)
    assert not failed.any()
    np.testing.assert_array_equal(rollout.time, times)
    np.testing.assert_array_equal(rollout.qpos, qpos)
    np.testing.assert_array_equal(rollout.qvel, qvel)
    np.testing.assert_array_equal(rollout.act, act)
    np.testing.assert_array_equal(rollout.sensordata, sensors)
    np.testing.assert_array_equal(rollout.ctrl, actions)
    # Mocap and userdata reach the physics (the goal sensor reads the start's mocap pose).
    np.testing.assert_array_equal(rollout.sensor("goal")[0, 0], start.mocap_pos[0])
    np.testing.assert_array_equal(rollout.mocap_quat[3, 7, 0], start.mocap_quat[0])
    np.testing.assert_array_equal(rollout.userdata[2, 4], [1, 2, 3])
    engine.close()


def test_knot_zero_is_the_start_state():
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    start = _start(model, seed=3)
    rollout, _ = RolloutEngine(model, nthread=0).rollout(start, np.zeros((2, 4, 1)))
    np.testing.assert_array_equal(rollout.qpos[:, 0], np.tile(start.qpos, (2, 1)))
    np.testing.assert_array_equal(rollout.time[0], 0.25 + np.arange(4) * 0.005)


def test_same_results_across_calls_and_thread_counts():
    task = make_task(point_xml())
    engine0, engine2 = RolloutEngine(task.model, nthread=0), RolloutEngine(task.model, nthread=2)
    start = State.from_data(mujoco.MjData(task.model))
    actions = np.random.default_rng(2).uniform(-1, 1, size=(16, 20, 2))
    r0, _ = engine0.rollout(start, actions)
    first = r0.qpos.copy()
    r2, _ = engine2.rollout(start, actions)
    np.testing.assert_array_equal(r2.qpos, first)
    r0b, _ = engine0.rollout(start, actions)
    np.testing.assert_array_equal(r0b.qpos, first)


def test_execution_is_chosen_by_timing_and_remembered():
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    engine = RolloutEngine(model)
    start = _start(model)
    engine.rollout(start, np.zeros((8, 10, 1)))
    assert set(engine.executions) == {(8, 10)}
    assert engine.executions[(8, 10)].strategy in ("single", "split", "pool")
    assert RolloutEngine(model, nthread=0)._choose(8, 10, None, None, None) == Execution(
        "single", 1)


@pytest.mark.parametrize("strategy", ["single", "split", "pool"])
def test_every_execution_gives_identical_results(strategy):
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    start = _start(model)
    actions = np.random.default_rng(4).uniform(-1, 1, size=(7, 12, model.nu))
    reference, _ = RolloutEngine(model, nthread=0).rollout(start, actions)
    engine = RolloutEngine(model, nthread=2)
    engine._executions[(7, 12)] = Execution(strategy, 2)
    got, _ = engine.rollout(start, actions)
    np.testing.assert_array_equal(got.qpos, reference.qpos)
    np.testing.assert_array_equal(got.sensordata, reference.sensordata)
    engine.close()


def test_diverging_rollouts_are_marked_failed_without_raising():
    # A stiff spring with a huge timestep blows up under large actions.
    xml = """
    <mujoco><option timestep="0.5"/>
      <worldbody><body><joint name="j" type="slide" axis="1 0 0" stiffness="1e6"/>
        <geom size="0.1" mass="1e-3"/></body></worldbody>
      <actuator><motor joint="j" gear="1e9" ctrlrange="-1 1"/></actuator>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    start = State.from_data(data)
    actions = np.zeros((3, 50, 1))
    actions[1] = 1.0
    rollout, failed = RolloutEngine(model, nthread=0).rollout(start, actions)
    np.testing.assert_array_equal(failed, [False, True, False])


def test_closed_loop_matches_mj_step_with_feedback():
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    start = _start(model)
    gains = np.array([[0.5], [-0.3], [1.0]])

    def law(k, qpos, qvel, g):
        return np.clip(-g * qpos[:, :1] - 0.1 * qvel[:, :1] + 0.01 * k, -1, 1)

    def controller(k, qpos, qvel, act):
        return law(k, qpos, qvel, gains)

    rollout, failed = RolloutEngine(model).closed_loop(start, 3, 12, controller)
    assert not failed.any()
    data = mujoco.MjData(model)
    for b in range(3):
        mujoco.mj_resetData(model, data)
        start.to_data(data)
        for k in range(12):
            np.testing.assert_array_equal(rollout.qpos[b, k], data.qpos)
            np.testing.assert_array_equal(rollout.time[b, k], data.time)
            u = law(k, data.qpos[None], data.qvel[None], gains[b])[0] if k < 11 \
                else rollout.ctrl[b, 10]
            data.ctrl[:] = u
            np.testing.assert_array_equal(rollout.ctrl[b, k], u)
            mujoco.mj_step(model, data)
            np.testing.assert_array_equal(rollout.sensordata[b, k], data.sensordata)


def test_reserving_cpus_limits_threads_and_keeps_results():
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    start = _start(model)
    actions = np.random.default_rng(6).uniform(-1, 1, size=(6, 10, model.nu))
    engine = RolloutEngine(model)
    before, _ = engine.rollout(start, actions)
    first = before.qpos.copy()
    engine.reserve_cpus(1)
    after, _ = engine.rollout(start, actions)
    np.testing.assert_array_equal(after.qpos, first)
    from recede.server.rollout import available_cpus

    assert engine.executions[(6, 10)].threads <= max(1, available_cpus() - 1)
    engine.reserve_cpus(0)
    assert engine.executions == {}  # re-chosen at the next batch
