"""iLQG: the feedback policy's formula, and closed-loop reaching on the particle."""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest
from conftest import make_task, point_xml
from test_derivatives import ARM_XML, ArmTask

from recede.server.engine.agent import Agent
from recede.server.engine.cost import evaluate
from recede.server.engine.planners.base import line_search_steps
from recede.server.engine.planners.ilqg import FeedbackPolicy, regularization_factor
from recede.server.engine.riccati import Regularization, backward_pass
from recede.server.engine.spline import Interpolation
from recede.server.engine.state import State
from recede.server.engine.tangent import DofPerturbation
from recede.server.tools.demo import run_closed_loop


def test_feedback_policy_action_formula():
    times = 1.0 + 0.1 * np.arange(4)
    model, policy, (qpos, qvel, act, actions, gains) = _arm_policy(times, 0, 0.3, 0.5)
    rng = np.random.default_rng(100)
    lo, hi = model.actuator_ctrlrange.T
    # At a knot time the references are the knot's values exactly.
    state_q = qpos[1].copy()
    mujoco.mj_integratePos(model, state_q, rng.normal(size=model.nv) * 0.05, 1.0)
    state = State(times[1], state_q, qvel[1] + 0.1, act[1] - 0.2, np.zeros((1, 3)),
                  np.array([[1.0, 0, 0, 0]]), np.zeros(0))
    dq = np.empty(model.nv)
    mujoco.mj_differentiatePos(model, dq, 1.0, qpos[1], state_q)
    dx = np.concatenate([dq, np.full(model.nv, 0.1), np.full(model.na, -0.2)])
    expected = np.clip(actions[1] + gains[1] @ dx, lo, hi)
    np.testing.assert_allclose(policy.action(times[1], state), expected, atol=1e-12)
    # Without a state: the nominal (no feedback); between knots: linear interpolation.
    np.testing.assert_allclose(policy.action(times[1]), actions[1], atol=1e-15)
    np.testing.assert_allclose(policy.action(times[0] + 0.05), 0.5 * (actions[0] + actions[1]),
                               atol=1e-12)
    # Halfway, the reference state and gain are the knots' averages (quaternion renormalised).
    u, ref_q, ref_v, _, gain = (a[0] for a in policy.schedule(np.array([times[0] + 0.05])))
    np.testing.assert_allclose(ref_v, 0.5 * (qvel[0] + qvel[1]), atol=1e-12)
    np.testing.assert_allclose(gain, 0.5 * (gains[0] + gains[1]), atol=1e-12)
    assert np.linalg.norm(ref_q[:4]) == pytest.approx(1.0)


def test_ilqg_converges_at_a_fixed_state():
    # At a fixed state iLQG's return never rises and settles within 15 iterations, below what
    # 200 iterations of predictive sampling with 64 candidates reach on the same problem.
    agent = Agent(make_task(point_xml()), planner="ilqg")
    returns = [agent.planner_step().best_return for _ in range(15)]
    assert all(b <= a + 1e-9 for a, b in zip(returns, returns[1:]))
    assert returns[-1] == pytest.approx(returns[-2], rel=1e-6)
    sampling = Agent(make_task(point_xml()), settings={"sampling_trajectories": 64})
    for _ in range(200):
        sampled = sampling.planner_step().best_return
    assert returns[-1] < sampled


def test_ilqg_needs_a_differentiable_integrator():
    from recede.server.engine.errors import InvalidArgumentError

    with pytest.raises(InvalidArgumentError, match="agent_integrator"):
        Agent("cartpole", planner="ilqg", settings={"agent_integrator": 1})


@pytest.mark.slow
def test_ilqg_particle_demo_succeeds():
    result = run_closed_loop(Agent("particle", planner="ilqg"), duration=3.0)
    assert result.success.success, result.success.reason


def test_nominal_action_ignores_the_state_and_feedback_does_not():
    # MJPC's swimmer acceptance case: the averaged nominal action is the same before and after
    # a state change, and differs from the feedback action.
    agent = Agent("swimmer")
    agent.planner_step()
    before = agent.get_action(time=0.01, averaging_duration=0.2, nominal_action=True)
    agent.set_state(qpos=0.1 * np.ones(agent.model.nq))
    after = agent.get_action(time=0.01, averaging_duration=0.2, nominal_action=True)
    np.testing.assert_array_equal(before, after)
    feedback = agent.get_action(time=0.01, averaging_duration=0.2)
    assert not np.allclose(feedback, after)
    # One step with the previous policy acts on the state too (a feedback policy).
    agent.planner_step()
    state = agent.state
    assert agent.planner.previous_policy.uses_state
    np.testing.assert_array_equal(
        agent.get_action(use_previous_policy=True),
        agent.planner.previous_policy.action(state.time, state))


# -- regularisation schedule, policy interpolation, and one iteration against oracles ----------

# Oracle comparisons: a plain mj_step loop and the batched engine run the same arithmetic, so
# they agree to round-off; returns are compared relatively.
_STATE_TOL = 1e-9
_RETURN_RTOL = 1e-10


def test_regularization_schedule():
    # MJPC's ScaleRegularization: the rate compounds while the direction holds and restarts at
    # the factor when it turns; mu is clamped to [1e-6, 1e6]. Start: mu = 1, rate = 1.
    planner = Agent(make_task(point_xml()), planner="ilqg", nthread=0).planner
    assert (planner.regularization, planner._rate) == (1.0, 1.0)
    sequence = []
    for factor in (2.0, 2.0, 0.5, 0.5, 2.0, 4.0, 0.5):
        planner._scale_regularization(factor)
        sequence.append((planner.regularization, planner._rate))
    assert sequence == [(2.0, 2.0), (8.0, 4.0), (4.0, 0.5), (1.0, 0.25), (2.0, 2.0),
                        (16.0, 8.0), (8.0, 0.5)]
    for _ in range(30):
        planner._scale_regularization(2.0)
    assert planner.regularization == 1e6
    for _ in range(30):
        planner._scale_regularization(0.5)
    assert planner.regularization == 1e-6
    planner.reset()
    assert (planner.regularization, planner._rate) == (1.0, 1.0)


def _arm_policy(times, seed=1, spread=0.5, action_range=0.9):
    """A FeedbackPolicy on the arm (ball joint, then hinge and slide; one activation)."""
    task = make_task(ARM_XML, ArmTask)
    model = task.model
    rng = np.random.default_rng(seed)
    T, nx, nu = len(times), 2 * model.nv + model.na, model.nu
    qpos = np.empty((T, model.nq))
    for t in range(T):
        q = np.zeros(model.nq)
        q[0] = 1.0
        mujoco.mj_integratePos(model, q, rng.normal(size=model.nv) * spread, 1.0)
        qpos[t] = q
    qvel, act = rng.normal(size=(T, model.nv)), rng.normal(size=(T, model.na))
    actions = rng.uniform(-action_range, action_range, size=(T - 1, nu))
    gains = rng.normal(size=(T - 1, nu, nx))
    lo, hi = model.actuator_ctrlrange.T
    policy = FeedbackPolicy(DofPerturbation(model), times, qpos, qvel, act, actions, gains,
                            Interpolation.LINEAR, lo, hi)
    return model, policy, (qpos, qvel, act, actions, gains)


def test_feedback_policy_schedule_hand_values():
    # Knots at 1.0, 1.1, 1.2, 1.3; queried in one batch at hand-chosen (segment, weight) pairs,
    # including before the first knot and after the last (clamped to the ends).
    times = 1.0 + 0.1 * np.arange(4)
    model, policy, (qpos, qvel, act, actions, gains) = _arm_policy(times)
    query = np.array([0.9, 1.0, 1.03, 1.1, 1.17, 1.25, 1.3, 1.6])
    segment = [0, 0, 0, 1, 1, 2, 2, 2]
    weight = np.array([0.0, 0.0, 0.3, 0.0, 0.7, 0.5, 1.0, 1.0])
    # Gains sit on the three action knots (1.0, 1.1, 1.2) and hold the last past 1.2; so do
    # the nominal actions.
    gain_at = [(0, 1, 0.0), (0, 1, 0.0), (0, 1, 0.3), (1, 2, 0.0), (1, 2, 0.7), (2, 2, 0.0),
               (2, 2, 0.0), (2, 2, 0.0)]
    u, ref_q, ref_v, ref_a, gain = policy.schedule(query)
    for b, (i, s) in enumerate(zip(segment, weight)):
        lerp = lambda x, i=i, s=s: (1 - s) * x[i] + s * x[i + 1]  # noqa: E731
        quat = lerp(qpos)[:4]
        np.testing.assert_allclose(ref_q[b, :4], quat / np.linalg.norm(quat), atol=1e-12)
        np.testing.assert_allclose(ref_q[b, 4:], lerp(qpos)[4:], atol=1e-12)  # not renormalised
        np.testing.assert_allclose(ref_v[b], lerp(qvel), atol=1e-12)
        np.testing.assert_allclose(ref_a[b], lerp(act), atol=1e-12)
        j, j1, r = gain_at[b]
        np.testing.assert_allclose(gain[b], (1 - r) * gains[j] + r * gains[j1], atol=1e-12)
        np.testing.assert_allclose(u[b], np.clip((1 - r) * actions[j] + r * actions[j1], -1, 1),
                                   atol=1e-12)
    np.testing.assert_allclose(policy.actions(query), u, atol=0)
    # Feedback at one time for a batch of states, scaled per row: u + scale K dx, clamped.
    t = 1.17
    rng = np.random.default_rng(2)
    states_q = np.repeat(ref_q[4][None], 3, axis=0)
    for q in states_q:
        mujoco.mj_integratePos(model, q, rng.normal(size=model.nv) * 0.2, 1.0)
    states_v = ref_v[4] + rng.normal(size=(3, model.nv))
    states_a = ref_a[4] + rng.normal(size=(3, model.na))
    scale = np.array([1.0, 0.5, 0.0])
    out = policy.feedback_actions(t, states_q, states_v, states_a, scale)
    for b in range(3):
        dq = np.empty(model.nv)
        mujoco.mj_differentiatePos(model, dq, 1.0, ref_q[4], states_q[b])
        dx = np.concatenate([dq, states_v[b] - ref_v[4], states_a[b] - ref_a[4]])
        np.testing.assert_allclose(out[b], np.clip(u[4] + scale[b] * gain[4] @ dx, -1, 1),
                                   atol=1e-12)
    assert np.any(np.abs(out[:2]) == 1.0)  # the clamp was exercised


def test_feedback_policy_holds_float_read_only_copies():
    # Integer knot data become float64 arrays that cannot be written (the policy is immutable).
    tangent = DofPerturbation(make_task(point_xml()).model)
    times, qpos = [0, 1, 2], [[0, 0], [1, 0], [1, 1]]
    policy = FeedbackPolicy(tangent, times, qpos, qpos, np.zeros((3, 0), dtype=int),
                            [[0, 0], [1, 1]], np.ones((2, 2, 4), dtype=int),
                            Interpolation.LINEAR, np.array([-1.0, -2]), np.array([1.0, 2]))
    for a in (policy.times, policy.qpos, policy.qvel, policy.act, policy.gains):
        assert a.dtype == np.float64
        with pytest.raises(ValueError):
            a[...] = 0
    np.testing.assert_allclose(policy.schedule(np.array([0.5]))[1], [[0.5, 0.0]])


def _simulate(model, start, T, law):
    """Oracle closed loop: ``T - 1`` mj_steps from ``start``, ``ctrl = law(k, qpos, qvel, act)``.

    Returns:
        ``(actions (T-1, nu), qpos (T, nq))``.
    """
    data = mujoco.MjData(model)
    data.time, data.qpos[:], data.qvel[:], data.act[:] = (start.time, start.qpos, start.qvel,
                                                          start.act)
    data.mocap_pos[:], data.mocap_quat[:] = start.mocap_pos, start.mocap_quat
    data.userdata[:] = start.userdata
    actions, qpos = [], [data.qpos.copy()]
    for k in range(T - 1):
        data.ctrl[:] = law(k, data.qpos.copy(), data.qvel.copy(), data.act.copy())
        actions.append(data.ctrl.copy())
        mujoco.mj_step(model, data)
        qpos.append(data.qpos.copy())
    return np.array(actions), np.array(qpos)


def _score(agent, actions):
    """The task's total return of an open-loop action sequence from the agent's state."""
    p = agent.planner.problem
    rollout, failed = p.engine.rollout(agent.state, np.concatenate([actions, actions[-1:]])[None])
    residual = agent.task.residuals(rollout, agent.config.params)
    return float(evaluate(agent.task.spec.terms, agent.config.weights, agent.config.risk,
                          residual, failed).returns[0])


def _feedback_law(model, u, ref_q, ref_v, ref_a, gain, lo, hi):
    """``k -> clip(u[k] + K[k] (x - x_ref[k]))``, the state difference by mj_differentiatePos."""
    def law(k, q, v, a):
        dq = np.empty(model.nv)
        mujoco.mj_differentiatePos(model, dq, 1.0, ref_q[k], q)
        dx = np.concatenate([dq, v - ref_v[k], a - ref_a[k]])
        return np.clip(u[k] + gain[k] @ dx, lo, hi)
    return law


def _mjpc_regularization(mu, rate, improvement, step, dV):
    """MJPC's UpdateRegularization then ScaleRegularization, written out: ``(mu, rate)``."""
    expected = -(step * dV[0] + step * step * dV[1])
    surprise = min(max(improvement / expected, 0.0), 2.0) if expected > 0 else 0.0
    if not (improvement > 0 and step > 0):
        factor = 4.0
    elif surprise > 0.5 or step > 0.3:
        factor = 0.5
    elif surprise < 0.1 or step < 0.06:
        factor = 2.0
    else:
        return mu, rate
    rate = max(rate * factor, factor) if factor > 1 else min(rate * factor, factor)
    return min(max(mu * rate, 1e-6), 1e6), rate


def _arm_agent(**settings):
    agent = Agent(make_task(ARM_XML, ArmTask), planner="ilqg", nthread=0, settings=settings)
    q = np.array([0.9, 0.2, -0.3, 0.25])
    agent.set_state(qpos=np.concatenate([q / np.linalg.norm(q), [0.4, 0.05]]),
                    qvel=[0.3, -0.2, 0.1, 0.5, -0.4], act=[0.2])
    return agent


def _far_point_agent(**settings):
    # Far from the goal with free actions, so the bounds bind and action_limits matters.
    agent = Agent(make_task(point_xml()), planner="ilqg", nthread=0, settings=settings)
    agent.set_state(qpos=[0.9, -0.9])
    agent.set_cost_weights({"Control": 0.0})
    return agent


def _arm_agent_at_rest(**settings):
    return Agent(make_task(ARM_XML, ArmTask), planner="ilqg", nthread=0, settings=settings)


@pytest.mark.parametrize("make_agent, settings", [
    (_arm_agent_at_rest, {}),  # the full step overshoots here: a shorter step wins
    (_arm_agent, {}),
    (_arm_agent, {"ilqg_regularization_type": 1, "ilqg_representation": 2}),
    (_far_point_agent, {"ilqg_action_limits": 0, "ilqg_representation": 0}),
    (_far_point_agent, {"ilqg_regularization_type": 2, "ilqg_num_rollouts": 4}),
])
def test_first_iteration_matches_an_oracle(make_agent, settings):
    # From the initial (constant) plan: nominal = its open-loop rollout; derivatives and the
    # backward pass (mu = 1, the settings' regularisation and limits) along it; then N closed-loop
    # rollouts of u_nom + alpha k + K (x - x_nom) written out as an mj_step loop.
    agent = make_agent(**settings)
    planner, p, s = agent.planner, agent.planner.problem, agent.planner.settings
    model, start, T, N = p.model, agent.state, p.horizon_steps, s.num_rollouts
    lo, hi = p.ctrl_lower, p.ctrl_upper
    u0 = planner.policy.actions(start.time + np.arange(T) * p.timestep)
    nominal, _ = p.engine.rollout(start, u0[None])
    traj = nominal.row(0)
    ref_q, ref_v, ref_a = (np.array(x[0]) for x in (traj.qpos, traj.qvel, traj.act))
    u_nom = np.array(traj.ctrl[0, :-1])
    d = planner.derivatives.compute(traj, agent.config)
    bp = backward_pass(d.A, d.B, d.cost, u_nom, lo, hi, 1.0,
                       Regularization(s.regularization_type), bool(s.action_limits))
    nominal_return = _score(agent, u_nom)
    steps = line_search_steps(N, s.min_linesearch_step)
    candidates = [_simulate(model, start, T, _feedback_law(model, u_nom + a * bp.k, ref_q, ref_v,
                                                           ref_a, bp.K, lo, hi))
                  for a in steps]
    returns = np.array([_score(agent, actions) for actions, _ in candidates])
    w = int(np.argmin(returns))
    assert returns[w] <= nominal_return  # the alpha = 0 candidate is the nominal
    assert (w > 0) == (make_agent is _arm_agent_at_rest)

    stats = agent.planner_step()
    assert stats.nominal_return == pytest.approx(nominal_return, rel=_RETURN_RTOL)
    assert stats.best_return == pytest.approx(returns[w], rel=_RETURN_RTOL)
    assert (stats.winner, stats.rollouts, stats.failed) == (w, 1 + N, 0)
    assert stats.rollout_seconds == stats.phases["nominal"] + stats.phases["linesearch"]
    rollout = planner._candidates
    for b, (_, qpos) in enumerate(candidates):
        np.testing.assert_allclose(rollout.qpos[b], qpos, atol=_STATE_TOL)
    # The published policy: the winner's rollout as reference, the pass's gains.
    policy = planner.policy
    np.testing.assert_allclose(policy.nominal.values, candidates[w][0], atol=_STATE_TOL)
    np.testing.assert_allclose(policy.qpos, candidates[w][1], atol=_STATE_TOL)
    np.testing.assert_allclose(policy.gains, bp.K, atol=_STATE_TOL)
    assert policy.nominal.kind == Interpolation(s.representation)
    np.testing.assert_allclose(agent.best_trajectory().actions, candidates[w][0], atol=_STATE_TOL)
    mu, rate = _mjpc_regularization(1.0, 1.0, nominal_return - returns[w], steps[w], bp.expected)
    assert (planner.regularization, planner._rate) == pytest.approx((mu, rate), rel=1e-12)


def test_nominal_phase_resimulates_the_policy_with_scaled_feedback():
    # A hand policy whose knots are off the planning grid and whose gains track random
    # references: of the N re-simulated copies (feedback scaled by the line-search steps) the
    # best is not the first (full feedback), and its return is the iteration's nominal return.
    agent = _far_point_agent(ilqg_num_rollouts=4)
    p, s = agent.planner.problem, agent.planner.settings
    model, start, T, N, dt = p.model, agent.state, p.horizon_steps, s.num_rollouts, p.timestep
    lo, hi = p.ctrl_lower, p.ctrl_upper
    K = len(np.arange(T)) + 3
    times = start.time - 0.013 + 1.5 * dt * np.arange(K)
    rng = np.random.default_rng(3)
    qpos, qvel = rng.normal(size=(K, 2)) * 0.3, rng.normal(size=(K, 2))
    actions, gains = rng.uniform(-1, 1, size=(K - 1, 2)), -5.0 * np.ones((K - 1, 2, 4))
    policy = FeedbackPolicy(agent.planner._tangent, times, qpos, qvel, np.zeros((K, 0)),
                            actions, gains, Interpolation.LINEAR, lo, hi)
    agent.planner._restart(policy)
    # References at the planning times, interpolated by hand (linear; actions and gains on the
    # first K - 1 knots).
    t = start.time + np.arange(T) * dt
    lerp = lambda x, n: np.array([np.interp(t, times[:n], x[:n, c])  # noqa: E731
                                  for c in range(x.shape[1])]).T
    u, ref_q, ref_v = np.clip(lerp(actions, K - 1), lo, hi), lerp(qpos, K), lerp(qvel, K)
    returns = []
    for scale in line_search_steps(N, s.min_linesearch_step):
        law = _feedback_law(model, u, ref_q, ref_v, np.zeros((T, 0)), scale * gains[0][None]
                            .repeat(T, axis=0), lo, hi)
        returns.append(_score(agent, _simulate(model, start, T, law)[0]))
    assert int(np.argmin(returns)) != 0
    stats = agent.planner_step()
    assert stats.nominal_return == pytest.approx(min(returns), rel=_RETURN_RTOL)
    assert stats.rollouts == 2 * N
    assert agent.planner.previous_policy is policy


def test_regularization_follows_the_surprise(monkeypatch):
    # Every iteration's update of mu, against MJPC's rule applied to what the iteration saw:
    # its improvement, the winning step and the backward pass's expected-change terms.
    from recede.server.engine.planners import ilqg

    passes = []

    def spy(*args, **kwargs):
        passes.append(ilqg_backward(*args, **kwargs))
        return passes[-1]

    ilqg_backward = ilqg.backward_pass
    monkeypatch.setattr(ilqg, "backward_pass", spy)
    branches = set()
    for make_agent, settings in [(_arm_agent, {}), (_arm_agent, {"ilqg_num_rollouts": 2}),
                                 (_arm_agent, {"ilqg_num_rollouts": 3,
                                               "ilqg_min_linesearch_step": 0.06}),
                                 (_far_point_agent, {"ilqg_num_rollouts": 6}),
                                 (_arm_agent, {"ilqg_num_rollouts": 1})]:
        agent = make_agent(**settings)
        planner = agent.planner
        steps = line_search_steps(planner.settings.num_rollouts,
                                  planner.settings.min_linesearch_step)
        for _ in range(12):
            mu, rate = planner.regularization, planner._rate
            passes.clear()
            with warnings.catch_warnings():
                warnings.simplefilter("error", RuntimeWarning)  # no 0 / 0 surprise either
                stats = agent.planner_step()
            bp = passes[-1]
            # The line search won (its candidate is the published plan) or the nominal was kept.
            won = np.array_equal(planner._candidates.qpos[stats.winner],
                                 agent.best_trajectory().states[:, :agent.model.nq])
            step = steps[stats.winner] if won else 0.0
            expected = _mjpc_regularization(mu, rate, stats.nominal_return - stats.best_return,
                                            step, bp.expected)
            assert (planner.regularization, planner._rate) == pytest.approx(expected, rel=1e-12)
            branches.add(planner._rate / rate if rate else None)
    assert len(branches) > 2  # several branches of the rule were exercised


def test_a_failing_backward_pass_keeps_the_plan():
    # No regularisation, no action limits, zero weights: Quu = 0 is never positive definite, so
    # every pass fails; mu doubles its rate five times per iteration and the plan is kept.
    agent = Agent(make_task(point_xml()), planner="ilqg", nthread=0,
                  settings={"ilqg_regularization_type": 3, "ilqg_action_limits": 0})
    agent.set_cost_weights({"Position": 0.0, "Control": 0.0})
    initial = agent.planner.policy
    stats = agent.planner_step()
    assert agent.planner.regularization == 2.0 * 8 * 64 * 1024 / 64 * 2  # 2 * 4 * 8 * 16 * 32
    assert agent.planner._rate == 32.0
    assert (stats.best_return, stats.nominal_return, stats.winner, stats.failed,
            stats.rollouts, stats.iteration) == (0.0, 0.0, 0, 0, 1, 1)
    assert set(stats.phases) == {"nominal", "derivatives", "backward"}
    assert stats.rollout_seconds == stats.phases["nominal"] <= stats.total_seconds
    assert agent.planner.policy is initial and agent.best_trajectory() is None
    agent.planner_step()
    assert agent.planner.regularization == 1e6  # the upper bound


def test_non_finite_derivatives_keep_the_plan(monkeypatch):
    # No backward pass is tried on non-finite derivatives: mu is unchanged and the plan kept.
    import dataclasses

    agent = _arm_agent()
    planner = agent.planner
    compute = planner.derivatives.compute

    def poisoned(traj, config):
        d = compute(traj, config)
        return dataclasses.replace(d, A=np.full_like(d.A, np.nan))

    monkeypatch.setattr(planner.derivatives, "compute", poisoned)
    initial = planner.policy
    stats = agent.planner_step()
    assert (planner.regularization, planner._rate) == (1.0, 1.0)
    assert stats.best_return == stats.nominal_return and stats.winner == 0
    assert set(stats.phases) == {"nominal", "derivatives", "backward"}
    assert planner.policy is initial


# (improvement, expected terms, step, factor). The expected decrease at step a is
# -(a e0 + a^2 e1); with e = (-2, 0) it is 2a, so ratios below are exact in binary.
REGULARIZATION_RULE = [
    (0.0, (-2.0, 0.0), 1.0, 4.0),     # no improvement
    (-1.0, (-2.0, 0.0), 1.0, 4.0),    # worse
    (0.5, (-2.0, 0.0), 0.0, 4.0),     # the nominal kept (step 0)
    (1.5, (-2.0, 0.0), 1.0, 0.5),     # surprise 0.75 > 0.5
    (0.4, (-2.0, 0.0), 1.0, 0.5),     # surprise 0.2 but a long step (> 0.3)
    (0.25, (-2.0, 0.0), 0.25, 1.0),   # surprise exactly 0.5: not above it
    (0.3, (-2.0, 0.0), 0.25, 0.5),    # surprise 0.6
    (0.05, (-2.0, 0.0), 0.25, 1.0),   # surprise exactly 0.1: not below it
    (0.02, (-2.0, 0.0), 0.25, 2.0),   # surprise 0.04
    (0.15, (-2.0, 0.0), 0.25, 1.0),   # surprise 0.3, step 0.25: keep mu
    (0.18, (-2.0, 0.0), 0.3, 1.0),    # step exactly 0.3: not long
    (0.036, (-2.0, 0.0), 0.06, 1.0),  # step exactly 0.06: not short
    (0.03, (-2.0, 0.0), 0.05, 2.0),   # short step, surprise 0.3
    (0.5, (1.0, 1.0), 0.2, 2.0),      # the model predicted an increase: surprise 0
    (0.03, (-2.0, 4.0), 0.25, 1.0),   # the quadratic term counts: 0.03 / 0.25 = 0.12
    (0.03, (-2.0, 0.0), 0.25, 2.0),   # ... without it 0.03 / 0.5 = 0.06
]


@pytest.mark.parametrize("improvement,expected,step,factor", REGULARIZATION_RULE)
def test_regularization_rule(improvement, expected, step, factor):
    assert regularization_factor(improvement, np.array(expected), step) == factor


@pytest.mark.parametrize("factor,mu", [(2.0, 2.0), (0.5, 0.5), (4.0, 4.0), (1.0, 1.0)])
def test_the_rule_s_factor_is_applied_once_per_iteration(monkeypatch, factor, mu):
    # From mu = 1 and rate 1, one iteration scales mu by the rule's factor (1: unchanged).
    from recede.server.engine.planners import ilqg

    monkeypatch.setattr(ilqg, "regularization_factor", lambda *args: factor)
    agent = Agent(make_task(point_xml()), planner="ilqg", nthread=0)
    assert (agent.planner.regularization, agent.planner._rate) == (1.0, 1.0)
    agent.planner_step()
    assert agent.planner.regularization == mu
