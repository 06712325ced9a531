"""Planner conformance over every registered planner, and predictive sampling specifics."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import PointTask, make_task, point_xml

from recede.protocol.policy import FeedbackPolicy
from recede.server.engine.agent import Agent
from recede.server.engine.cost import evaluate
from recede.server.engine.errors import NotFoundError
from recede.server.engine.planners import PLANNERS, SamplingPlanner, planner_class
from recede.server.engine.planners.base import line_search_steps, trace_columns
from recede.server.engine.spec import TraceSensor

NAMES = sorted(PLANNERS)
DERIVATIVE_PLANNERS = [name for name in NAMES if PLANNERS[name].differentiable]


def _agent(planner, seed=0, task=None, **settings):
    return Agent(task or make_task(point_xml()), planner=planner, seed=seed, nthread=0,
                 settings=settings or None)


@pytest.mark.parametrize("planner", NAMES)
def test_same_seed_same_plan(planner):
    plans = []
    for _ in range(2):
        agent = _agent(planner, seed=7)
        for _ in range(3):
            agent.planner_step()
        plans.append((agent.get_action(), agent.best_trajectory().states, agent.stats.best_return))
    np.testing.assert_array_equal(plans[0][0], plans[1][0])
    np.testing.assert_array_equal(plans[0][1], plans[1][1])
    assert plans[0][2] == plans[1][2]
    if PLANNERS[planner].stochastic:  # the seed matters only to planners that sample
        other = _agent(planner, seed=8)
        for _ in range(3):
            other.planner_step()
        assert not np.array_equal(other.get_action(), plans[0][0])


NOISY = {
    "sampling": {"sampling_exploration": 5.0},
    "cross_entropy": {"cross_entropy_exploration": 5.0, "cross_entropy_std_min": 5.0},
    "mppi": {"mppi_exploration": 5.0},
    "sample_gradient": {"sample_gradient_exploration": 5.0},
    "robust_sampling": {"sampling_exploration": 5.0},
}


@pytest.mark.parametrize("planner", NAMES)
def test_actions_within_ctrlrange(planner):
    # Noise far beyond the range, for the planners that sample.
    noisy = NOISY.get(planner, {})
    agent = _agent(planner, **noisy)
    lo, hi = agent.model.actuator_ctrlrange.T
    for _ in range(5):
        agent.planner_step()
        for t in np.linspace(agent.state.time - 1, agent.state.time + 2, 31):
            a = agent.get_action(time=t)
            assert np.all(a >= lo) and np.all(a <= hi)
    traj = agent.best_trajectory()
    assert np.all(traj.actions >= lo) and np.all(traj.actions <= hi)


@pytest.mark.parametrize("planner", NAMES)
def test_previous_policy_action_is_bit_identical(planner):
    agent = _agent(planner)
    agent.planner_step()
    before = [agent.get_action(time=t) for t in (0.0, 0.05, 0.13)]
    agent.planner_step()
    after_prev = [agent.get_action(time=t, use_previous_policy=True) for t in (0.0, 0.05, 0.13)]
    for a, b in zip(before, after_prev, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("planner", NAMES)
def test_interface_and_trajectory_shapes(planner):
    agent = _agent(planner)
    assert agent.best_trajectory() is None
    stats = agent.planner_step()
    assert stats.iteration == 1 and np.isfinite(stats.best_return)
    traj = agent.best_trajectory()
    T, m = agent.settings.horizon_steps, agent.model
    assert traj.times.shape == (T,) and traj.states.shape == (T, m.nq + m.nv + m.na)
    assert traj.actions.shape == (T - 1, m.nu) and traj.costs.shape == (T,)
    assert traj.traces.shape == (T, 1, 3)
    assert traj.total_return == pytest.approx(traj.costs.mean())
    np.testing.assert_allclose(traj.times, np.arange(T) * agent.settings.timestep, atol=1e-12)


@pytest.mark.parametrize("planner", NAMES)
def test_failed_rollouts_are_handled(planner):
    class Explodes(PointTask):
        """Non-finite residuals for any rollout that pushes x beyond 0.1 (the goal wants more)."""

        def residual(self, rollout, params):
            r = super().residual(rollout, params)
            r[rollout.ctrl[..., 0].max(axis=1) > 0.1] = np.nan
            return r

    agent = _agent(planner, task=make_task(point_xml(), Explodes))
    for _ in range(5):
        stats = agent.planner_step()
        assert np.isfinite(stats.best_return)
    assert stats.failed > 0
    assert np.all(agent.best_trajectory().actions[:, 0] <= 0.1)


@pytest.mark.parametrize("planner", NAMES)
def test_all_rollouts_failing_keeps_the_plan(planner):
    class AlwaysNaN(PointTask):
        def residual(self, rollout, params):
            return np.full(rollout.shape + (4,), np.nan)

    agent = _agent(planner, task=make_task(point_xml(), AlwaysNaN))
    stats = agent.planner_step()
    assert stats.failed == stats.rollouts and not np.isfinite(stats.best_return)
    assert stats.improvement == 0.0  # inf - inf is no improvement (and never NaN)
    assert stats.winner == 0 and stats.iteration == 1
    assert 0.0 <= stats.rollout_seconds <= stats.total_seconds
    assert set(stats.phases) <= PHASES[planner]
    assert agent.best_trajectory() is None
    np.testing.assert_array_equal(agent.get_action(), [0.0, 0.0])


def test_sampling_never_gets_worse_at_a_fixed_state():
    # Candidate 0 is the nominal (the last winner resampled): with state and cost fixed, the best
    # return can only go down.
    agent = _agent("sampling")
    returns = [agent.planner_step().best_return for _ in range(20)]
    assert all(b <= a + 1e-12 for a, b in zip(returns[:-1], returns[1:], strict=True))
    assert returns[-1] < returns[0]


def test_sampling_noise_scales_with_half_the_control_range():
    # Control ranges are [-1, 1] and [-2, 2]: std = exploration * (hi - lo) / 2 = 0.1 and 0.2.
    agent = _agent("sampling", sampling_trajectories=4000, sampling_exploration=0.1)
    nominal = np.full((agent.planner.settings.spline_points, 2), 0.05)
    values = agent.planner.sample_candidates(nominal)
    assert values.shape == (4000, 4, 2)
    np.testing.assert_array_equal(values[0], nominal)
    # 16000 draws per actuator: the sample std is within 2 % of the true one (4 sigma).
    np.testing.assert_allclose((values[1:] - nominal).std(axis=(0, 1)), [0.1, 0.2], rtol=0.02)


def test_sampling_second_exploration_value():
    agent = _agent("sampling", sampling_trajectories=4000, sampling_exploration=[0.01, 0.5])
    values = agent.planner.sample_candidates(np.zeros((4, 2)))
    wide = np.abs(values[1:, :, 0]).max(axis=1) > 0.1  # 10 sigma of the narrow noise
    # About 20 % of candidates use the second value (4 sigma band for n = 4000).
    assert 0.17 < wide.mean() < 0.23
    # Wide noise is clamped to the range.
    assert np.all(np.abs(values[..., 0]) <= 1.0)


def test_planner_lookup():
    assert planner_class("Sampling") is SamplingPlanner and planner_class(0) is SamplingPlanner
    assert planner_class("iLQG") is PLANNERS["ilqg"] and planner_class(2) is PLANNERS["ilqg"]
    assert planner_class(4) is PLANNERS["robust_sampling"]
    with pytest.raises(NotFoundError, match=r"planner index '8 \(\?\)' not found; available: 0"):
        planner_class(8)
    assert planner_class("MPPI") is PLANNERS["mppi"] and planner_class(7) is PLANNERS["mppi"]
    with pytest.raises(NotFoundError,
                       match=f"planner 'cem' not found; available: {', '.join(PLANNERS)}$"):
        planner_class("cem")


@pytest.mark.parametrize("planner", DERIVATIVE_PLANNERS)
def test_derivative_planners_reach_the_goal_from_rest(planner):
    # MJPC's acceptance case: from rest, within about a centimetre of the goal in tens of
    # iterations. Here 50 iterations, one per 0.04 s of plant time (4 plant steps), 2 s in all;
    # both planners settle within 2 mm over the last 10 (seen when this test was written).
    agent = Agent(make_task(point_xml()), planner=planner)
    goal = agent.state.mocap_pos[0, :2]
    distances = []
    for _ in range(50):
        agent.planner_step()
        for _ in range(4):
            agent.step()
        distances.append(np.linalg.norm(agent.state.qpos - goal))
    assert max(distances[-10:]) < 0.01


# Settings that leave a planner few candidates, so the only non-nominal step it tries is often
# worse than the nominal (iLQG with one rollout tries the full step alone; the gradient planner
# tries alpha = 1 and alpha = 0). A planner that published a worse candidate shows up here.
FEW_CANDIDATES = {
    "sampling": {"sampling_trajectories": 2},
    "gradient": {"gradient_trajectories": 2},
    "ilqg": {"ilqg_num_rollouts": 1},
    "cross_entropy": {"cross_entropy_trajectories": 2},
    "mppi": {"mppi_trajectories": 2},
    "sample_gradient": {"sample_gradient_samples": 2},
    "ilqs": {"sampling_trajectories": 2, "ilqg_num_rollouts": 1},
    "robust_sampling": {"sampling_trajectories": 4, "robust_repetitions": 2},
}


@pytest.mark.parametrize("task", ["particle", "acrobot"])
@pytest.mark.parametrize("planner", NAMES)
def test_published_return_never_exceeds_the_nominal(planner, task):
    assert set(FEW_CANDIDATES) == set(PLANNERS), "add the new planner to FEW_CANDIDATES"
    for settings in (None, FEW_CANDIDATES[planner]):
        agent = Agent(task, planner=planner, seed=3, nthread=0, settings=settings)
        kept_nominal = 0
        for _ in range(20):
            stats = agent.planner_step()
            assert np.isfinite(stats.nominal_return)
            assert stats.best_return <= stats.nominal_return, (settings, stats)
            assert stats.improvement == stats.nominal_return - stats.best_return
            traj = agent.best_trajectory()
            assert traj.total_return == stats.best_return
            kept_nominal += stats.best_return == stats.nominal_return
            for _ in range(3):
                agent.step()  # a moving start state: the nominal is a resampled plan
    if planner == "ilqg" and task == "acrobot":
        # The full iLQG step alone is sometimes worse on the acrobot: the case this test is for.
        assert kept_nominal > 0


@pytest.mark.parametrize("planner", NAMES)
def test_published_trajectory_is_the_plans_rollout(planner):
    # Oracle: a plain mj_step loop from the start state with the trajectory's actions reproduces
    # the trajectory's states, and the task scores it to the published return.
    import mujoco

    agent = _agent(planner)
    for _ in range(3):
        agent.planner_step()
    traj = agent.best_trajectory()
    model = agent.planning_model
    data = mujoco.MjData(model)
    start = agent.state
    data.time, data.qpos[:], data.qvel[:] = start.time, start.qpos, start.qvel
    data.mocap_pos[:], data.mocap_quat[:] = start.mocap_pos, start.mocap_quat
    nq, nv = model.nq, model.nv
    states = [np.concatenate([data.qpos, data.qvel, data.act])]
    for u in traj.actions:
        data.ctrl[:] = u
        mujoco.mj_step(model, data)
        states.append(np.concatenate([data.qpos, data.qvel, data.act]))
    np.testing.assert_allclose(np.array(states), traj.states, rtol=0, atol=1e-12)
    assert traj.states.shape[1] == nq + nv + model.na


def test_line_search_steps():
    np.testing.assert_array_equal(line_search_steps(1, 1e-3), [1.0])
    np.testing.assert_array_equal(line_search_steps(2, 1e-3), [1.0, 0.0])
    np.testing.assert_allclose(line_search_steps(4, 1e-3), [1.0, 10**-1.5, 1e-3, 0.0], rtol=1e-14)


def test_trace_columns_are_the_sensors_xyz():
    traces = [TraceSensor("trace0", 4), TraceSensor("trace1", 10)]
    assert trace_columns(traces) == [4, 5, 6, 10, 11, 12]


def test_problem_duration_spans_the_knots():
    agent = _agent("sampling")
    p = agent.planner.problem
    assert p.duration == (p.horizon_steps - 1) * p.timestep
    assert p.timestep == agent.planning_model.opt.timestep


@pytest.mark.parametrize("planner", NAMES)
def test_candidate_traces_are_the_last_iterations_rollouts(planner):
    agent = _agent(planner)
    T = agent.settings.horizon_steps
    assert agent.planner.candidate_traces().shape == (0, T, 1, 3)  # before any iteration
    agent.planner_step()
    traces = agent.planner.candidate_traces()
    K = traces.shape[0]
    assert K >= 1 and traces.shape == (K, T, 1, 3)
    # The best plan is one of the candidates (every planner publishes a rolled-out candidate),
    # and the trace is the trace sensor's reading along it.
    best = agent.best_trajectory().traces
    assert min(np.abs(traces[k] - best).max() for k in range(K)) == 0.0
    column = agent.task.spec.traces[0].adr
    rollout = agent.planner._candidates
    np.testing.assert_array_equal(traces[..., 0, :], rollout.sensordata[:, :, column:column + 3])


# Rollouts of a first iteration (from the initial open-loop plan).
ROLLOUTS = {
    "sampling": lambda s: s.trajectories,
    "gradient": lambda s: 1 + s.trajectories + s.newton_steps,  # and the Gauss-Newton steps
    "ilqg": lambda s: 1 + s.num_rollouts,
    # The averaging planners roll their new plan out once more.
    "cross_entropy": lambda s: s.trajectories + 1,
    "mppi": lambda s: s.trajectories + 1,
    "sample_gradient": lambda s: s.samples,
    # Sampling improved (from rest, the first iteration), so iLQG did not run.
    "ilqs": lambda s: s.sampling.trajectories,
    # From rest every candidate improves on the nominal: the n best are re-ranked on K copies.
    "robust_sampling": lambda s: s.trajectories + s.reranked * s.repetitions * (s.reranked > 1),
}
PHASES = {
    "sampling": {"rollout"},
    "gradient": {"nominal", "derivatives", "derivatives.transition", "linesearch"},
    "ilqg": {"nominal", "derivatives", "backward", "linesearch", "derivatives.transition",
             "derivatives.residual", "derivatives.cost"},
    "cross_entropy": {"rollout", "plan_rollout"},
    "mppi": {"rollout", "plan_rollout"},
    "sample_gradient": {"rollout"},
    "robust_sampling": {"rollout"},
    "ilqs": {"convert", "sampling.rollout", "ilqg.nominal", "ilqg.derivatives", "ilqg.backward",
             "ilqg.linesearch", "ilqg.derivatives.transition", "ilqg.derivatives.residual",
             "ilqg.derivatives.cost"},
}
# A first iteration's phases where they depend on the outcome: from rest, iLQS's sampling
# improves, so iLQG does not run.
FIRST_PHASES = {"ilqs": {"sampling.rollout"}}


@pytest.mark.parametrize("planner", NAMES)
def test_iteration_statistics(planner):
    agent = _agent(planner)
    before = time.perf_counter()
    stats = agent.planner_step()
    elapsed = time.perf_counter() - before
    assert isinstance(stats.winner, int) and stats.winner >= 0
    assert 0.0 <= stats.rollout_seconds <= stats.total_seconds <= elapsed
    assert all(0.0 <= v <= stats.total_seconds for v in stats.phases.values())
    assert stats.rollouts == ROLLOUTS[planner](agent.planner.settings)
    # Phase names are part of the API (GetPlannerStats, the stats stream).
    assert set(stats.phases) == FIRST_PHASES.get(planner, PHASES[planner])
    assert stats.rollouts >= 1 and stats.failed == 0
    traj = agent.best_trajectory()
    np.testing.assert_array_equal(traj.term_values.shape, (len(traj.times), 2))
    # Term values are the task's: the weighted sum per knot is the risk-neutral stage cost.
    np.testing.assert_allclose(traj.term_values @ agent.config.weights, traj.costs, rtol=1e-12)


@pytest.mark.parametrize("planner", NAMES)
def test_reset_holds_the_home_keyframe_action(planner):
    xml = point_xml().replace('<key name="home" qpos="0.05 -0.05"/>',
                              '<key name="home" qpos="0.05 -0.05" ctrl="0.3 -0.4"/>')
    agent = Agent(make_task(xml), planner=planner, nthread=0)
    np.testing.assert_array_equal(agent.get_action(), [0.3, -0.4])
    np.testing.assert_array_equal(agent.get_action(time=5.0), [0.3, -0.4])


def test_sampling_nominal_return_is_the_resampled_plan():
    # Oracle: the previous plan resampled at the new start time and rolled out by the engine.
    agent = _agent("sampling")
    agent.planner_step()
    for _ in range(3):
        agent.step()
    planner, p = agent.planner, agent.planner.problem
    nodes = agent.state.time + planner._knots.node_offsets
    actions = planner._knots.actions(planner.policy.actions(nodes)[None])
    rollout, failed = p.engine.rollout(agent.state, actions)
    config = agent.config
    expected = evaluate(p.task.spec.terms, config.weights, config.risk,
                        p.task.residuals(rollout, config.params), failed).returns[0]
    assert agent.planner_step().nominal_return == expected


def test_sampling_with_no_exploration_keeps_the_nominal():
    agent = _agent("sampling", sampling_exploration=0.0)
    for _ in range(3):
        stats = agent.planner_step()
        assert stats.winner == 0 and stats.best_return == stats.nominal_return


def test_sampling_zero_second_exploration_is_no_second_exploration():
    # (0.1, 0) means "no second value": the draws must be exactly those of (0.1,).
    one = _agent("sampling", seed=4, sampling_exploration=0.1)
    two = _agent("sampling", seed=4, sampling_exploration=[0.1, 0.0])
    nominal = np.full((one.planner.settings.spline_points, 2), 0.05)
    np.testing.assert_array_equal(one.planner.sample_candidates(nominal),
                                  two.planner.sample_candidates(nominal))


def test_sampling_second_exploration_scales_with_each_range():
    # Ranges [-1, 1] and [-2, 2]: the narrow candidates' std is 0.01 and 0.02 per actuator.
    agent = _agent("sampling", sampling_trajectories=4000, sampling_exploration=[0.01, 0.5])
    values = agent.planner.sample_candidates(np.zeros((4, 2)))[1:]
    narrow = np.abs(values[:, :, 0]).max(axis=1) < 0.1
    # About 3200 narrow candidates x 4 nodes: the sample std is within 3 % (about 5 sigma).
    np.testing.assert_allclose(values[narrow].std(axis=(0, 1)), [0.01, 0.02], rtol=0.03)


@pytest.mark.parametrize("planner", NAMES)
def test_planners_score_with_the_task_parameters(planner):
    class Target(PointTask):
        """The goal's x comes from the parameter Goal, not the mocap body."""

        def residual(self, rollout, params):
            r = super().residual(rollout, params)
            r[..., 0] = rollout.qpos[..., 0] - params["Goal"]
            return r

    xml = point_xml(custom='<numeric name="residual_Goal" data="0.3 -1 1"/>')
    agent = _agent(planner, task=make_task(xml, Target))
    agent.set_task_parameters({"Goal": -0.4})
    stats = agent.planner_step()
    traj = agent.best_trajectory()
    rollout, failed = agent.planner.problem.engine.rollout(agent.state, np.concatenate(
        [traj.actions, traj.actions[-1:]])[None])
    residual = agent.task.residuals(rollout, agent.config.params)
    assert np.all(residual[0, :, 0] == rollout.qpos[0, :, 0] + 0.4)
    expected = evaluate(agent.task.spec.terms, agent.config.weights, 0.0, residual, failed)
    assert stats.best_return == pytest.approx(float(expected.returns[0]), rel=1e-12)


def test_gradient_step_moves_a_node_by_half_its_range():
    # The direction is scaled so that at alpha = 1 the largest node change, relative to its
    # actuator's half range, is exactly 1 (ranges [-1, 1] and [-2, 2]). The plan starts at the
    # lower bounds' midpoints and the goal pulls the actions up, so that step is not clipped.
    xml = point_xml().replace('<key name="home" qpos="0.05 -0.05"/>',
                              '<key name="home" qpos="0.05 -0.05" ctrl="-0.5 -1"/>')
    agent = Agent(make_task(xml), planner="gradient", nthread=0,
                  settings={"gradient_trajectories": 2, "gradient_newton_steps": 0})
    stats = agent.planner_step()
    assert stats.winner == 0  # the full step improved on the initial plan
    change = agent.planner.policy.values - np.array([-0.5, -1.0])
    half_range = 0.5 * (agent.planner.problem.ctrl_upper - agent.planner.problem.ctrl_lower)
    assert np.abs(change / half_range).max() == pytest.approx(1.0, rel=1e-12)
    assert np.all(agent.planner.policy.values < agent.planner.problem.ctrl_upper)  # unclipped


@pytest.mark.parametrize("planner", DERIVATIVE_PLANNERS)
def test_plans_stay_within_the_control_range(planner):
    # Node values (not only the clamped actions read from them) stay in range: a node beyond a
    # bound would bend the interpolation between nodes.
    agent = _agent(planner)
    agent.set_state(qpos=[0.9, -0.9])
    agent.set_cost_weights({"Control": 0.0})  # far goal, free actions: the bounds bind
    lo, hi = agent.planner.problem.ctrl_lower, agent.planner.problem.ctrl_upper
    for _ in range(5):
        agent.planner_step()
        policy = agent.planner.policy
        nodes = policy.nominal.values if isinstance(policy, FeedbackPolicy) else policy.values
        assert np.all(nodes >= lo) and np.all(nodes <= hi)
    assert np.any(np.isclose(nodes, lo) | np.isclose(nodes, hi))


@pytest.mark.parametrize("planner", DERIVATIVE_PLANNERS)
def test_derivative_planners_without_a_gradient_keep_the_plan(planner):
    # All weights zero: the return is 0 everywhere, so there is nothing to descend.
    agent = _agent(planner)
    agent.set_cost_weights({"Position": 0.0, "Control": 0.0})
    for _ in range(3):
        stats = agent.planner_step()
        assert stats.best_return == stats.nominal_return == 0.0 and stats.improvement == 0.0
        assert stats.winner == 0 and stats.failed == 0
        assert 0.0 <= stats.rollout_seconds <= stats.total_seconds
        np.testing.assert_array_equal(agent.get_action(), [0.0, 0.0])
    if planner == "gradient":
        assert stats.rollouts == 1 and set(stats.phases) == {"nominal", "derivatives",
                                                             "derivatives.transition"}
