"""``agent_predict``: planning from the state predicted for when the plan will act."""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import pytest
from conftest import make_task, point_xml, wait_until

from recede.protocol.state import State
from recede.server.engine.agent import Agent
from recede.server.engine.errors import InvalidArgumentError
from recede.server.engine.prediction import CLOCK_MIN_SPAN_S, PlantClock, advance

DEADLINE = 30.0  # s: a hang guard for a loaded 2-core machine


class _Constant:
    """A policy of one action, open loop."""

    uses_state = False

    def __init__(self, action):
        self.value = np.asarray(action, dtype=float)

    def action(self, time, state=None):
        return self.value


def test_advance_is_a_plain_mj_step_loop_under_the_policy():
    model = make_task(point_xml()).model
    data = mujoco.MjData(model)
    data.qpos[:] = [0.1, -0.2]
    data.qvel[:] = [0.3, 0.0]
    mujoco.mj_forward(model, data)
    start = State.from_data(data)
    policy = _Constant([0.5, -0.25])
    reached = advance(model, mujoco.MjData(model), start, policy, 7.4 * model.opt.timestep)
    for _ in range(7):  # the oracle: 7.4 steps round to 7
        data.ctrl[:] = policy.value
        mujoco.mj_step(model, data)
    assert reached.time == pytest.approx(data.time)
    np.testing.assert_array_equal(reached.qpos, data.qpos)
    np.testing.assert_array_equal(reached.qvel, data.qvel)
    np.testing.assert_array_equal(reached.mocap_pos, start.mocap_pos)  # the task's part stays
    for none in (0.0, -1.0, 0.4 * model.opt.timestep):
        assert advance(model, mujoco.MjData(model), start, policy, none) is start


def test_the_plant_clock_measures_simulated_seconds_per_wall_second():
    clock = PlantClock()
    assert clock.rate == 1.0  # real time until it has seen enough
    clock.observe(0.0, 100.0)
    clock.observe(0.01, 100.0 + CLOCK_MIN_SPAN_S / 2)
    assert clock.rate == 1.0  # too short a span to say
    for k in range(1, 41):  # a plant slowed twice: 10 ms of its time every 20 ms
        clock.observe(0.01 * k, 100.0 + 0.02 * k)
    assert clock.rate == pytest.approx(0.5)
    clock.observe(0.0, 101.0)  # a reset: the measure starts over (and keeps the last rate)
    assert clock.rate == pytest.approx(0.5)
    for k in range(1, 21):  # now in real time
        clock.observe(0.01 * k, 101.0 + 0.01 * k)
    assert clock.rate == pytest.approx(1.0)


def test_background_planning_starts_from_the_predicted_state():
    task = make_task(point_xml())
    with Agent(task, nthread=0, settings={"agent_predict": 1}) as agent:
        # Synchronous planning never predicts: nothing acts later than it plans.
        assert agent.planner_step().predicted == 0.0
        stop = threading.Event()

        def plant():  # a real-time plant: its state every 10 ms of wall and simulated time
            k = 0
            while not stop.wait(0.01):
                k += 1
                agent.set_state(time=0.01 * k)

        seen = []  # (the plan's start time, how far it was predicted), as each iteration ends

        class Listener:
            def on_state(self, agent, state, sequence):
                pass

            def on_iteration(self, agent, stats):
                seen.append((agent.best_trajectory().times[0], stats.predicted))

        agent.add_listener(Listener())
        feeder = threading.Thread(target=plant, daemon=True)
        feeder.start()
        agent.start_planning()
        try:
            wait_until(lambda: agent.stats.iteration > 20 and agent.stats.predicted > 0,
                       DEADLINE, "predicted iterations")
        finally:
            agent.stop_planning()
            stop.set()
            feeder.join(DEADLINE)
        state, dt = agent.state, agent.planning_model.opt.timestep
        # Each plan starts where its prediction got to: ahead of a state the plant sent (its
        # times are whole 10 ms), by the iteration's predicted time.
        ahead = [(start, predicted) for start, predicted in seen if predicted > 0]
        assert ahead
        for start, predicted in ahead:
            # Ahead by whole planning steps, at most half the horizon (a plan covers the present).
            assert predicted <= 0.5 * agent.settings.horizon + 1e-9
            assert predicted / dt == pytest.approx(round(predicted / dt))
            sent = start - predicted
            assert sent == pytest.approx(round(sent / 0.01) * 0.01, abs=1e-9), (start, predicted)
            assert sent <= state.time + 1e-9
    with Agent(task, nthread=0) as plain:  # off by default
        assert plain.settings.predict == 0
    with pytest.raises(InvalidArgumentError, match="agent_predict"):
        Agent(task, settings={"agent_predict": 2})
