"""The iLQG backward pass on a linear-quadratic problem solved by hand, and the box QP."""

from __future__ import annotations

import numpy as np
import pytest

from recede.server.cost import CostDerivatives
from recede.server.riccati import Regularization, backward_pass, box_qp

# The problem (derived by hand): x_{t+1} = x_t + u_t over 3 knots, x_0 = 1, nominal actions 0
# (so the nominal states are 1, 1, 1), cost 1/2 x_t^2 + 1/2 u_t^2 at knots 0 and 1 and
# 1/2 x_2^2 at the terminal knot. Then V_2 = x^2 / 2; at t = 1, Qx = 2, Qu = 1, Qxx = 2, Qxu = 1,
# Quu = 2, so k_1 = K_1 = -1/2 and V_1 = 3/4 x^2 (Vx = Vxx = 3/2 at x = 1); at t = 0, Qu = 3/2,
# Quu = 5/2, Qxu = 3/2: k_0 = K_0 = -3/5. The optimum u = (-0.6, -0.2) costs 0.8 against 1.5:
# the expected change -0.7 splits into sum k Qu = -1.4 and 1/2 sum k Quu k = 0.7.
#
# With |u| <= 0.3 both actions clamp: at t = 1, k = -0.3 and K = 0, so Vx = Qx + Qxu k = 1.7 and
# Vxx = Qxx = 2; at t = 0, Qu = 1.7, Quu = 3: unconstrained -0.567, clamped to -0.3, K = 0.
_EXACT = 1e-12


def _problem():
    T = 3
    A, B = np.ones((T - 1, 1, 1)), np.ones((T - 1, 1, 1))
    x_nominal, u_nominal = np.ones(T), np.zeros(T)
    cost = CostDerivatives(
        value=0.5 * x_nominal**2 + 0.5 * u_nominal**2 * np.array([1, 1, 0]),
        x=x_nominal[:, None].copy(),
        u=(u_nominal * np.array([1, 1, 0]))[:, None],
        xx=np.ones((T, 1, 1)),
        uu=np.array([1.0, 1.0, 0.0])[:, None, None],
        xu=np.zeros((T, 1, 1)),
    )
    return A, B, cost, np.zeros((T - 1, 1))


@pytest.mark.parametrize("limits", [False, True])
def test_unconstrained_lq_solution(limits):
    A, B, cost, u = _problem()
    bp = backward_pass(A, B, cost, u, np.array([-10.0]), np.array([10.0]), mu=0.0,
                       regularization=Regularization.NONE, limits=limits)
    np.testing.assert_allclose(bp.k[:, 0], [-0.6, -0.5], atol=_EXACT)
    np.testing.assert_allclose(bp.K[:, 0, 0], [-0.6, -0.5], atol=_EXACT)
    np.testing.assert_allclose(bp.expected, [-1.4, 0.7], atol=_EXACT)


def test_active_bounds_clamp_and_zero_the_feedback():
    A, B, cost, u = _problem()
    bp = backward_pass(A, B, cost, u, np.array([-0.3]), np.array([0.3]), mu=0.0,
                       regularization=Regularization.NONE)
    np.testing.assert_allclose(bp.k[:, 0], [-0.3, -0.3], atol=_EXACT)
    np.testing.assert_array_equal(bp.K, np.zeros((2, 1, 1)))
    # At t = 0 (K = 0): Vx = Qx + Qxu k = 2.7 + 2 (-0.3) = 2.1 and Vxx = Qxx = 3.
    np.testing.assert_allclose(bp.Vx, [2.7 + 2 * -0.3], atol=_EXACT)
    np.testing.assert_allclose(bp.Vxx, [[3.0]], atol=_EXACT)


def test_control_regularisation_damps_the_step():
    A, B, cost, u = _problem()
    bp = backward_pass(A, B, cost, u, np.array([-10.0]), np.array([10.0]), mu=1.0,
                       regularization=Regularization.CONTROL)
    # t = 1 with Quu + 1 = 3: k_1 = -1/3.
    assert bp.k[1, 0] == pytest.approx(-1.0 / 3.0, abs=_EXACT)


def test_indefinite_hessian_fails():
    A, B, cost, u = _problem()
    bad = CostDerivatives(cost.value, cost.x, cost.u, cost.xx, -5.0 * np.ones((3, 1, 1)), cost.xu)
    assert backward_pass(A, B, bad, u, np.array([-1.0]), np.array([1.0]), mu=0.0,
                         regularization=Regularization.NONE) is None


def test_box_qp():
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    g = np.array([-4.0, 1.0])
    free = box_qp(H, g, np.full(2, -10.0), np.full(2, 10.0))
    np.testing.assert_allclose(free.x, np.linalg.solve(H, -g), atol=1e-10)
    assert free.free.all()
    # Box [-1, 1]^2: x0 wants 2.4 and clamps at 1; then x1 = -(1 + 0.5) / 1 = -1.5 clamps at -1.
    boxed = box_qp(H, g, np.full(2, -1.0), np.full(2, 1.0))
    np.testing.assert_allclose(boxed.x, [1.0, -1.0], atol=1e-12)
    assert not boxed.free.any()
    # Only x0 clamped: bounds [-1, 1] x [-10, 10] give x1 = -(1 + 0.5 * 1) = -1.5.
    one = box_qp(H, g, np.array([-1.0, -10.0]), np.array([1.0, 10.0]))
    np.testing.assert_allclose(one.x, [1.0, -1.5], atol=1e-10)
    np.testing.assert_array_equal(one.free, [False, True])
    assert box_qp(-H, g, np.full(2, -1.0), np.full(2, 1.0)) is None


@pytest.mark.parametrize("kind", [Regularization.STATE_CONTROL, Regularization.VALUE])
def test_state_control_regularisation(kind):
    # With A = B = 1, mu B^T B = mu: at t = 1, Quu = 2 + 1 and Qxu = 1 + 1, so k_1 = -1/3 and
    # K_1 = -2/3.
    A, B, cost, u = _problem()
    bp = backward_pass(A, B, cost, u, np.array([-10.0]), np.array([10.0]), mu=1.0,
                       regularization=kind)
    assert bp.k[1, 0] == pytest.approx(-1.0 / 3.0, abs=_EXACT)
    assert bp.K[1, 0, 0] == pytest.approx(-2.0 / 3.0, abs=_EXACT)
