"""The in-process agent: state, actions, stepping, weights, parameters, modes, costs."""

from __future__ import annotations

import re
import threading
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from conftest import PointTask, make_task, point_xml

from recede.server.engine.agent import Agent
from recede.server.engine.errors import InvalidArgumentError, NotFoundError, OutOfRangeError
from recede.server.engine.limits import MAX_AVERAGING_STEPS as _MAX_AVERAGING_STEPS
from recede.server.engine.rollout import available_cpus
from recede.server.engine.state import State

PARAMS = """
<numeric name="residual_Goal" data="0.5 -1 1"/>
<numeric name="residual_select_Gait" data="1"/>
<text name="residual_list_Gait" data="Walk|Trot|Gallop"/>
<text name="task_transition" data="Stand|Walk|Run"/>
"""


@pytest.fixture
def agent():
    with Agent(make_task(point_xml(custom=PARAMS)), nthread=0) as a:
        yield a


def _same_state(a, b):
    for f in ("qpos", "qvel", "act", "mocap_pos", "mocap_quat", "userdata"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.time == b.time


def test_starts_at_home_keyframe(agent):
    np.testing.assert_array_equal(agent.state.qpos, [0.05, -0.05])
    assert agent.state.time == 0.0


def test_set_state_applies_every_field(agent):
    s = agent.set_state(time=1.5, qpos=[0.1, 0.2], qvel=[0.3, 0.4], mocap_pos=[[0.0, 0.1, 0.2]],
                        mocap_quat=[1, 1, 1, 1], userdata=[7, 8])
    assert s.time == 1.5 and agent.state is s
    np.testing.assert_array_equal(s.qpos, [0.1, 0.2])
    np.testing.assert_array_equal(s.mocap_pos, [[0.0, 0.1, 0.2]])
    np.testing.assert_array_equal(s.mocap_quat, [[0.5, 0.5, 0.5, 0.5]])  # normalised, as MJPC
    np.testing.assert_array_equal(s.userdata, [7, 8])
    with pytest.raises(ValueError):
        s.qpos[0] = 1.0  # snapshots are read-only


@pytest.mark.parametrize("kwargs,message", [
    (dict(qpos=[1, 2, 3]), r"qpos: expected 2 values \(shape \(2,\)\), got shape \(3,\)"),
    (dict(qvel=[np.nan, 0]), "qvel: values must be finite, got nan at index 0"),
    (dict(mocap_pos=[[0, 0]]), "mocap_pos: expected 3 values"),
    (dict(mocap_quat=[0, 0, 0, 0]), "mocap_quat: quaternions must be non-zero"),
    (dict(userdata="abc"), "userdata: expected numbers"),
    (dict(time=float("inf")), "time: must be finite"),
    (dict(qpos=[0.0, 0.0], act=[1.0]), "act: expected 0 values"),
])
def test_bad_state_is_rejected_and_nothing_changes(agent, kwargs, message):
    before = agent.state
    with pytest.raises(InvalidArgumentError, match=message):
        agent.set_state(**kwargs)
    _same_state(agent.state, before)


def test_step_advances_the_plant_timestep(agent):
    agent.planner_step()
    for _ in range(3):
        agent.step()
    assert agent.state.time == pytest.approx(3 * agent.model.opt.timestep, abs=1e-15)
    assert not np.array_equal(agent.state.qpos, [0.05, -0.05])


def test_step_matches_mj_step_with_the_policy_action(agent):
    agent.planner_step()
    action = agent.get_action()
    data = mujoco.MjData(agent.model)
    agent.state.to_data(data)
    data.ctrl[:] = action
    mujoco.mj_step(agent.model, data)
    agent.step()
    np.testing.assert_array_equal(agent.state.qpos, data.qpos)
    np.testing.assert_array_equal(agent.state.qvel, data.qvel)


def test_action_averaging_does_not_change_state(agent):
    agent.planner_step()
    before = agent.state
    plain = agent.get_action()
    averaged = agent.get_action(averaging_duration=0.1)
    nominal = agent.get_action(averaging_duration=0.1, nominal_action=True)
    _same_state(agent.state, before)
    assert not np.array_equal(plain, averaged)
    # The sampling plan is open loop: the nominal and the closed-loop average coincide.
    np.testing.assert_allclose(averaged, nominal, rtol=1e-12)
    times = np.arange(10) * agent.model.opt.timestep
    np.testing.assert_allclose(averaged, agent.planner.policy.actions(times).mean(axis=0))
    with pytest.raises(InvalidArgumentError, match="averaging_duration: must be finite and >= 0"):
        agent.get_action(averaging_duration=-1)


def test_feedback_averaging_simulates_without_changing_state(agent):
    class Feedback:
        uses_state = True

        def action(self, time, state=None):
            return np.clip(-(state.qpos if state is not None else np.zeros(2)), -1, 1)

        def actions(self, times):
            return np.zeros((len(times), 2))

    agent.planner._adopt(Feedback())
    before = agent.state
    averaged = agent.get_action(averaging_duration=0.05)
    _same_state(agent.state, before)
    assert np.all(averaged != 0.0)
    np.testing.assert_array_equal(agent.get_action(averaging_duration=0.05, nominal_action=True),
                                  [0.0, 0.0])


def test_transition_runs_on_set_state_and_step():
    agent = Agent("particle", nthread=0)
    goal = agent.state.mocap_pos.copy()
    agent.set_state(qpos=goal[0, :2], qvel=[0.0, 0.0])  # at the goal, at rest: it moves
    assert not np.array_equal(agent.state.mocap_pos, goal)


def test_cost_weights(agent):
    assert agent.cost_weights == {"Position": 10.0, "Control": 0.1}
    agent.set_cost_weights({"position": 3.0})  # case-insensitive, as MJPC
    assert agent.cost_weights["Position"] == 3.0
    with pytest.raises(NotFoundError, match="cost term 'Positon' not found; available: Position, "
                       "Control"):
        agent.set_cost_weights({"Control": 1.0, "Positon": 1.0})
    assert agent.cost_weights == {"Position": 3.0, "Control": 0.1}  # nothing changed
    with pytest.raises(InvalidArgumentError, match="must be finite and >= 0, got -1"):
        agent.set_cost_weights({"Control": -1})
    agent.set_task_parameters({"Goal": 0.25})
    agent.set_mode("Walk")
    agent.set_cost_weights({"Control": 2.0}, reset_to_defaults=True)
    assert agent.cost_weights == {"Position": 10.0, "Control": 2.0}
    # Resetting weights leaves parameters and mode alone.
    assert agent.task_parameters()["Goal"] == 0.25 and agent.mode == "Walk"


def test_zero_weights_give_zero_action_after_planning():
    # MJPC's acceptance case: with only the control cost left, the plan is exactly zero.
    agent = Agent(make_task(point_xml()), nthread=0)
    agent.set_cost_weights({"Position": 0.0, "Control": 1.0})
    agent.planner_step()
    np.testing.assert_array_equal(agent.get_action(), [0.0, 0.0])


def test_task_parameters(agent):
    assert agent.task_parameters() == {"Goal": 0.5, "Gait": "Trot"}
    agent.set_task_parameters({"residual_Goal": -0.5, "Gait": "Gallop"})
    assert agent.task_parameters() == {"Goal": -0.5, "Gait": "Gallop"}
    agent.set_task_parameters({"Gait": 0})
    assert agent.config.params["Gait"] == 0
    with pytest.raises(OutOfRangeError, match=r"'Goal' must be in \[-1, 1\], got 2"):
        agent.set_task_parameters({"Goal": 2.0})
    with pytest.raises(NotFoundError, match="option of selection 'Gait' 'Canter' not found"):
        agent.set_task_parameters({"Gait": "Canter"})
    with pytest.raises(NotFoundError, match="task parameter 'Speed' not found; available: Goal"):
        agent.set_task_parameters({"Speed": 1.0})
    with pytest.raises(InvalidArgumentError, match="'Goal' takes a number"):
        agent.set_task_parameters({"Goal": "high"})
    assert agent.task_parameters() == {"Goal": -0.5, "Gait": "Walk"}


def test_modes(agent):
    assert agent.modes == ("Stand", "Walk", "Run") and agent.mode == "Stand"
    agent.set_mode("Run")
    assert agent.mode == "Run" and agent.config.params.mode_index == 2
    with pytest.raises(NotFoundError, match="mode 'run' not found; available: Stand, Walk, Run"):
        agent.set_mode("run")  # exact match, as MJPC


def test_residuals_and_costs(agent):
    agent.set_state(qpos=[0.0, 0.0])
    residuals = agent.residuals()
    np.testing.assert_allclose(residuals["Position"], [-0.2, -0.1])
    values = agent.cost_term_values()
    assert values["Position"] == pytest.approx(0.5 * (0.04 + 0.01))
    assert agent.total_cost() == pytest.approx(sum(
        agent.cost_weights[k] * v for k, v in values.items()))


def test_reset_returns_home_and_clears_the_plan(agent):
    agent.planner_step()
    agent.step()
    agent.set_cost_weights({"Control": 5.0})
    agent.reset()
    np.testing.assert_array_equal(agent.state.qpos, [0.05, -0.05])
    assert agent.best_trajectory() is None and agent.stats is None
    assert agent.cost_weights["Control"] == 5.0  # weights survive a reset, as MJPC


def test_setting_overrides():
    agent = Agent(make_task(point_xml()), settings={"sampling_trajectories": 3,
                                                    "agent_horizon": 0.1, "task_risk": 0.5})
    assert agent.planner.settings.trajectories == 3
    assert agent.settings.horizon_steps == 11 and agent.config.risk == 0.5
    for bad, message in [({"sampling_trajectories": 0}, "must be >= 1"),
                         ({"agent_horizon": -1}, "must be > 0"),
                         ({"cem_elites": 3}, "unknown setting 'cem_elites'"),
                         ({"sampling_foo": 1}, "unknown setting 'sampling_foo'")]:
        with pytest.raises(InvalidArgumentError, match=message):
            Agent(make_task(point_xml()), settings=bad)


def test_planning_model_uses_agent_timestep_and_integrator():
    agent = Agent(make_task(point_xml()), settings={"agent_timestep": 0.02, "agent_integrator": 2})
    assert agent.planning_model.opt.timestep == 0.02
    assert agent.planning_model.opt.integrator == 2
    assert agent.model.opt.timestep == 0.01  # the plant keeps its own


def test_an_iteration_reports_how_old_its_start_state_was(monkeypatch):
    import recede.server.engine.agent as agent_module

    clock = [100.0]
    monkeypatch.setattr(agent_module, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    agent = Agent(make_task(point_xml()), nthread=0)
    agent.set_state(qpos=[0.1, 0.0])
    clock[0] += 0.25
    assert agent.planner_step().state_age == pytest.approx(0.25)
    clock[0] += 0.1  # no new state: the same start, older
    assert agent.planner_step().state_age == pytest.approx(0.35)
    agent.step()  # the agent's own plant gives a new state too
    assert agent.planner_step().state_age == 0.0
    clock[0] += 0.05
    agent.update(state={"qvel": [0.0, 0.0]})
    assert agent.planner_step().state_age == 0.0 and agent.stats.state_age == 0.0


def test_planning_model_solver_settings_coarsen_the_copy_only():
    task = make_task(point_xml())
    plain = Agent(task)
    assert (plain.planning_model.opt.iterations, plain.planning_model.opt.ls_iterations) == (
        task.model.opt.iterations, task.model.opt.ls_iterations)  # 0: the model's own
    agent = Agent(task, settings={"agent_solver_iterations": 2, "agent_ls_iterations": 3})
    assert (agent.planning_model.opt.iterations, agent.planning_model.opt.ls_iterations) == (2, 3)
    assert (agent.model.opt.iterations, agent.model.opt.ls_iterations) == (
        task.model.opt.iterations, task.model.opt.ls_iterations)  # the plant keeps its own
    # The planner rolls out the coarse copy, and a later change of them is applied.
    assert agent.planner.problem.model.opt.iterations == 2
    agent.set_planner("sampling", {"agent_solver_iterations": 1})
    assert agent.planner.problem.model.opt.iterations == 1
    assert agent.planner.problem.model.opt.ls_iterations == task.model.opt.ls_iterations
    for bad, message in [({"agent_solver_iterations": -1}, "agent_solver_iterations' must be >= 0"),
                         ({"agent_ls_iterations": 1.5}, "agent_ls_iterations' must be an integer"),
                         ({"agent_solver_iterations": 1001}, "must be <= 1000")]:
        with pytest.raises(InvalidArgumentError, match=message):
            Agent(task, settings=bad)


def test_actions_readable_while_planning(agent):
    # GetAction never waits for a running iteration: read actions while another thread plans.
    agent.planner_step()
    errors, stop = [], threading.Event()

    def plan():
        try:
            while not stop.is_set():
                agent.planner_step()
        except Exception as e:  # pragma: no cover - surfaced below
            errors.append(e)

    thread = threading.Thread(target=plan)
    thread.start()
    try:
        for _ in range(200):
            a = agent.get_action()
            assert a.shape == (2,) and np.all(np.isfinite(a))
            agent.set_state(qvel=[0.0, 0.0])
    finally:
        stop.set()
        thread.join(timeout=10)
    assert not errors


def test_differentiable_planning_model():
    from recede.server.engine.planners import PLANNERS

    # By default a planner's own flag decides; agent_differentiable 0/1 overrides it.
    cases = [(name, None, cls.differentiable) for name, cls in PLANNERS.items()]
    assert {softened for _, _, softened in cases} == {True, False}
    cases += [("ilqg", 0, False), ("sampling", 1, True)]
    for planner, setting, softened in cases:
        settings = None if setting is None else {"agent_differentiable": setting}
        agent = Agent(make_task(point_xml()), planner=planner, settings=settings)
        assert (agent.planning_model.geom_solimp[:, 0] == 0).all() == softened, planner
        assert (agent.model.geom_solimp[:, 0] > 0).all()  # the plant is never changed


def test_set_planner_keeps_state_and_weights(agent):
    agent.set_state(qpos=[0.1, 0.0])
    agent.set_cost_weights({"Control": 0.5})
    agent.set_planner("ilqg", {"ilqg_num_rollouts": 3, "agent_horizon": 0.3})
    assert agent.planner.name == "ilqg" and agent.planner.settings.num_rollouts == 3
    assert agent.settings.horizon_steps == 31
    np.testing.assert_array_equal(agent.state.qpos, [0.1, 0.0])
    assert agent.cost_weights["Control"] == 0.5
    assert agent.planner_settings()["ilqg_num_rollouts"] == (3.0,)
    agent.planner_step()
    with pytest.raises(NotFoundError, match="planner 'nope'"):
        agent.set_planner("nope")
    assert agent.planner.name == "ilqg"  # a rejected switch changes nothing


class _IterationCounter:
    """An agent listener that counts iterations and signals when a target count is reached."""

    def __init__(self, target: int):
        self.count, self.target, self.reached = 0, target, threading.Event()

    def on_state(self, agent, state, sequence):
        pass

    def on_iteration(self, agent, stats):
        self.count += 1
        if self.count >= self.target:
            self.reached.set()


# A hang guard only: on the 2-core machine five point-mass iterations take milliseconds.
_BACKGROUND_DEADLINE_S = 30.0


def _plan_in_background(agent, iterations: int):
    """Plans in the background until ``iterations`` finished, then stops; returns the planner."""
    counter = _IterationCounter(iterations)
    agent.add_listener(counter)
    agent.start_planning()
    try:
        assert counter.reached.wait(_BACKGROUND_DEADLINE_S), f"no {iterations} iterations"
    finally:
        background = agent._background
        agent.stop_planning()
        agent.remove_listener(counter)
    return background


def test_background_planning(agent):
    counter = _IterationCounter(5)
    agent.add_listener(counter)
    agent.start_planning()
    try:
        assert counter.reached.wait(_BACKGROUND_DEADLINE_S), "no 5 background iterations"
        assert agent.planning and agent.stats.iteration >= 5
        assert np.all(np.isfinite(agent.get_action()))
    finally:
        agent.stop_planning()
    # stop_planning waits for the running iteration: after it, nothing runs.
    count = counter.count
    assert agent.stats.iteration == count and not agent.planning
    agent.get_action()
    assert counter.count == count and agent.iterations_per_second == 0.0


def test_background_rate_counts_the_last_second(agent, monkeypatch):
    # The rate is the number of iterations that ended within 1 s of now: checked on a fake clock
    # (a wall-clock check would depend on the machine's speed and load).
    from recede.server.engine import background as agent_module

    background = _plan_in_background(agent, 1)
    now = 1000.0
    background._times = [now - 3.0, now - 1.5, now - 1.0, now - 0.9, now - 0.2, now - 0.01]
    monkeypatch.setattr(agent_module.time, "perf_counter", lambda: now)
    assert background.rate() == 4.0  # 1 s ago counts


def test_update_is_atomic(agent):
    state = agent.update(state={"qpos": [0.2, 0.1]}, cost_weights={"Control": 2.0},
                         parameters={"Goal": 0.3}, mode="Walk",
                         mocap={"goal": ([0.1, 0.0, 0.1], [1, 1, 1, 1])})
    np.testing.assert_array_equal(state.qpos, [0.2, 0.1])
    np.testing.assert_array_equal(state.mocap_pos[0], [0.1, 0.0, 0.1])
    np.testing.assert_array_equal(state.mocap_quat[0], [0.5, 0.5, 0.5, 0.5])
    assert agent.cost_weights["Control"] == 2.0 and agent.mode == "Walk"
    before, weights = agent.state, agent.cost_weights
    for bad, error in [(dict(mode="Fly"), NotFoundError),
                       (dict(mocap={"nobody": ([0, 0, 0], None)}), NotFoundError),
                       (dict(parameters={"Goal": 5.0}), OutOfRangeError),
                       (dict(state={"qpos": [1.0]}), InvalidArgumentError)]:
        call = dict(state={"qvel": [1.0, 1.0]}, cost_weights={"Control": 9.0})
        call.update(bad)
        with pytest.raises(error):
            agent.update(**call)
        _same_state(agent.state, before)
        assert agent.cost_weights == weights


PLANT_STEPS = 5


def _plant_oracle(agent, steps):
    """The plant ``steps`` physics steps on from the agent's current state.

    By plain mj_step with the policy's actions (no planning runs, so the policy is fixed).
    """
    data = mujoco.MjData(agent.model)
    agent.state.to_data(data)
    for _ in range(steps):
        mujoco.mj_forward(agent.model, data)
        data.ctrl[:] = agent.planner.policy.action(data.time)
        mujoco.mj_step(agent.model, data)
    return data


@pytest.mark.parametrize("bad,error", [
    (dict(mode="Fly"), NotFoundError),
    (dict(cost_weights={"Nope": 1.0}), NotFoundError),
    (dict(cost_weights={"Control": -1.0}), InvalidArgumentError),
    (dict(parameters={"Goal": 5.0}), OutOfRangeError),
    (dict(parameters={"Speed": 1.0}), NotFoundError),
    (dict(mocap={"nobody": ([0, 0, 0], None)}), NotFoundError),
    (dict(mocap={"goal": ([0, 0], None)}), InvalidArgumentError),
    (dict(state={"qpos": [1.0]}), InvalidArgumentError),
    (dict(state={"nope": [1.0]}), InvalidArgumentError),
])
def test_rejected_update_leaves_the_plant_as_it_was(agent, bad, error):
    # The plant itself (not only the state snapshot) must be untouched by a rejected Update:
    # stepping afterwards moves from the old state, with the old weights, parameters, mode and
    # mocap poses.
    agent.planner_step()
    agent.set_state(qpos=[0.2, 0.1], qvel=[0.0, 0.0])
    before = agent.state
    weights, params, mode = agent.cost_weights, agent.task_parameters(), agent.mode
    expected = _plant_oracle(agent, PLANT_STEPS)
    call = dict(state={"qvel": [5.0, 5.0], "qpos": [-0.3, 0.4]}, cost_weights={"Control": 9.0},
                parameters={"Goal": 0.1}, mode="Walk",
                mocap={"goal": ([0.3, 0.3, 0.1], [0, 1, 0, 0])})
    call.update(bad)
    with pytest.raises(error):
        agent.update(**call)
    _same_state(agent.state, before)
    assert agent.cost_weights == weights and agent.task_parameters() == params
    assert agent.mode == mode
    for _ in range(PLANT_STEPS):
        agent.step()
    np.testing.assert_array_equal(agent.state.qpos, expected.qpos)
    np.testing.assert_array_equal(agent.state.qvel, expected.qvel)
    np.testing.assert_array_equal(agent.state.mocap_pos, expected.mocap_pos)
    np.testing.assert_array_equal(agent.state.mocap_quat, expected.mocap_quat)
    assert agent.mode == mode and agent.config.params["Goal"] == params["Goal"]


@pytest.mark.parametrize("iterations", [0, -1, 1.5, True, float("nan")])
def test_planner_step_rejects_bad_iteration_counts(agent, iterations):
    with pytest.raises(InvalidArgumentError, match="iterations: expected an integer >= 1"):
        agent.planner_step(iterations)
    assert agent.stats is None and agent.best_trajectory() is None  # nothing ran


def test_planner_step_runs_exactly_the_iterations_asked(agent):
    counter = _IterationCounter(10**9)
    agent.add_listener(counter)
    assert agent.planner_step(3).iteration == 3 and counter.count == 3
    assert agent.planner_step(2.0).iteration == 5 and counter.count == 5


def test_task_risk_setting():
    agent = Agent(make_task(point_xml()), nthread=0, settings={"task_risk": 0.5})
    assert agent.config.risk == 0.5 and agent.planner_settings()["task_risk"] == (0.5,)
    for bad in ([0.1, 0.2], [float("nan")]):
        with pytest.raises(InvalidArgumentError, match="setting 'task_risk' takes one finite"):
            Agent(make_task(point_xml()), nthread=0, settings={"task_risk": bad})
    with pytest.raises(InvalidArgumentError, match="unknown setting 'residual_Goal'"):
        Agent(make_task(point_xml()), nthread=0, settings={"residual_Goal": 1.0})


def test_set_planner_keeps_background_planning(agent):
    counter = _IterationCounter(3)
    agent.start_planning()
    try:
        agent.set_planner("gradient")
        agent.add_listener(counter)
        assert agent.planning and agent.planner.name == "gradient"
        assert counter.reached.wait(_BACKGROUND_DEADLINE_S)
    finally:
        agent.stop_planning()


def test_state_sequence_counts_every_change(agent):
    state, seq = agent.versioned_state
    assert state is agent.state and seq == agent.sequence
    agent.set_state(qvel=[0.1, 0.0])
    agent.step()
    agent.update(cost_weights={"Control": 1.0})
    agent.reset()
    assert agent.sequence == seq + 4
    assert agent.versioned_state == (agent.state, seq + 4)


class Broken:
    """A listener whose every callback raises."""

    def on_state(self, agent, state, sequence):
        raise RuntimeError("listener bug")

    def on_iteration(self, agent, stats):
        raise RuntimeError("listener bug")


def test_a_failing_listener_breaks_nothing(agent, caplog):
    counter = _IterationCounter(10**9)
    agent.add_listener(Broken())
    agent.add_listener(counter)
    agent.set_state(qvel=[0.2, 0.0])
    assert agent.planner_step().iteration == 1 and counter.count == 1  # later listeners still run
    assert "listener bug" in caplog.text
    agent.remove_listener(counter)
    agent.planner_step()
    assert counter.count == 1


def test_reset_without_a_home_keyframe_starts_from_the_model_defaults():
    xml = point_xml().replace('<keyframe><key name="home" qpos="0.05 -0.05"/></keyframe>', "")
    agent = Agent(make_task(xml), nthread=0)
    agent.set_state(qpos=[0.3, 0.3])
    agent.reset()
    np.testing.assert_array_equal(agent.state.qpos, [0.0, 0.0])
    np.testing.assert_array_equal(agent.get_action(), [0.0, 0.0])


def test_update_rejects_a_zero_mocap_quaternion(agent):
    before = agent.state
    with pytest.raises(InvalidArgumentError, match=r"mocap\['goal'\].quat: must be non-zero"):
        agent.update(mocap={"goal": (None, [0, 0, 0, 0])})
    _same_state(agent.state, before)
    # Only an orientation: the position stays.
    state = agent.update(mocap={"goal": ([], [0, 0, 0, 2])})
    np.testing.assert_array_equal(state.mocap_pos, before.mocap_pos)
    np.testing.assert_array_equal(state.mocap_quat, [[0, 0, 0, 1]])


def test_transition_can_change_the_mode():
    class Switches(PointTask):
        def transition(self, model, data, params, rng):
            return 2 if data.time > 0.015 else params.mode_index

    agent = Agent(make_task(point_xml(custom=PARAMS), Switches), nthread=0)
    agent.step()
    agent.step()
    assert agent.mode == "Stand"
    agent.step()  # the transition runs before the step, at t = 0.02
    assert agent.mode == "Run" and agent.config.params.mode_index == 2


def test_get_action_argument_checks(agent):
    with pytest.raises(InvalidArgumentError, match="time: must be finite, got nan"):
        agent.get_action(time=float("nan"))
    dt = agent.model.opt.timestep
    with pytest.raises(InvalidArgumentError, match="averaging_duration: at most"):
        agent.get_action(averaging_duration=(_MAX_AVERAGING_STEPS + 1) * dt)
    agent.get_action(averaging_duration=_MAX_AVERAGING_STEPS * dt)  # the bound itself is allowed


# -- pinned contracts: seeds, listeners, messages, averaging, background thread ------------------

# Actions of one plan compared across agents: the same seed must give bit-identical plans.
_PLAN_TIMES = np.linspace(0.0, 0.5, 11)


def _plan(agent):
    """The agent's plan sampled at fixed times after one planner iteration."""
    agent.planner_step()
    return agent.planner.policy.actions(_PLAN_TIMES)


def test_default_seed_is_zero_and_the_seed_changes_the_plan():
    default = _plan(Agent(make_task(point_xml()), nthread=0))
    zero = _plan(Agent(make_task(point_xml()), nthread=0, seed=0))
    one = _plan(Agent(make_task(point_xml()), nthread=0, seed=1))
    np.testing.assert_array_equal(default, zero)
    assert not np.array_equal(zero, one)


class _RandomTransition(PointTask):
    """A task whose transition draws from its generator and records each draw and model."""

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self.draws, self.models = [], []

    def transition(self, model, data, params, rng):
        self.draws.append(rng.random())
        self.models.append(model)
        return params.mode_index


def test_transition_randomness_is_seeded_and_gets_the_plant_model():
    agents = [Agent(make_task(point_xml(), _RandomTransition), nthread=0, seed=s)
              for s in (3, 3, 4)]
    for agent in agents:
        agent.set_state(qvel=[0.1, 0.0])
        agent.step()
        assert all(m is agent.model for m in agent.task.models)
    same, again, other = (a.task.draws for a in agents)
    assert len(same) == 2 and same == again and same != other


def test_set_planner_seeds_the_new_planner_from_the_agent_seed():
    plans = []
    for seed in (5, 5, 6):
        agent = Agent(make_task(point_xml()), nthread=0, seed=seed)
        agent.set_planner("sampling")
        plans.append(_plan(agent))
    np.testing.assert_array_equal(plans[0], plans[1])
    assert not np.array_equal(plans[0], plans[2])


def test_set_planner_starts_the_new_plan_from_the_plant_ctrl(agent):
    agent.planner_step()
    applied = agent.get_action()  # the action step applies (sampling plans are open loop)
    agent.step()
    assert np.any(applied != 0.0)
    agent.set_planner("sampling")
    for t in (agent.state.time, agent.state.time + 1.0):
        np.testing.assert_array_equal(agent.get_action(time=t), applied)


def test_nthread_fixes_the_rollout_threads():
    # More threads than CPUs: only a fixed count can choose it (timing never exceeds the CPUs).
    n = available_cpus() + 1
    agent = Agent(make_task(point_xml()), nthread=n)
    agent.planner_step()
    threads = {e.threads for e in agent.planner.problem.engine.executions.values()}
    assert n in threads


def test_stop_planning_lifts_the_cpu_reserve(agent):
    engine = agent.planner.problem.engine
    before = engine._ncpu
    _plan_in_background(agent, 1)
    assert engine._ncpu == before


@pytest.mark.parametrize("reserve", [None, 0, 2])
def test_background_planning_leaves_the_cpus_it_is_told_to(reserve):
    # By default the planner leaves one CPU to requests and the plant; a server whose plants
    # run elsewhere may give it every CPU. Read during an iteration, on the planning thread.
    from recede.server.engine.rollout import available_cpus

    kwargs = {} if reserve is None else {"reserve_cpus": reserve}
    agent = Agent(make_task(point_xml()), nthread=None, **kwargs)
    reserve = 1 if reserve is None else reserve
    engine = agent.planner.problem.engine
    full = engine._ncpu
    seen = []

    class During(_IterationCounter):
        def on_iteration(self, agent, stats):
            seen.append(engine._ncpu)
            super().on_iteration(agent, stats)

    counter = During(2)
    agent.add_listener(counter)
    try:
        assert agent.reserve_cpus == reserve
        agent.start_planning()
        assert counter.reached.wait(_BACKGROUND_DEADLINE_S)
        agent.stop_planning()
        assert set(seen) == {min(max(1, available_cpus() - reserve), full)}
        assert engine._ncpu == full  # stopping lifts the reserve
    finally:
        agent.close()
    for bad in (-1, 1.5, None):
        with pytest.raises(InvalidArgumentError, match="reserve_cpus: expected an integer >= 0"):
            Agent(make_task(point_xml()), nthread=0, reserve_cpus=bad)


def test_planner_settings_use_full_numeric_names(agent):
    settings = agent.planner_settings()
    assert settings["agent_horizon"] == (0.5,) and settings["agent_timestep"] == (0.01,)
    assert settings["sampling_trajectories"] == (8.0,) and settings["task_risk"] == (0.0,)


class _Recorder:
    """An agent listener recording every call with its arguments."""

    def __init__(self):
        self.calls = []

    def on_state(self, agent, state, sequence):
        self.calls.append(("on_state", agent, state, sequence))

    def on_iteration(self, agent, stats):
        self.calls.append(("on_iteration", agent, stats))


def test_listeners_get_the_agent_the_state_and_the_sequence(agent):
    kept, removed = _Recorder(), _Recorder()
    agent.add_listener(kept)
    agent.add_listener(removed)
    agent.remove_listener(removed)
    expected = []
    for change in (lambda: agent.set_state(qvel=[0.1, 0.0]), agent.step,
                   lambda: agent.update(cost_weights={"Control": 1.0}), agent.reset):
        change()
        expected.append(("on_state", agent, agent.state, agent.sequence))
    stats = agent.planner_step()
    expected.append(("on_iteration", agent, stats))
    assert len(kept.calls) == len(expected) and removed.calls == []
    for got, want in zip(kept.calls, expected):
        assert got[0] == want[0] and got[1] is agent and got[2] is want[2] and got[3:] == want[3:]


def test_a_fresh_agent_has_had_one_state_change():
    assert Agent(make_task(point_xml()), nthread=0).sequence == 1  # the initial reset


def test_a_failing_listener_is_logged_by_class_and_method(agent, caplog):
    agent.add_listener(Broken())
    agent.set_state(qvel=[0.2, 0.0])
    agent.planner_step()
    messages = [r.getMessage() for r in caplog.records]
    assert "agent listener Broken.on_state failed" in messages
    assert "agent listener Broken.on_iteration failed" in messages


def _exactly(message):
    """A ``pytest.raises`` pattern matching ``message`` and nothing more."""
    return "^" + re.escape(message) + "$"


def test_unknown_setting_message_lists_what_overrides_take():
    from recede.server.engine.planners import settings_by_prefix

    prefixes = ", ".join(f"{prefix}_*" for prefix in settings_by_prefix())
    assert prefixes.startswith("sampling_*, gradient_*, ilqg_*")
    with pytest.raises(InvalidArgumentError, match=_exactly(
            "unknown setting 'cem_elites': overrides take agent_*, task_risk or a planner's "
            f"settings ({prefixes})")):
        Agent(make_task(point_xml()), nthread=0, settings={"cem_elites": 3})


def test_a_setting_without_a_number_is_invalid():
    with pytest.raises(InvalidArgumentError, match="setting 'task_risk' takes one finite"):
        Agent(make_task(point_xml()), nthread=0, settings={"task_risk": None})


@pytest.mark.parametrize("call,error,message", [
    ({"state": {"a": 1, "b": 2}}, InvalidArgumentError, "state: unknown field(s) a, b"),
    ({"mocap": {"x": ([0, 0, 0], None)}}, NotFoundError,
     "mocap body 'x' not found; available: goal"),
    ({"mocap": {"goal": ([0, 0], None)}}, InvalidArgumentError,
     "mocap['goal'].pos: expected 3 values (shape (3,)), got shape (2,)"),
    ({"mocap": {"goal": (None, [1, 0, 0])}}, InvalidArgumentError,
     "mocap['goal'].quat: expected 4 values (shape (4,)), got shape (3,)"),
    ({"state": {"mocap_quat": [[0, 0, 0, 0]]}}, InvalidArgumentError,
     "mocap_quat: quaternions must be non-zero"),
    ({"state": {"userdata": "ab"}}, InvalidArgumentError, "userdata: expected numbers, got str"),
    ({"state": {"mocap_pos": [[0.0], [0.1], [0.2]]}}, InvalidArgumentError,
     "mocap_pos: expected 3 values (shape (1, 3)), got shape (3, 1)"),
])
def test_update_error_messages(agent, call, error, message):
    before = agent.state
    with pytest.raises(error, match=_exactly(message)):
        agent.update(**call)
    _same_state(agent.state, before)


def test_averaging_bound_message_names_the_bound(agent):
    with pytest.raises(InvalidArgumentError, match=_exactly(
            "averaging_duration: at most 1000 s (100000 plant steps), got 2000.0")):
        agent.get_action(averaging_duration=2000.0)


def test_update_accepts_every_state_field(agent):
    state = agent.update(state={"time": 1.5, "qpos": [0.1, 0.2], "qvel": [0.3, 0.4], "act": [],
                                "mocap_pos": [[0.0, 0.1, 0.2]], "mocap_quat": [[0, 2, 0, 0]],
                                "userdata": [7, 8]})
    assert state.time == 1.5
    np.testing.assert_array_equal(state.qvel, [0.3, 0.4])
    np.testing.assert_array_equal(state.mocap_pos, [[0.0, 0.1, 0.2]])
    np.testing.assert_array_equal(state.mocap_quat, [[0, 1, 0, 0]])
    np.testing.assert_array_equal(state.userdata, [7, 8])


def test_update_moves_only_the_named_mocap_body():
    xml = point_xml().replace(
        '<body name="goal" mocap="true"',
        '<body name="other" mocap="true" pos="-0.3 0 0.1"><geom type="sphere" size="0.01"/>'
        '</body><body name="goal" mocap="true"')
    agent = Agent(make_task(xml), nthread=0)
    before = agent.state.mocap_pos.copy()
    state = agent.update(mocap={"goal": ([0.4, 0.4, 0.4], [0, 1, 0, 0])})
    goal = agent.model.body_mocapid[mujoco.mj_name2id(agent.model, mujoco.mjtObj.mjOBJ_BODY,
                                                      "goal")]
    np.testing.assert_array_equal(state.mocap_pos[goal], [0.4, 0.4, 0.4])
    np.testing.assert_array_equal(state.mocap_pos[1 - goal], before[1 - goal])
    np.testing.assert_array_equal(state.mocap_quat[1 - goal], [1, 0, 0, 0])


def test_task_risk_setting_keeps_default_weights_and_parameters():
    agent = Agent(make_task(point_xml(custom=PARAMS)), nthread=0, settings={"task_risk": 0.5})
    assert agent.cost_weights == {"Position": 10.0, "Control": 0.1}
    assert agent.task_parameters() == {"Goal": 0.5, "Gait": "Trot"}
    agent.set_cost_weights({"Control": 1.0}, reset_to_defaults=True)
    assert agent.config.risk == 0.5  # resetting weights keeps the risk


def test_set_cost_weights_keeps_the_other_weights_by_default(agent):
    agent.set_cost_weights({"Position": 3.0})
    agent.set_cost_weights({"Control": 0.5})
    assert agent.cost_weights == {"Position": 3.0, "Control": 0.5}


def test_agent_integrator_zero_is_applied_to_the_planning_model():
    xml = point_xml().replace('<option timestep="0.01">', '<option timestep="0.01" '
                              'integrator="RK4">')
    euler = Agent(make_task(xml), nthread=0, settings={"agent_integrator": 0})
    assert euler.planning_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert euler.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    kept = Agent(make_task(xml), nthread=0)  # -1 keeps the model's
    assert kept.planning_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4


class _StubPolicy:
    """A policy recording every ``action`` call; its action depends on the time and state."""

    def __init__(self, uses_state):
        self.uses_state = uses_state
        self.calls = []

    def action(self, t, state=None):
        self.calls.append((t, state))
        x = 0.0 if state is None else state.qpos[0]
        return np.array([np.clip(0.5 - 3.0 * x, -1, 1), np.clip(10.0 * t, -2, 2)])

    def actions(self, times):
        return np.zeros((len(times), 2))


@pytest.mark.parametrize("uses_state", [True, False])
def test_step_passes_the_state_only_to_feedback_policies(agent, uses_state):
    stub = _StubPolicy(uses_state)
    agent.planner._adopt(stub)
    agent.set_state(time=0.1, qpos=[0.2, 0.0])
    before = agent.state
    agent.step()
    ((t, state),) = stub.calls
    assert t == before.time
    if uses_state:
        _same_state(state, before)
    else:
        assert state is None


def test_feedback_averaging_is_the_exact_closed_loop_mean(agent):
    stub = _StubPolicy(True)
    agent.planner._adopt(stub)
    start = agent.set_state(time=0.1, qpos=[0.2, 0.0])
    steps = 5
    data = mujoco.MjData(agent.model)
    start.to_data(data)
    times, actions = [], []
    for _ in range(steps):
        times.append(data.time)
        a = _StubPolicy(True).action(data.time, State.from_data(data))
        actions.append(a)
        data.ctrl[:] = a
        mujoco.mj_step(agent.model, data)
    averaged = agent.get_action(averaging_duration=steps * agent.model.opt.timestep)
    assert [t for t, _ in stub.calls] == times
    np.testing.assert_array_equal(averaged, np.sum(actions, axis=0) / steps)


def test_averaging_over_one_step_or_less_is_the_action_itself(agent):
    agent.planner_step()
    dt = agent.model.opt.timestep
    plain = agent.get_action()
    for duration in (dt, 0.5 * dt):
        np.testing.assert_array_equal(agent.get_action(averaging_duration=duration), plain)
    long = agent.get_action(averaging_duration=1.0)  # 100 plant steps
    np.testing.assert_allclose(long, agent.planner.policy.actions(np.arange(100) * dt).mean(0),
                               rtol=1e-12)
    assert not np.array_equal(long, plain)


class _Fake:
    """Stands in for the ``time`` module in the agent: a clock that never moves."""

    now = 1000.0

    @staticmethod
    def perf_counter():
        return _Fake.now


def test_background_thread_rate_and_error(agent, monkeypatch):
    # The rate read on the planning thread after an iteration, the thread's name and kind, and
    # the error that ends it; on a frozen clock, so no wall-clock window is involved.
    from recede.server.engine import background as agent_module

    monkeypatch.setattr(agent_module, "time", _Fake)
    seen, started = [], threading.Event()

    class Probe(_IterationCounter):
        def on_iteration(self, agent, stats):
            # The first iteration may end before start_planning has returned: wait for it.
            assert started.wait(_BACKGROUND_DEADLINE_S), "start_planning did not return"
            thread = threading.current_thread()
            seen.append((agent.iterations_per_second, thread.name, thread.daemon,
                         agent._background.error))
            super().on_iteration(agent, stats)

    probe = Probe(2)
    agent.add_listener(probe)
    agent.start_planning()
    started.set()
    try:
        assert probe.reached.wait(_BACKGROUND_DEADLINE_S)
    finally:
        agent.stop_planning()
    rate, name, daemon, error = seen[1]
    assert (rate, daemon, error) == (1.0, True, None) and name.startswith("recede-planner-")


@pytest.mark.parametrize("count", [1000, 1501])
def test_background_failure_is_logged_and_ends_planning(agent, monkeypatch, caplog, count):
    # Iterations in one frozen instant (any number of them all count: nothing within the last
    # second is dropped), then one that raises: the thread ends, says why in the log, keeps the
    # error, and the agent no longer reports that it plans.
    from recede.server.engine import background as agent_module

    monkeypatch.setattr(agent_module, "time", _Fake)
    calls, failure = [0], RuntimeError("planner failed")

    def planner_step():
        calls[0] += 1
        if calls[0] > count:
            raise failure

    monkeypatch.setattr(agent, "planner_step", planner_step)
    agent.start_planning()
    background = agent._background
    assert background.join(_BACKGROUND_DEADLINE_S)
    try:
        assert background.error is failure and background.rate() == float(count)
        assert not agent.planning
        assert "background planning stopped: an iteration failed" in caplog.text
        assert "planner failed" in caplog.text
        # Planning can be started again.
        monkeypatch.setattr(agent, "planner_step", lambda: None)
        agent.start_planning()
        assert agent.planning and agent._background is not background
    finally:
        agent.stop_planning()
    assert not agent.planning
