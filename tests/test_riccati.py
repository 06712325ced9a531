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


# The random problem's optimum is one linear solve; the recursion must match it to round-off.
_LQ_TOL = 1e-9


def _random_lq(seed: int, T: int = 6, nx: int = 3, nu: int = 2):
    """A random time-varying LQ problem with cross terms and terminal action costs.

    Knot ``t`` costs ``l_t = g_t^T (dx, du) + 1/2 (dx, du)^T H_t (dx, du)`` with ``H_t`` positive
    definite (so the problem is convex and the optimum unique); the terminal knot acts with the
    last action, ``du_{T-1} = du_{T-2}``, as the planners' trajectories do.
    """
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.3 * rng.normal(size=(T - 1, nx, nx))
    B = 0.5 * rng.normal(size=(T - 1, nx, nu))
    nz = nx + nu
    H = []
    for _ in range(T):
        L = rng.normal(size=(nz, nz))
        H.append(L @ L.T + 0.5 * np.eye(nz))
    H = np.array(H)
    g = rng.normal(size=(T, nz))
    cost = CostDerivatives(
        value=np.zeros(T), x=g[:, :nx].copy(), u=g[:, nx:].copy(), xx=H[:, :nx, :nx].copy(),
        uu=H[:, nx:, nx:].copy(), xu=H[:, :nx, nx:].copy())
    return A, B, cost


def _lq_optimum(A, B, cost, dx0):
    """Brute force: the optimal action changes as one stacked least-squares solve.

    Every state change is linear in the initial change and the actions,
    ``dx_t = P_t dx0 + M_t v`` with ``v = (du_0, ..., du_{T-2})``; substituting gives the total
    cost as a quadratic in ``v``.

    Returns:
        ``(v, value)``: ``(T-1, nu)`` optimal actions and the optimal total cost change.
    """
    T, nx, nu = cost.x.shape[0], A.shape[1], B.shape[2]
    n = (T - 1) * nu
    P, M = np.eye(nx), np.zeros((nx, n))
    H, g, c0 = np.zeros((n, n)), np.zeros(n), 0.0
    for t in range(T):
        S = np.zeros((nu, n))  # du_t = S v
        k = min(t, T - 2)
        S[:, k * nu:(k + 1) * nu] = np.eye(nu)
        x0 = P @ dx0  # dx_t = x0 + M v
        Z = np.vstack([M, S])  # (dx_t, du_t) = (x0, 0) + Z v
        z0 = np.concatenate([x0, np.zeros(nu)])
        Ht = np.block([[cost.xx[t], cost.xu[t]], [cost.xu[t].T, cost.uu[t]]])
        gt = np.concatenate([cost.x[t], cost.u[t]])
        H += Z.T @ Ht @ Z
        g += Z.T @ (gt + Ht @ z0)
        c0 += gt @ z0 + 0.5 * z0 @ Ht @ z0
        if t < T - 1:
            P, M = A[t] @ P, A[t] @ M + B[t] @ S
    v = np.linalg.solve(H, -g)
    return v.reshape(T - 1, nu), c0 + g @ v + 0.5 * v @ H @ v


@pytest.mark.parametrize("limits", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_backward_pass_is_the_exact_lq_optimum(seed, limits):
    A, B, cost = _random_lq(seed)
    T, nx, nu = cost.x.shape[0], A.shape[1], B.shape[2]
    wide = np.full(nu, 1e6)  # bounds that never bind: the box-QP path must agree
    bp = backward_pass(A, B, cost, np.zeros((T - 1, nu)), -wide, wide, mu=0.0,
                       regularization=Regularization.NONE, limits=limits)
    assert bp is not None
    # From dx0 = 0 the policy du_t = k_t + K_t dx_t rolled forward is the optimum, and the
    # expected change (alpha = 1) is the optimal cost change.
    v, value = _lq_optimum(A, B, cost, np.zeros(nx))
    dx, got = np.zeros(nx), []
    for t in range(T - 1):
        du = bp.k[t] + bp.K[t] @ dx
        got.append(du)
        dx = A[t] @ dx + B[t] @ du
    np.testing.assert_allclose(np.array(got), v, atol=_LQ_TOL)
    assert bp.expected.sum() == pytest.approx(value, abs=_LQ_TOL)
    # From a perturbed start the same policy (with its gains) is again optimal: this checks K.
    dx0 = np.random.default_rng(seed + 100).normal(size=nx)
    v, value = _lq_optimum(A, B, cost, dx0)
    dx, got = dx0.copy(), []
    for t in range(T - 1):
        du = bp.k[t] + bp.K[t] @ dx
        got.append(du)
        dx = A[t] @ dx + B[t] @ du
    np.testing.assert_allclose(np.array(got), v, atol=_LQ_TOL)
    # The value function at the first knot: V(dx0) - V(0) = Vx dx0 + 1/2 dx0 Vxx dx0.
    _, value0 = _lq_optimum(A, B, cost, np.zeros(nx))
    assert bp.Vx @ dx0 + 0.5 * dx0 @ bp.Vxx @ dx0 == pytest.approx(value - value0, abs=_LQ_TOL)


def test_terminal_action_terms_matter_in_the_oracle():
    # Guard on the oracle itself: dropping the terminal knot's action gradient and Hessian
    # changes the optimum, so the test above can tell whether the recursion uses them.
    A, B, cost = _random_lq(0)
    T = cost.x.shape[0]
    v, _ = _lq_optimum(A, B, cost, np.zeros(A.shape[1]))
    u, uu, xu = cost.u.copy(), cost.uu.copy(), cost.xu.copy()
    u[-1], uu[-1], xu[-1] = 0.0, 0.0, 0.0
    stripped = CostDerivatives(cost.value, cost.x, u, cost.xx, uu, xu)
    w, _ = _lq_optimum(A, B, stripped, np.zeros(A.shape[1]))
    assert np.abs(v[T - 2] - w[T - 2]).max() > 1e-2
