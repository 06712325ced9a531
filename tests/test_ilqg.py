"""iLQG: the feedback policy's formula, and closed-loop reaching on the particle."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from conftest import make_task, point_xml
from recede.server.agent import Agent
from recede.server.demo import run_closed_loop
from recede.server.planners.ilqg import FeedbackPolicy
from recede.server.spline import Interpolation
from recede.server.state import State
from recede.server.tangent import DofPerturbation
from test_derivatives import ARM_XML, ArmTask


def test_feedback_policy_action_formula():
    task = make_task(ARM_XML, ArmTask)
    model = task.model
    rng = np.random.default_rng(0)
    T, nx, nu = 4, 2 * model.nv + model.na, model.nu
    times = 1.0 + 0.1 * np.arange(T)
    qpos = np.empty((T, model.nq))
    for t in range(T):
        q = np.zeros(model.nq)
        q[0] = 1.0
        mujoco.mj_integratePos(model, q, rng.normal(size=model.nv) * 0.3, 1.0)
        qpos[t] = q
    qvel, act = rng.normal(size=(T, model.nv)), rng.normal(size=(T, model.na))
    actions, gains = rng.uniform(-0.5, 0.5, size=(T - 1, nu)), rng.normal(size=(T - 1, nu, nx))
    lo, hi = model.actuator_ctrlrange.T
    policy = FeedbackPolicy(DofPerturbation(model), times, qpos, qvel, act, actions, gains,
                            Interpolation.LINEAR, lo, hi)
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
    from recede.server.errors import InvalidArgumentError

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
