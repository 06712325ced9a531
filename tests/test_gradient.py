"""Gradient descent: the exact spline gradient, and closed-loop reaching on the particle."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_task, point_xml

from recede.server.engine.agent import Agent
from recede.server.engine.cost import evaluate
from recede.server.engine.derivatives import return_gradient

# Centred differences of J in the node values (step 1e-5) against W^T dJ/du from centred
# mjd_transitionFD: both are accurate to ~1e-8 of the gradient's scale on the point mass.
_GRAD_TOL = 1e-5


def test_node_gradient_is_exact():
    agent = Agent(make_task(point_xml()), planner="gradient",
                  settings={"gradient_fd_centered": 1, "gradient_representation": 2})
    planner = agent.planner
    p, start, config = planner.problem, agent.state, agent.config
    rng = np.random.default_rng(0)
    theta = rng.uniform(-0.5, 0.5, size=(planner.settings.spline_points, 2))

    def returns(values):
        rollout, failed = p.engine.rollout(start, planner.knots.actions(values))
        r = p.task.residuals(rollout, config.params)
        return evaluate(p.task.spec.terms, config.weights, config.risk, r, failed).returns

    rollout, _ = p.engine.rollout(start, planner.knots.actions(theta[None]))
    d = planner.derivatives.compute(rollout.row(0), config)
    grad = planner.knots.matrix.T @ return_gradient(d)[0]
    step = 1e-5
    batch = np.repeat(theta[None], 2 * theta.size, axis=0)
    for k in range(theta.size):
        batch[2 * k].flat[k] += step
        batch[2 * k + 1].flat[k] -= step
    J = returns(batch)
    fd = ((J[0::2] - J[1::2]) / (2 * step)).reshape(theta.shape)
    np.testing.assert_allclose(grad, fd, atol=_GRAD_TOL * np.abs(fd).max())


# At a fixed state both derivative planners converge to the same optimum of the point task
# (0.13643 from iLQG over per-knot actions, 0.13645 from the gradient over 10 spline nodes when
# this test was written): the spline's optimum is within this of iLQG's.
_SPLINE_OPTIMUM_RTOL = 1e-3


def test_gradient_converges_at_a_fixed_state():
    agent = Agent(make_task(point_xml()), planner="gradient")
    stats = [agent.planner_step() for _ in range(20)]
    returns = [s.best_return for s in stats]
    assert all(b <= a + 1e-12 for a, b in zip(returns, returns[1:]))
    assert returns[-1] == pytest.approx(returns[-2], rel=1e-5)
    # Oracle: iLQG's converged return at the same state. The planner must actually get there
    # from the zero plan's return (about 60 % higher), not merely stay put.
    oracle = Agent(make_task(point_xml()), planner="ilqg")
    optimum = [oracle.planner_step() for _ in range(30)][-1].best_return
    assert stats[0].nominal_return > 1.5 * optimum
    assert returns[-1] == pytest.approx(optimum, rel=_SPLINE_OPTIMUM_RTOL)
    assert returns[-1] >= optimum * (1 - 1e-9)  # the spline is a subset of iLQG's plans
    assert sum(s.winner != len(agent.planner._steps) - 1 for s in stats) > 0  # it stepped


def test_a_node_held_at_its_bound_does_not_stall_the_others():
    # The goal is 50 m out in x: the gradient pushes ux, already at its upper bound, ever
    # further out, and is ~100x larger than y's. Projected out, that entry no longer sets the
    # step's scale, and y's nodes move by a good part of their range in one step; left in, y's
    # step would be ~1 % of it and the plan would all but stand still.
    xml = point_xml().replace('name="goal" mocap="true" pos="0.2 0.1 0.1"',
                              'name="goal" mocap="true" pos="50 0.5 0.1"')
    agent = Agent(make_task(xml), planner="gradient")
    agent.planner.reset(np.array([1.0, 0.0]))
    stats = agent.planner_step()
    actions = agent.best_trajectory().actions  # (T, nu)
    np.testing.assert_array_equal(actions[:, 0], 1.0)  # ux stays at its bound
    assert stats.winner != len(agent.planner._steps) - 1  # a step was taken, not alpha = 0
    assert actions[:, 1].max() > 0.2  # of uy's range [-2, 2]; ~0.01 without the projection


def test_each_actuator_is_also_searched_along_its_own_direction():
    agent = Agent(make_task(point_xml()), planner="gradient")
    planner = agent.planner
    theta = np.zeros((planner.settings.spline_points, 2))
    grad = np.zeros_like(theta)
    grad[:, 0] = np.linspace(1.0, 2.0, len(theta))  # ux: range [-1, 1]; uy: no gradient
    values = planner._actuator_candidates(theta, grad, np.array([1.0, 2.0]))
    steps = 10.0 ** (-0.5 * np.arange(4))  # the default actuator_steps = 4
    assert values.shape == (4,) + theta.shape  # uy, with a zero gradient, gets none
    np.testing.assert_array_equal(values[..., 1], 0.0)  # only ux's nodes move
    # Down the gradient, the largest entry by the step size in half ranges (1 for ux).
    np.testing.assert_allclose(values[..., 0], -steps[:, None] * grad[None, :, 0] / 2.0)
    # With actuator_steps = 0 the batch is the full direction's steps alone (MJPC's).
    mjpc = Agent(make_task(point_xml()), planner="gradient",
                 settings={"gradient_actuator_steps": 0})
    assert mjpc.planner_step().rollouts == 1 + mjpc.planner.settings.trajectories
    assert agent.planner_step().rollouts == 1 + planner.settings.trajectories + 2 * 4
