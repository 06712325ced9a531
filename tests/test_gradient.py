"""Gradient descent: the exact spline gradient, and closed-loop reaching on the particle."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_task, point_xml

from recede.server.engine.agent import Agent
from recede.server.engine.cost import evaluate
from recede.server.engine.derivatives import return_gradient, return_hessian

# Centred differences of J in the node values (step 1e-5) against W^T dJ/du from centred
# mjd_transitionFD: both are accurate to ~1e-8 of the gradient's scale on the point mass.
_GRAD_TOL = 1e-5


def _exact_point(seed: int):
    """A gradient planner on the point mass with centred derivatives, and random nodes in it.

    Returns:
        ``(planner, start, config, theta)``: ``theta`` ``(S, 2)`` uniform in [-0.5, 0.5].
    """
    agent = Agent(make_task(point_xml()), planner="gradient",
                  settings={"gradient_fd_centered": 1, "gradient_representation": 2})
    planner = agent.planner
    theta = np.random.default_rng(seed).uniform(-0.5, 0.5,
                                                size=(planner.settings.spline_points, 2))
    return planner, agent.state, agent.config, theta


def test_node_gradient_is_exact():
    planner, start, config, theta = _exact_point(0)
    p = planner.problem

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


# Centred differences of the exact gradient (step 1e-5) against the Gauss-Newton Hessian: on the
# point mass (linear dynamics, quadratic norms) the two agree to ~3e-5 of the Hessian's scale.
_HESSIAN_TOL = 1e-3


def test_return_hessian_matches_finite_differences_of_the_gradient():
    planner, start, config, theta = _exact_point(1)
    p = planner.problem

    def gradient_and_hessian(values):
        rollout, _ = p.engine.rollout(start, planner.knots.actions(values[None]))
        d = planner.derivatives.compute(rollout.row(0), config)
        grad = (planner.knots.matrix.T @ return_gradient(d)[0]).reshape(-1)
        return grad.copy(), return_hessian(d, planner.knots.matrix)

    _, H = gradient_and_hessian(theta)
    step = 1e-5
    fd = np.empty_like(H)
    for k in range(theta.size):
        plus, minus = theta.copy(), theta.copy()
        plus.flat[k] += step
        minus.flat[k] -= step
        fd[:, k] = (gradient_and_hessian(plus)[0] - gradient_and_hessian(minus)[0]) / (2 * step)
    np.testing.assert_allclose(H, H.T)
    np.testing.assert_allclose(H, fd, atol=_HESSIAN_TOL * np.abs(fd).max())


def test_gauss_newton_steps_reach_the_optimum_that_steepest_descent_creeps_to():
    # uy's gear 0.2 makes its cost 25x flatter than ux's: the scaled gradient step, set by ux,
    # leaves uy short (the panda's shoulder and wrist in small). With the Levenberg-Marquardt
    # candidates the second iteration is at the spline's optimum; without, 1e-3 off it.
    xml = point_xml().replace('<motor name="uy" joint="y" ctrlrange="-2 2"/>',
                              '<motor name="uy" joint="y" gear="0.2" ctrlrange="-2 2"/>')
    newton = Agent(make_task(xml), planner="gradient")
    returns = [newton.planner_step().best_return for _ in range(30)]
    optimum = returns[-1]
    assert returns[1] == pytest.approx(optimum, rel=1e-6)
    steepest = Agent(make_task(xml), planner="gradient", settings={"gradient_newton_steps": 0})
    plain = [steepest.planner_step().best_return for _ in range(2)]
    assert plain[1] > optimum * (1 + 1e-4)
    assert steepest.planner_step().rollouts == 1 + steepest.planner.settings.trajectories
    assert newton.planner_step().rollouts == 1 + newton.planner.settings.trajectories + 6
