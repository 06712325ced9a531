"""The rollout engine against a plain mj_step loop: exact arrays, alignment, failures."""

from __future__ import annotations

import os
import threading
from collections import Counter
from typing import Self

import mujoco
import numpy as np
import pytest
from conftest import make_task, point_xml

from recede.server.engine import rollout as rollout_module
from recede.server.engine.rollout import Execution, RolloutEngine, available_cpus
from recede.server.engine.state import State

# A pendulum with an activation-dynamics actuator (act), framepos/velocimeter sensors, a mocap
# body read by a sensor, and userdata: every kind of state the engine must carry.
PENDULUM_XML = """
<mujoco>
  <option timestep="0.005"/>
  <size nuserdata="3"/>
  <worldbody>
    <body name="goal" mocap="true" pos="0.3 0 1">
      <geom size="0.01" contype="0" conaffinity="0"/>
    </body>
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
    <framequat name="goalquat" objtype="body" objname="goal"/>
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
    qpos, qvel, act = (
        np.zeros((B, T, model.nq)), np.zeros((B, T, model.nv)), np.zeros((B, T, model.na)))
    times, sensors = np.zeros((B, T)), np.zeros((B, T, model.nsensordata))
    for b in range(B):
        mujoco.mj_resetData(model, data)
        start.to_data(data)
        for t in range(T):
            qpos[b, t], qvel[b, t], act[b, t], times[b, t] = (
                data.qpos, data.qvel, data.act, data.time)
            data.ctrl[:] = actions[b, t]
            mujoco.mj_step(model, data)
            sensors[b, t] = data.sensordata  # computed at (x_t, u_t) inside this step
    return times, qpos, qvel, act, sensors


# A slider that a huge actuator gain blows up within one step (qacc far beyond MuJoCo's limit):
# a rollout diverges exactly at the step whose control is non-zero, and MuJoCo resets it there.
STIFF_XML = """
<mujoco><option timestep="0.01">{flags}</option>
  <worldbody><body><joint name="j" type="slide" axis="1 0 0" stiffness="1e6"/>
    <geom size="0.1" mass="1e-3"/></body></worldbody>
  <actuator><motor joint="j" gear="{gear}" ctrlrange="-1 1"/></actuator>
</mujoco>"""

# A box pressed into the floor, solved by two CG iterations: the contact solution depends on the
# solver's warmstart, so a stale or wrong one shows up in the trajectory.
CONTACT_XML = """
<mujoco><option timestep="0.01" solver="CG" iterations="2" tolerance="0"/>
  <worldbody><geom type="plane" size="1 1 0.1"/>
    <body pos="0 0 0.095"><joint name="x" type="slide" axis="1 0 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <geom name="box" type="box" size="0.1 0.1 0.1" mass="1"/>
    </body></worldbody>
  <actuator><motor joint="x" ctrlrange="-1 1"/></actuator>
  <sensor><framepos name="box" objtype="geom" objname="box"/></sensor>
</mujoco>"""

# An actuator acting on delayed controls: its history buffer is part of the full-physics state
# (with non-zero defaults) but not of a State, so rollouts must start it from the reset values.
DELAY_XML = """
<mujoco><option timestep="0.01"/>
  <worldbody><body><joint name="j" type="slide" axis="1 0 0" damping="0.2"/>
    <geom size="0.1" mass="1"/></body></worldbody>
  <actuator><motor name="m" joint="j" delay="0.02" nsample="3" ctrlrange="-1 1"/></actuator>
  <sensor><actuatorfrc name="force" actuator="m"/></sensor>
</mujoco>"""

# Seconds a thread waits for a second one to start stepping: far above any thread start-up, so it
# is only reached when an execution that should share a batch runs it on one thread.
_RENDEZVOUS_TIMEOUT = 5.0


class _StepProbe:
    """Records, through MuJoCo's control callback, which thread runs each physics step.

    The callback fires once per step of an Euler model, on the thread that runs the step: the
    caller, one of the engine's Python workers or one of MuJoCo's pool threads. Results are
    bit-identical whichever runs, so this is the only way to see the execution actually used.
    With ``rendezvous``, the first step on each of the first two threads waits until the other
    has started too: an execution meant to share the batch is then seen sharing it, however the
    threads happen to be scheduled.
    """

    def __init__(self, rendezvous: bool = False):
        self.steps: list[tuple[int, str, int, np.ndarray]] = []  # thread, name, MjData, userdata
        self._lock = threading.Lock()
        self._seen: set[int] = set()
        self._barrier = threading.Barrier(2, timeout=_RENDEZVOUS_TIMEOUT) if rendezvous else None

    def __call__(self, model, data):
        ident = threading.get_ident()
        with self._lock:
            self.steps.append(
                (ident, threading.current_thread().name, data._address, data.userdata.copy()))
            first = ident not in self._seen
            self._seen.add(ident)
            wait = first and len(self._seen) <= 2 and self._barrier is not None
        if wait:
            try:
                self._barrier.wait()
            except threading.BrokenBarrierError:
                pass  # nobody else stepped: the test's assertions on the threads report it

    def __enter__(self) -> Self:
        mujoco.set_mjcb_control(self)
        return self

    def __exit__(self, *exc) -> None:
        mujoco.set_mjcb_control(None)

    @property
    def threads(self) -> set[int]:
        return {ident for ident, *_ in self.steps}

    def names(self, other_than: int) -> set[str]:
        return {name for ident, name, *_ in self.steps if ident != other_than}

    def threads_per_data(self) -> dict[int, set[int]]:
        users: dict[int, set[int]] = {}
        for ident, _, address, _ in self.steps:
            users.setdefault(address, set()).add(ident)
        return users


class _FakeClock:
    """Stands in for the rollout module's ``time``: calibration then reads chosen durations."""

    def __init__(self):
        self.now = 100.0

    def perf_counter(self) -> float:
        return self.now


def _time_runs(monkeypatch, engine, durations):
    """Makes the i-th run of each strategy take ``durations[strategy][i % len]`` fake seconds.

    The runs still compute, so results stay checkable; only the calibration's clock is faked,
    which makes the choice deterministic.
    """
    clock = _FakeClock()
    monkeypatch.setattr(rollout_module, "_time", clock)
    real_run = engine.run
    runs = Counter()

    def run(execution, x0, control, out):
        real_run(execution, x0, control, out)
        took = durations[execution.strategy]
        clock.now += took[runs[execution.strategy] % len(took)]
        runs[execution.strategy] += 1

    monkeypatch.setattr(engine, "run", run)
    return runs


def _assert_matches_oracle(model, start, actions, rollout):
    times, qpos, qvel, act, sensors = _mj_step_loop(model, start, actions)
    np.testing.assert_array_equal(rollout.time, times)
    np.testing.assert_array_equal(rollout.qpos, qpos)
    np.testing.assert_array_equal(rollout.qvel, qvel)
    np.testing.assert_array_equal(rollout.act, act)
    np.testing.assert_array_equal(rollout.sensordata, sensors)
    np.testing.assert_array_equal(rollout.ctrl, actions)


def _pendulum():
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    return model, _start(model)


def test_available_cpus_falls_back_to_the_cpu_count(monkeypatch):
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)  # as on macOS or Windows
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    assert available_cpus() == 3
    monkeypatch.setattr(os, "cpu_count", lambda: None)  # undeterminable
    assert available_cpus() == 1


@pytest.mark.parametrize("nthread", [0, 2, None])
def test_matches_mj_step_loop_bit_for_bit(nthread):
    model = mujoco.MjModel.from_xml_string(PENDULUM_XML)
    start = _start(model)
    actions = np.random.default_rng(1).uniform(-1, 1, size=(5, 30, model.nu))
    engine = RolloutEngine(model, nthread=nthread)
    rollout, failed = engine.rollout(start, actions)
    assert not failed.any()
    _assert_matches_oracle(model, start, actions, rollout)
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
def test_every_execution_gives_identical_results_on_its_own_threads(strategy):
    model, start = _pendulum()
    actions = np.random.default_rng(4).uniform(-1, 1, size=(6, 5, model.nu))
    engine = RolloutEngine(model, nthread=2)
    engine._executions[(6, 5)] = Execution(strategy, 2)
    caller = threading.get_ident()
    with _StepProbe(rendezvous=strategy != "single") as probe:
        got, failed = engine.rollout(start, actions)
    engine.close()
    assert not failed.any()
    _assert_matches_oracle(model, start, actions, got)
    assert len(probe.steps) == 6 * 5  # every rollout runs once, none twice
    for *_, userdata in probe.steps:  # userdata reaches the physics (user callbacks read it)
        np.testing.assert_array_equal(userdata, start.userdata)
    # No MjData is shared between threads: concurrent steps on one would corrupt each other.
    assert all(len(users) == 1 for users in probe.threads_per_data().values())
    if strategy == "single":
        assert probe.threads == {caller}
    elif strategy == "split":  # the caller and one of the engine's named workers
        assert len(probe.threads) == 2 and caller in probe.threads
        assert all(name.startswith("recede-rollout") for name in probe.names(other_than=caller))
    else:  # MuJoCo's own two pool threads, the caller only waiting
        assert len(probe.threads) == 2 and caller not in probe.threads
        assert not any(name.startswith("recede-rollout") for name in probe.names(other_than=caller))


@pytest.mark.parametrize("execution, nbatch", [
    (Execution("pool", 2), 1), (Execution("split", 2), 1), (Execution("single", 2), 6)])
def test_single_and_batches_of_one_run_on_the_calling_thread(execution, nbatch):
    # With one rollout there is nothing to share; "single" means the caller whatever the count.
    model, start = _pendulum()
    actions = np.random.default_rng(5).uniform(-1, 1, size=(nbatch, 4, model.nu))
    engine = RolloutEngine(model, nthread=2)
    engine._executions[(nbatch, 4)] = execution
    with _StepProbe() as probe:
        got, _ = engine.rollout(start, actions)
    assert engine._workers is None and not engine._pools  # no threads left idling until close
    engine.close()
    _assert_matches_oracle(model, start, actions, got)
    assert probe.threads == {threading.get_ident()}


def test_one_cpu_machine_uses_the_calling_thread_unless_told_otherwise(monkeypatch):
    monkeypatch.setattr(rollout_module, "available_cpus", lambda: 1)
    model, start = _pendulum()
    actions = np.random.default_rng(7).uniform(-1, 1, size=(4, 6, model.nu))
    engine = RolloutEngine(model)
    got, _ = engine.rollout(start, actions)
    _assert_matches_oracle(model, start, actions, got)
    assert engine.executions == {(4, 6): Execution("single", 1)}
    # An explicit thread count beyond the CPUs is honoured, by either execution.
    engine = RolloutEngine(model, nthread=3)
    got, _ = engine.rollout(start, actions)
    assert engine.executions[(4, 6)] in (Execution("split", 3), Execution("pool", 3))
    for strategy in ("split", "pool"):
        engine._executions[(4, 6)] = Execution(strategy, 3)
        got, _ = engine.rollout(start, actions)
        _assert_matches_oracle(model, start, actions, got)
    engine.close()


# Fake calibration durations (s) per strategy, cycling over the timed runs.
_SPLIT_WINS = {"single": [1.0], "split": [0.5], "pool": [0.46]}  # pool faster, not by 10 %
_POOL_WINS = {"single": [1.0], "split": [0.5], "pool": [0.4]}  # pool faster by more than 10 %
_SINGLE_WINS = {"single": [0.3], "split": [0.5], "pool": [0.4]}
_SPLIT_BEST_ONCE = {"single": [1.0], "split": [0.9, 0.3, 0.9, 0.9, 0.9], "pool": [0.4]}


@pytest.mark.parametrize("nthread, nbatch, durations, expected", [
    (None, 4, _SPLIT_WINS, Execution("split", 2)),
    (None, 4, _POOL_WINS, Execution("pool", 2)),
    (None, 4, _SINGLE_WINS, Execution("single", 1)),
    (None, 4, _SPLIT_BEST_ONCE, Execution("split", 2)),  # the best repeat counts, not the last
    (None, 1, _POOL_WINS, Execution("single", 1)),  # one rollout: nothing to time
    # A fixed thread count is used even where one thread would be faster, from two rollouts on.
    (2, 4, _SINGLE_WINS, Execution("pool", 2)),
    (2, 2, _SINGLE_WINS, Execution("pool", 2)),
    (2, 2, {"single": [0.1], "split": [0.4], "pool": [0.4]}, Execution("split", 2)),
    (2, 1, _SINGLE_WINS, Execution("single", 1)),
    (1, 4, _POOL_WINS, Execution("single", 1)),
])
def test_calibration_keeps_the_fastest_execution(monkeypatch, nthread, nbatch, durations, expected):
    monkeypatch.setattr(rollout_module, "available_cpus", lambda: 2)
    model, start = _pendulum()
    actions = np.random.default_rng(8).uniform(-1, 1, size=(nbatch, 5, model.nu))
    engine = RolloutEngine(model, nthread=nthread)
    _time_runs(monkeypatch, engine, durations)
    got, _ = engine.rollout(start, actions)
    engine.close()
    assert engine.executions == {(nbatch, 5): expected}
    _assert_matches_oracle(model, start, actions, got)


def test_engine_runs_again_after_close():
    model, start = _pendulum()
    actions = np.random.default_rng(9).uniform(-1, 1, size=(4, 5, model.nu))
    engine = RolloutEngine(model, nthread=2)
    for strategy in ("split", "pool", "split"):
        engine._executions[(4, 5)] = Execution(strategy, 2)
        got, _ = engine.rollout(start, actions)
        _assert_matches_oracle(model, start, actions, got)
        engine.close()  # the next batch starts the threads again
    engine.close()  # closing twice is harmless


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
    _, failed = RolloutEngine(model, nthread=0).rollout(start, actions)
    np.testing.assert_array_equal(failed, [False, True, False])


def test_divergence_in_the_last_step_is_one_step_short_and_marked_failed():
    # From time 0, MuJoCo resets the rollout that blows up in its last step and steps it once:
    # its clock ends at dt instead of 2 dt, one step short, the smallest shortfall there is.
    model = mujoco.MjModel.from_xml_string(STIFF_XML.format(flags="", gear="1e12"))
    start = State.from_data(mujoco.MjData(model))
    actions = np.zeros((3, 2, 1))
    actions[1, 1] = 1.0
    _, failed = RolloutEngine(model, nthread=0).rollout(start, actions)
    np.testing.assert_array_equal(failed, [False, True, False])


def test_history_state_starts_from_its_reset_values():
    model = mujoco.MjModel.from_xml_string(DELAY_XML)
    data = mujoco.MjData(model)
    data.qvel[:] = 0.3
    start = State.from_data(data)
    actions = np.random.default_rng(10).uniform(-1, 1, size=(2, 8, model.nu))
    got, failed = RolloutEngine(model, nthread=0).rollout(start, actions)
    assert not failed.any()
    _assert_matches_oracle(model, start, actions, got)


def _closed_loop_oracle(model, start, T, law):
    """Knots, controls and sensors of one copy under ``law(k, qpos, qvel)`` by mj_step."""
    data = mujoco.MjData(model)
    start.to_data(data)
    qpos, ctrl, sensors = [], [], []
    for k in range(T):
        qpos.append(data.qpos.copy())
        u = law(k, data.qpos, data.qvel) if k < T - 1 or k == 0 else ctrl[-1]
        ctrl.append(np.array(u, dtype=float))
        data.ctrl[:] = u
        mujoco.mj_step(model, data)
        sensors.append(data.sensordata.copy())
    return np.array(qpos), np.array(ctrl), np.array(sensors), data.time


def test_closed_loop_matches_mj_step_with_feedback():
    model, start = _pendulum()
    gains = np.array([[0.5], [-0.3], [1.0]])

    def law(k, qpos, qvel, g):
        return np.clip(-g * qpos[:, :1] - 0.1 * qvel[:, :1] + 0.01 * k, -1, 1)

    engine = RolloutEngine(model)
    # Batches of different sizes on one engine each get their own batch of copies.
    for nbatch in (3, 2, 3):
        g = gains[:nbatch]
        rollout, failed = engine.closed_loop(
            start, nbatch, 12, lambda k, qpos, qvel, act, g=g: law(k, qpos, qvel, g))
        assert not failed.any()
        assert rollout.shape == (nbatch, 12)
        data = mujoco.MjData(model)
        for b in range(nbatch):
            mujoco.mj_resetData(model, data)
            start.to_data(data)
            for k in range(12):
                np.testing.assert_array_equal(rollout.qpos[b, k], data.qpos)
                np.testing.assert_array_equal(rollout.time[b, k], data.time)
                u = law(k, data.qpos[None], data.qvel[None], g[b])[0] if k < 11 \
                    else rollout.ctrl[b, 10]
                data.ctrl[:] = u
                np.testing.assert_array_equal(rollout.ctrl[b, k], u)
                mujoco.mj_step(model, data)
                np.testing.assert_array_equal(rollout.sensordata[b, k], data.sensordata)
        np.testing.assert_array_equal(rollout.sensor("goal")[:, 0],
                                      np.tile(start.mocap_pos, (nbatch, 1)))
        # User data cannot reach physics in a batch (it rejects Python callbacks): read it back.
        _, fields = engine._batches[(nbatch,)]
        np.testing.assert_array_equal(fields["userdata"], np.tile(start.userdata, (nbatch, 1)))


def test_closed_loop_single_knot_asks_the_controller_once_at_the_start():
    model, start = _pendulum()
    calls = []

    def controller(k, qpos, qvel, act):
        calls.append((k, qpos.copy(), qvel.copy(), act.copy()))
        return np.array([[0.4], [-0.7]])

    rollout, failed = RolloutEngine(model).closed_loop(start, 2, 1, controller)
    assert not failed.any()
    assert len(calls) == 1
    k, qpos, qvel, act = calls[0]
    assert k == 0
    np.testing.assert_array_equal(qpos, np.tile(start.qpos, (2, 1)))
    np.testing.assert_array_equal(qvel, np.tile(start.qvel, (2, 1)))
    np.testing.assert_array_equal(act, np.tile(start.act, (2, 1)))
    np.testing.assert_array_equal(rollout.ctrl[:, 0], [[0.4], [-0.7]])
    for b, u in enumerate((0.4, -0.7)):
        _, _, sensors, _ = _closed_loop_oracle(model, start, 1, lambda k, qpos, qvel, u=u: [u])
        np.testing.assert_array_equal(rollout.sensordata[b], sensors)


def test_closed_loop_starts_each_call_with_a_cold_solver():
    # A stale warmstart from the previous call, or a wrong one, changes the contact solution.
    model = mujoco.MjModel.from_xml_string(CONTACT_XML)
    start = State.from_data(mujoco.MjData(model))
    engine = RolloutEngine(model)

    def law(k, qpos, qvel):
        return np.clip(0.5 - qvel[..., :1], -1, 1)

    qpos, ctrl, sensors, _ = _closed_loop_oracle(model, start, 6, law)
    for _ in range(2):
        rollout, failed = engine.closed_loop(start, 2, 6, lambda k, q, v, a: law(k, q, v))
        assert not failed.any()
        for b in range(2):
            np.testing.assert_array_equal(rollout.qpos[b], qpos)
            np.testing.assert_array_equal(rollout.ctrl[b], ctrl)
            np.testing.assert_array_equal(rollout.sensordata[b], sensors)


def test_closed_loop_marks_reset_and_non_finite_copies_failed():
    def push_second(k, qpos, qvel, act):
        return np.array([[0.0], [1.0]])

    # With autoreset on, MuJoCo resets the blown-up copy: it stays finite, but its clock, reset
    # and stepped once, ends at dt instead of 2 dt: one step short, the smallest shortfall.
    model = mujoco.MjModel.from_xml_string(STIFF_XML.format(flags="", gear="1e12"))
    data = mujoco.MjData(model)
    data.time = model.opt.timestep
    _, failed = RolloutEngine(model).closed_loop(State.from_data(data), 2, 1, push_second)
    np.testing.assert_array_equal(failed, [False, True])
    # With it off, the copy goes non-finite from its third knot while its clock runs on.
    model = mujoco.MjModel.from_xml_string(
        STIFF_XML.format(flags='<flag autoreset="disable"/>', gear="1e300"))
    start = State.from_data(mujoco.MjData(model))
    rollout, failed = RolloutEngine(model).closed_loop(start, 2, 3, push_second)
    assert not np.isfinite(rollout.qpos[1, 2]).all()
    np.testing.assert_array_equal(failed, [False, True])


def test_closed_loop_marks_a_copy_reset_at_time_zero_failed():
    # From t = 0 a copy that blows up in its first step is reset (t = 0, qpos0) and stepped on,
    # so its clock ends exactly on time and its state is finite: only MuJoCo's warning tells.
    # Planning from t = 0 is the normal case (every demo starts there).
    def push_second(k, qpos, qvel, act):
        return np.array([[0.0], [1.0]])

    model = mujoco.MjModel.from_xml_string(STIFF_XML.format(flags="", gear="1e12"))
    engine = RolloutEngine(model)
    start = State.from_data(mujoco.MjData(model))
    for T in (1, 3):
        rollout, failed = engine.closed_loop(start, 2, T, push_second)
        assert np.isfinite(rollout.qpos).all()
        np.testing.assert_array_equal(failed, [False, True])
    # Warnings counted in earlier calls do not mark later, healthy copies failed.
    _, failed = engine.closed_loop(start, 2, 3, lambda k, q, v, a: np.zeros((2, 1)))
    np.testing.assert_array_equal(failed, [False, False])


def test_reserving_cpus_never_exceeds_the_engines_threads(monkeypatch):
    # The CPUs the process may use can grow after the engine was built (affinity widened); the
    # engine still has only the rollout objects it built, so it must not plan for more.
    monkeypatch.setattr(rollout_module, "available_cpus", lambda: 1)
    model, start = _pendulum()
    engine = RolloutEngine(model)
    monkeypatch.setattr(rollout_module, "available_cpus", lambda: 2)
    engine.reserve_cpus(0)
    actions = np.random.default_rng(7).uniform(-1, 1, size=(6, 10, model.nu))
    got, _ = engine.rollout(start, actions)
    _assert_matches_oracle(model, start, actions, got)


def test_reserving_cpus_limits_threads_and_keeps_results(monkeypatch):
    monkeypatch.setattr(rollout_module, "available_cpus", lambda: 2)
    model, start = _pendulum()
    actions = np.random.default_rng(6).uniform(-1, 1, size=(6, 10, model.nu))
    engine = RolloutEngine(model)
    _time_runs(monkeypatch, engine, _SPLIT_WINS)
    got, _ = engine.rollout(start, actions)
    _assert_matches_oracle(model, start, actions, got)
    assert engine.executions == {(6, 10): Execution("split", 2)}
    engine.reserve_cpus(1)
    assert engine.executions == {}  # re-chosen at the next batch
    got, _ = engine.rollout(start, actions)
    _assert_matches_oracle(model, start, actions, got)
    assert engine.executions == {(6, 10): Execution("single", 1)}
    for count in (1, 5):  # the same limit (at least one thread is left): nothing to redo
        engine.reserve_cpus(count)
        assert engine.executions == {(6, 10): Execution("single", 1)}
    engine.reserve_cpus(0)  # lifts the reserve
    assert engine.executions == {}
    got, _ = engine.rollout(start, actions)
    assert engine.executions == {(6, 10): Execution("split", 2)}
    engine.reserve_cpus(-1)  # no negative reserve: the same as none
    assert engine.executions == {(6, 10): Execution("split", 2)}
    engine.close()
