"""The iLQG backward pass on a linear-quadratic problem solved by hand, and the box QP."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from recede.server.engine.cost import CostDerivatives
from recede.server.engine.riccati import _BOXQP_MIN_GRADIENT, Regularization, backward_pass, box_qp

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


def _lq_quadratic(A, B, cost, dx0):
    """The total cost change as a quadratic in the stacked actions.

    Every state change is linear in the initial change and the actions,
    ``dx_t = P_t dx0 + M_t v`` with ``v = (du_0, ..., du_{T-2})``; substituting gives the total
    cost as ``c0 + g^T v + 1/2 v^T H v``.

    Returns:
        ``(H, g, c0)``.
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
    return H, g, c0


def _lq_optimum(A, B, cost, dx0):
    """Brute force: the optimal action changes as one stacked linear solve.

    Returns:
        ``(v, value)``: ``(T-1, nu)`` optimal actions and the optimal total cost change.
    """
    H, g, c0 = _lq_quadratic(A, B, cost, dx0)
    v = np.linalg.solve(H, -g)
    return v.reshape(cost.x.shape[0] - 1, B.shape[2]), c0 + g @ v + 0.5 * v @ H @ v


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


# ---------------------------------------------------------------------------------------------
# Box QP against an independent oracle.

# The enumerated minimiser is one small linear solve per active set: exact to round-off.
_QP_TOL = 1e-9
# Slack for the oracle's own feasibility and sign tests (round-off of one small solve).
_KKT_SLACK = 1e-12


def _box_qp_exact(H, g, lower, upper):
    """The minimiser of a strictly convex box QP, by enumerating every active set.

    Each coordinate sits at its lower bound, at its upper bound or is free; the free block solves
    its stationarity equations. The KKT point (free coordinates inside the box, the gradient
    pointing out of the box at every fixed one) is the unique minimiser.

    Returns:
        ``(x, at_bound)``: the minimiser and where it was fixed at a bound.
    """
    n = g.shape[0]
    scale = _KKT_SLACK * (1.0 + np.abs(g).max() + np.abs(H).max())
    for sides in itertools.product((-1, 0, 1), repeat=n):
        sides = np.array(sides)
        f = sides == 0
        x = np.where(sides < 0, lower, upper).astype(float)
        if f.any():
            x[f] = np.linalg.solve(H[np.ix_(f, f)], -(g[f] + H[np.ix_(f, ~f)] @ x[~f]))
        grad = g + H @ x
        inside = ((x[f] >= lower[f] - scale) & (x[f] <= upper[f] + scale)).all()
        if inside and (grad[sides < 0] >= -scale).all() and (grad[sides > 0] <= scale).all():
            return x, ~f
    raise AssertionError("no KKT point: H is not positive definite")


def _random_box_qp(rng, n, scale):
    L = rng.normal(size=(n, n))
    H = scale * (L @ L.T + 0.1 * np.eye(n))
    g = scale * 3.0 * rng.normal(size=n)
    lower, upper = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
    return H, g, lower, upper


@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e6])
def test_box_qp_matches_enumerated_active_sets(scale):
    # Random strictly convex problems, mostly with several bounds active (so projected Newton
    # changes its active set and often backtracks), from no, inside and outside warm starts.
    # Scaling H and g together leaves the minimiser unchanged, so the relative-improvement stop
    # must not depend on the scale. (Much below 1e-4 the absolute gradient tolerance, 1e-8, can
    # end the iteration before the active set settles.)
    rng = np.random.default_rng(7)
    for trial in range(40):
        n = 1 + trial % 4
        H, g, lower, upper = _random_box_qp(rng, n, scale)
        x_star, at_bound = _box_qp_exact(H, g, lower, upper)
        for x0 in (None, rng.uniform(lower, upper), 3.0 * rng.normal(size=n)):
            res = box_qp(H, g, lower, upper, x0)
            np.testing.assert_allclose(res.x, x_star, atol=_QP_TOL, err_msg=f"trial {trial}")
            np.testing.assert_array_equal(res.free, ~at_bound, err_msg=f"trial {trial}")
            # The caller's promise of definiteness changes nothing but the checks.
            vouched = box_qp(H, g, lower, upper, x0, positive_definite=True)
            np.testing.assert_array_equal(vouched.x, res.x)


def test_box_qp_warm_start_selects_a_convex_face_of_an_indefinite_problem():
    # H = diag(1, -1) is indefinite, but a warm start with x1 on its lower bound and the
    # gradient pushing it out (g1 + H11 x1 = 1 + 1 > 0) leaves only x0 free, where H is convex:
    # x0 = -0.2. From zero both would be free and the problem rejected. The warm start lies
    # outside the box and is clamped into it first.
    H = np.diag([1.0, -1.0])
    g = np.array([0.2, 1.0])
    box = (np.full(2, -1.0), np.full(2, 1.0))
    res = box_qp(H, g, *box, x0=np.array([0.5, -5.0]))
    np.testing.assert_allclose(res.x, [-0.2, -1.0], atol=_QP_TOL)
    np.testing.assert_array_equal(res.free, [True, False])
    assert box_qp(H, g, *box) is None


def test_box_qp_rejects_an_indefinite_later_free_set():
    # From (-1, -1) only x0 is free at first (x1's gradient 1/2 pushes it out); after x0 = 0,
    # x1's gradient turns inward, both are free and H = [[3, -1], [-1, -3]] is indefinite.
    H = np.array([[3.0, -1.0], [-1.0, -3.0]])
    g = np.array([-1.0, -3.5])
    assert box_qp(H, g, np.full(2, -1.0), np.full(2, 1.0), x0=np.array([-1.0, -1.0])) is None


def test_box_qp_from_a_warm_start_far_from_the_optimum():
    # H = I, g = (1, 0): the optimum (-1, 0) is interior. The warm start (1.5, 0.5) has a
    # positive objective (2.75), so the line search must compare against the true start value.
    H, g = np.eye(2), np.array([1.0, 0.0])
    res = box_qp(H, g, np.full(2, -2.0), np.full(2, 2.0), x0=np.array([1.5, 0.5]))
    np.testing.assert_allclose(res.x, [-1.0, 0.0], atol=_QP_TOL)
    assert res.free.all()


def test_box_qp_gradient_tolerance():
    # H = 1 on [-1, 1], so x = -g. A gradient below the tolerance is converged at the start
    # (x = 0 stays, and is free: x is not at a bound); one exactly at the tolerance, or a small
    # one above it, still takes the Newton step however small its decrease is.
    H, box = np.eye(1), (np.array([-1.0]), np.array([1.0]))
    below = box_qp(H, np.array([0.1 * _BOXQP_MIN_GRADIENT]), *box)
    np.testing.assert_array_equal(below.x, [0.0])
    np.testing.assert_array_equal(below.free, [True])
    g = np.array([_BOXQP_MIN_GRADIENT])
    assert g @ g == _BOXQP_MIN_GRADIENT**2  # the boundary case really is on the boundary
    np.testing.assert_array_equal(box_qp(H, g, *box).x, -g)
    small = np.array([1e-5])
    np.testing.assert_allclose(box_qp(H, small, *box).x, -small, atol=1e-15)


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_box_qp_bound_met_with_zero_gradient_is_free(side):
    # H = 1, g = -side: the unconstrained minimiser x = side lies exactly on the bound, where
    # the gradient is zero: the bound is not active (nothing pushes against it).
    res = box_qp(np.eye(1), np.array([-side]), np.array([-1.0]), np.array([1.0]))
    np.testing.assert_array_equal(res.x, [side])
    np.testing.assert_array_equal(res.free, [True])


@pytest.mark.parametrize("box", [(-2.0, -1.0), (1.0, 2.0)])
def test_box_qp_box_excluding_zero(box):
    # H = 1, g = 0: the minimiser 0 lies outside the box, so x sits on the bound nearest 0,
    # where the gradient x pushes out: the bound is active. (Warm-started at the box's middle:
    # without a warm start box_qp starts at 0 whether or not 0 is in the box.)
    lower, upper = np.array([box[0]]), np.array([box[1]])
    res = box_qp(np.eye(1), np.zeros(1), lower, upper, x0=0.5 * (lower + upper))
    nearest = box[1] if box[1] < 0 else box[0]
    np.testing.assert_array_equal(res.x, [nearest])
    np.testing.assert_array_equal(res.free, [False])


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_box_qp_leaves_a_bound_its_gradient_points_away_from(side):
    # Start on the bound 0 (box [-1, 0] for side = -1, mirrored for +1) with gradient -side/2
    # pointing into the box: the coordinate is free and moves to side / 2.
    lower, upper = (np.array([-1.0]), np.array([0.0])) if side < 0 else (
        np.array([0.0]), np.array([1.0]))
    res = box_qp(np.eye(1), np.array([-0.5 * side]), lower, upper)
    np.testing.assert_allclose(res.x, [0.5 * side], atol=_QP_TOL)
    assert res.free.all()


# A linear term that dwarfs the rest: |objective| ~ 1e9, so the relative-improvement stop
# (1e-8 |objective| ~ 10) ends the iteration after any step on the small coordinates.
_HUGE = 1e9


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_box_qp_first_step_is_joint_when_the_objective_is_dominated(side):
    # x2 sits on its upper bound under a huge pull (g2 = -1e9). x0 starts on a bound (0) with
    # zero gradient, x1 has gradient side: x0 is free, and the joint Newton step on (x0, x1)
    # lands on the optimum (side/3, -2 side/3) inside the box. Its improvement (1/3) is far
    # below the relative stop, so the first step must already be the right one; treating x0
    # as clamped would stop at (0, -side/2).
    H = np.array([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 1.0]])
    g = np.array([0.0, side, -_HUGE])
    if side > 0:  # x0 on its lower bound 0, moving up
        lower, upper = np.array([0.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    else:  # mirrored: x0 on its upper bound 0, moving down
        lower, upper = np.array([-1.0, -1.0, -1.0]), np.array([0.0, 1.0, 1.0])
    res = box_qp(H, g, lower, upper, x0=np.array([0.0, 0.0, 1.0]))
    assert res is not None
    np.testing.assert_allclose(res.x, [side / 3.0, -2.0 * side / 3.0, 1.0], atol=_QP_TOL)
    np.testing.assert_array_equal(res.free, [True, True, False])


def test_box_qp_line_search_gives_up_below_the_objective_resolution():
    # With |objective| ~ 1e10 (one ulp ~ 2e-6), the Newton step on x1 (gradient 1e-6, decrease
    # 5e-13) cannot show any decrease: the line search runs down to its minimum step and returns
    # the current point with the current free set (x0 pinned at its bound, x1 free).
    H, g = np.eye(2), np.array([-10 * _HUGE, 1e-6])
    res = box_qp(H, g, np.full(2, -1.0), np.full(2, 1.0), x0=np.array([1.0, 0.0]))
    np.testing.assert_array_equal(res.x, [1.0, 0.0])
    np.testing.assert_array_equal(res.free, [False, True])


@pytest.fixture
def cholesky_calls(monkeypatch):
    """Counts the positive-definiteness checks (factorisations) the code under test makes."""
    calls = []
    real = np.linalg.cholesky

    def counting(a, *args, **kwargs):
        calls.append(np.shape(a))
        return real(a, *args, **kwargs)

    monkeypatch.setattr(np.linalg, "cholesky", counting)
    return calls


def test_box_qp_checks_each_free_set_once(cholesky_calls):
    # From (0.5, 1.9), clamped to (0.5, 0.15), both coordinates stay free for two backtracked
    # steps, then x1 clamps at -0.4 and only x0 is free: two distinct free sets, two checks.
    H = np.array([[11.3, 5.8], [5.8, 3.1]])
    g = np.array([-1.4, 0.1])
    lower, upper = np.array([-0.2, -0.4]), np.array([1.0, 0.15])
    res = box_qp(H, g, lower, upper, x0=np.array([0.5, 1.9]))
    x_star, _ = _box_qp_exact(H, g, lower, upper)
    np.testing.assert_allclose(res.x, x_star, atol=_QP_TOL)
    assert cholesky_calls == [(2, 2), (1, 1)]
    # A caller that vouches for definiteness (the backward pass, after its own Cholesky) skips
    # the checks altogether.
    cholesky_calls.clear()
    box_qp(H, g, lower, upper, x0=np.array([0.5, 1.9]), positive_definite=True)
    assert cholesky_calls == []


# ---------------------------------------------------------------------------------------------
# Backward pass: regularisation, bounds and failure modes against independent oracles.


def _one_step_lq(seed, nx=3, nu=2):
    """A random two-knot problem whose terminal knot has no action terms.

    Then the backward pass has one step with ``V = `` the terminal state cost, so
    ``Qu = c_u + B^T p``, ``Quu = c_uu + B^T P B`` and ``Qxu = c_xu + A^T P B``.
    """
    A, B, cost = _random_lq(seed, T=2, nx=nx, nu=nu)
    u, uu, xu = cost.u.copy(), cost.uu.copy(), cost.xu.copy()
    u[-1], uu[-1], xu[-1] = 0.0, 0.0, 0.0
    return A, B, CostDerivatives(cost.value, cost.x, u, cost.xx, uu, xu)


@pytest.mark.parametrize("kind", list(Regularization))
def test_regularised_gains_on_one_step(kind):
    # The documented forms: CONTROL adds mu I to Quu; STATE_CONTROL and VALUE use V_xx + mu I
    # inside Qxu and Quu; NONE adds nothing. Non-unit, non-square dynamics keep mu B^T B apart
    # from mu I and from anything divided by B^T B.
    A, B, cost = _one_step_lq(3)
    nx, nu = A.shape[1], B.shape[2]
    mu = 0.5
    A0, B0, P, p = A[0], B[0], cost.xx[-1], cost.x[-1]
    V = P + mu * np.eye(nx) if kind in (Regularization.STATE_CONTROL, Regularization.VALUE) else P
    Qu = cost.u[0] + B0.T @ p
    Quu = cost.uu[0] + B0.T @ V @ B0 + (mu * np.eye(nu) if kind is Regularization.CONTROL else 0)
    Qxu = cost.xu[0] + A0.T @ V @ B0
    wide = np.full(nu, 1e6)
    bp = backward_pass(A, B, cost, np.zeros((1, nu)), -wide, wide, mu=mu, regularization=kind,
                       limits=False)
    np.testing.assert_allclose(bp.k[0], -np.linalg.solve(Quu, Qu), atol=_LQ_TOL)
    np.testing.assert_allclose(bp.K[0], -np.linalg.solve(Quu, Qxu.T), atol=_LQ_TOL)


def _policy_cost(A, B, cost, k, K, dx0, alpha=1.0):
    """The exact total cost change of running ``du_t = alpha k_t + K_t dx_t`` on the LQ model.

    The terminal knot repeats the last action, as the backward pass assumes.
    """
    T = cost.x.shape[0]
    dx, total = dx0.copy(), 0.0
    for t in range(T):
        if t < T - 1:
            du = alpha * k[t] + K[t] @ dx
        z = np.concatenate([dx, du])
        Ht = np.block([[cost.xx[t], cost.xu[t]], [cost.xu[t].T, cost.uu[t]]])
        total += np.concatenate([cost.x[t], cost.u[t]]) @ z + 0.5 * z @ Ht @ z
        if t < T - 1:
            dx = A[t] @ dx + B[t] @ du
    return total


@pytest.mark.parametrize("limits", [False, True])
@pytest.mark.parametrize("mu", [0.0, 0.7])
@pytest.mark.parametrize("kind", list(Regularization))
def test_value_and_expected_change_are_the_policy_cost(kind, mu, limits):
    # Whatever gains regularisation or bounds produce, the recursion's Vx, Vxx and expected
    # change are the exact cost of the returned policy (the value update uses the unregularised
    # Q): the expected change from dx0 = 0 and V(dx0) - V(0) at the first knot.
    A, B, cost = _random_lq(4)
    T, nx, nu = cost.x.shape[0], A.shape[1], B.shape[2]
    rng = np.random.default_rng(11)
    actions = rng.uniform(-0.2, 0.2, size=(T - 1, nu))
    bound = np.full(nu, 0.3)
    bp = backward_pass(A, B, cost, actions, -bound, bound, mu=mu, regularization=kind,
                       limits=limits)
    if limits:  # the bounds bind somewhere, so clamped zero rows of K are exercised
        assert (bp.K == 0).all(axis=2).any() and (bp.K != 0).any(axis=2).any()
    zero = _policy_cost(A, B, cost, bp.k, bp.K, np.zeros(nx))
    assert bp.expected.sum() == pytest.approx(zero, abs=_LQ_TOL)
    if mu == 0.0 and not limits:
        # Unregularised and unbounded (Quu k + Qu = 0 at every step), the change is exactly
        # quadratic in the step size.
        half = _policy_cost(A, B, cost, bp.k, bp.K, np.zeros(nx), alpha=0.5)
        assert 0.5 * bp.expected[0] + 0.25 * bp.expected[1] == pytest.approx(half, abs=_LQ_TOL)
    for dx0 in rng.normal(size=(3, nx)):
        change = _policy_cost(A, B, cost, bp.k, bp.K, dx0) - zero
        assert bp.Vx @ dx0 + 0.5 * dx0 @ bp.Vxx @ dx0 == pytest.approx(change, abs=_LQ_TOL)


def test_bounded_step_is_the_box_qp_optimum_with_free_rows_of_feedback():
    # One step (terminal action terms included) with nonzero nominal actions: k is the box QP
    # minimiser over lower - u <= du <= upper - u of the exact local model (from the stacked
    # quadratic, independent of the recursion); a clamped action gets a zero row of feedback,
    # the free ones the unconstrained feedback of the free block.
    A, B, cost = _random_lq(5, T=2, nx=2, nu=3)
    nx = A.shape[1]
    Quu, Qu, _ = _lq_quadratic(A, B, cost, np.zeros(nx))
    Qxu = np.stack([_lq_quadratic(A, B, cost, e)[1] - Qu for e in np.eye(nx)])
    # Unconstrained du = (0.10, -0.10, -0.10): action 0 hits its upper bound (0.05 away),
    # action 1 its lower bound (0.05 away), action 2 stays free.
    actions = np.array([[0.25, -0.3, 0.1]])
    lower, upper = np.array([-1.0, -0.35, -1.0]), np.array([0.3, 1.0, 1.0])
    du_star, at_bound = _box_qp_exact(Quu, Qu, lower - actions[0], upper - actions[0])
    np.testing.assert_array_equal(at_bound, [True, True, False])
    bp = backward_pass(A, B, cost, actions, lower, upper, mu=0.0,
                       regularization=Regularization.NONE)
    np.testing.assert_allclose(bp.k[0], du_star, atol=_QP_TOL)
    f = ~at_bound
    np.testing.assert_array_equal(bp.K[0][at_bound], 0.0)
    np.testing.assert_allclose(bp.K[0][f], -np.linalg.solve(Quu[np.ix_(f, f)], Qxu[:, f].T),
                               atol=_LQ_TOL)


def test_bounds_are_ignored_without_limits():
    # Bounds that the optimum violates change nothing when limits are off.
    A, B, cost = _random_lq(1)
    T, nx, nu = cost.x.shape[0], A.shape[1], B.shape[2]
    v, _ = _lq_optimum(A, B, cost, np.zeros(nx))
    tight = np.full(nu, 0.1 * np.abs(v).max())
    bp = backward_pass(A, B, cost, np.zeros((T - 1, nu)), -tight, tight, mu=0.0,
                       regularization=Regularization.NONE, limits=False)
    dx = np.zeros(nx)
    for t in range(T - 1):
        du = bp.k[t] + bp.K[t] @ dx
        np.testing.assert_allclose(du, v[t], atol=_LQ_TOL)
        dx = A[t] @ dx + B[t] @ du


def _scalar_one_step(cu, cuu, cxu):
    """One step, ``nx = 1``, ``A = B = 1``, terminal knot free: Q is the step's own cost.

    Args:
        cu: ``Qu``, a scalar or ``(nu,)``.
        cuu: ``Quu``, a scalar or ``(nu, nu)``.
        cxu: ``Qxu``, a scalar or ``(nu,)``.
    """
    cu, cuu, cxu = np.atleast_1d(cu), np.atleast_2d(cuu), np.atleast_1d(cxu)
    nu = cu.shape[0]
    cost = CostDerivatives(
        value=np.zeros(2), x=np.zeros((2, 1)), u=np.stack([cu, np.zeros(nu)]),
        xx=np.array([1.0, 0.0])[:, None, None], uu=np.stack([cuu, np.zeros((nu, nu))]),
        xu=np.stack([cxu[None, :], np.zeros((1, nu))]))
    return np.ones((1, 1, 1)), np.ones((1, 1, nu)), cost


def test_indefinite_quu_fails_without_limits_but_a_pinned_action_survives_with_them():
    # Quu = -1 has no Cholesky factor. Without limits the pass fails; with them, an action on
    # its lower bound with Qu = 1 > 0 pushing it out stays there (no curvature needed): k = 0,
    # K = 0.
    A, B, cost = _scalar_one_step(cu=1.0, cuu=-1.0, cxu=0.5)
    lower, upper, actions = np.array([-1.0]), np.array([1.0]), np.array([[-1.0]])
    for kind in (Regularization.NONE, Regularization.CONTROL):
        assert backward_pass(A, B, cost, actions, lower, upper, mu=0.0, regularization=kind,
                             limits=False) is None
    bp = backward_pass(A, B, cost, actions, lower, upper, mu=0.0,
                       regularization=Regularization.NONE, limits=True)
    np.testing.assert_array_equal(bp.k, [[0.0]])
    np.testing.assert_array_equal(bp.K, [[[0.0]]])


def test_nonfinite_feedback_fails_the_pass():
    # A NaN in the first step's state Jacobian leaves Qu and Quu (hence k) finite but poisons
    # Qxu (hence K): the pass must fail rather than return NaN gains.
    A, B, cost = _random_lq(2, T=3)
    A = A.copy()
    A[0, 0, 0] = np.nan
    nu = B.shape[2]
    wide = np.full(nu, 1e6)
    for limits in (False, True):
        assert backward_pass(A, B, cost, np.zeros((2, nu)), -wide, wide, mu=0.0,
                             regularization=Regularization.NONE, limits=limits) is None


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_step_landing_exactly_on_a_bound_keeps_its_feedback(sign):
    # Qu = -sign, Quu = 49, Qxu = 1: k = sign / 49 and K = -1/49. A bound placed exactly at k is
    # met, not violated, so the unconstrained step and its feedback stand. (49 fl(1/49) != 1, so
    # the gradient at k is a round-off away from zero, pointing out of the box: a box QP run here
    # would clamp the action and zero its feedback.)
    A, B, cost = _scalar_one_step(cu=-sign, cuu=49.0, cxu=1.0)
    wide = np.array([10.0])
    free = backward_pass(A, B, cost, np.zeros((1, 1)), -wide, wide, mu=0.0,
                         regularization=Regularization.NONE)
    k = free.k[0]
    assert sign * (-sign + 49.0 * k[0]) < 0  # the round-off points out of the box
    lower, upper = (-wide, k.copy()) if sign > 0 else (k.copy(), wide)
    bp = backward_pass(A, B, cost, np.zeros((1, 1)), lower, upper, mu=0.0,
                       regularization=Regularization.NONE)
    np.testing.assert_array_equal(bp.k, free.k)
    np.testing.assert_array_equal(bp.K, free.K)
    assert bp.K[0, 0, 0] == pytest.approx(-1.0 / 49.0, abs=_EXACT)


def test_bounded_pass_factorises_each_step_once(cholesky_calls):
    # The backward pass's own Cholesky of Quu_r proves it positive definite, so the box QP it
    # hands a violated step to does not check again: one factorisation per step.
    A, B, cost = _random_lq(4)
    T, nu = cost.x.shape[0], B.shape[2]
    bound = np.full(nu, 0.05)
    bp = backward_pass(A, B, cost, np.zeros((T - 1, nu)), -bound, bound, mu=0.0,
                       regularization=Regularization.NONE)
    assert (np.abs(bp.k) >= bound - _EXACT).any()  # some step did go through the box QP
    assert len(cholesky_calls) == T - 1


def test_bounded_step_under_a_dominating_pull_starts_from_the_clamped_step():
    # Action 0 is pulled onto its upper bound 0.4 by Qu_0 = -1e8, which dwarfs the rest of the
    # objective, so the box QP's relative-improvement stop (1e-8 |objective|) is coarse. Warm-
    # started at the clamped unconstrained step (action 0 already on its bound), one Newton step
    # on the free block lands on the optimum: (0.4, 0.0368, 0.3832), by hand from
    # [[4.7, -2.8], [-2.8, 2.2]] (u1, u2) = -(0.9, -0.7 - 0.1 * 0.4). From zero, projected
    # Newton stops about 0.1 short.
    Quu = np.array([[0.6, 0.0, -0.1], [0.0, 4.7, -2.8], [-0.1, -2.8, 2.2]])
    Qu = np.array([-1e8, 0.9, -0.7])
    Qxu = np.array([0.5, -0.3, 0.2])
    A, B, cost = _scalar_one_step(Qu, Quu, Qxu)
    lower, upper = np.array([-0.3, -0.8, -0.4]), np.array([0.4, 0.9, 0.5])
    bp = backward_pass(A, B, cost, np.zeros((1, 3)), lower, upper, mu=0.0,
                       regularization=Regularization.NONE)
    np.testing.assert_allclose(bp.k[0], [0.4, 0.0368, 0.3832], atol=_QP_TOL)
    f = np.array([False, True, True])
    np.testing.assert_array_equal(bp.K[0, 0], [0.0])
    np.testing.assert_allclose(bp.K[0][f], -np.linalg.solve(Quu[np.ix_(f, f)], Qxu[f, None]),
                               atol=_QP_TOL)


def test_box_qp_without_a_warm_start_stays_in_a_box_that_excludes_zero():
    # The default start (zeros) is clamped into the box like any warm start: H = 1, g = 0 on
    # [-2, -1] has its optimum at the upper bound -1.
    got = box_qp(np.eye(1), np.zeros(1), np.array([-2.0]), np.array([-1.0]))
    np.testing.assert_array_equal(got.x, [-1.0])
    assert not got.free[0]


def test_singular_free_block_after_the_box_qp_fails_the_pass():
    # Zero cost (Quu = 0, Qu = 0) without regularisation: the box QP stops at once (zero
    # gradient, every action free) and the free block cannot give gains. The pass must fail
    # (None: the planner raises mu), not raise.
    A, B, cost, u = _problem()
    zero = CostDerivatives(np.zeros(3), np.zeros((3, 1)), np.zeros((3, 1)), np.zeros((3, 1, 1)),
                           np.zeros((3, 1, 1)), np.zeros((3, 1, 1)))
    assert backward_pass(A, B, zero, u, np.array([-1.0]), np.array([1.0]), mu=0.0,
                         regularization=Regularization.NONE, limits=True) is None
