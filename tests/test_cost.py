"""Stage cost, risk transform, total return, and the gradients and Gauss-Newton Hessians."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import fd_gradient

from recede.server.engine.cost import (
    RISK_NEUTRAL_TOLERANCE,
    evaluate,
    risk,
    risk_derivatives,
    stage_cost,
    stage_cost_derivatives,
    term_values,
    total_return,
)
from recede.server.engine.norms import NormType
from recede.server.engine.spec import CostTerm

# Finite differences of l(x, u) with central steps of 1e-5: errors ~1e-9 on these scales.
_FD_STEP = 1e-5
_TOL = 1e-6


def _terms():
    specs = [
        (NormType.QUADRATIC, 2, 2.0, ()),
        (NormType.L2, 2, 1.5, (0.1,)),
        (NormType.SMOOTH_ABS2, 1, 0.5, (0.2, 3.0)),
        (NormType.COSH, 2, 0.7, (0.5,)),
        (NormType.L22, 2, 0.3, (0.05, 4.0)),
    ]
    terms, adr = [], 0
    for i, (norm, dim, w, params) in enumerate(specs):
        terms.append(CostTerm(f"t{i}", i, dim, adr, norm, w, (0.0, 10.0), params))
        adr += dim
    return terms, np.array([t.weight for t in terms]), adr


def test_stage_cost_is_weighted_sum_of_norms():
    terms, weights, nr = _terms()
    r = np.random.default_rng(1).normal(size=(3, 4, nr))
    values = term_values(terms, r)
    manual = sum(w * values[..., i] for i, w in enumerate(weights))
    np.testing.assert_allclose(stage_cost(values, weights), manual, rtol=1e-14)


def test_mjpc_quadratic_example():
    # MJPC's task test: 5 * 1/2 |r[0:2]|^2 + 0.1 * 1/2 |r[2:4]|^2, and risk 0.2 on top.
    terms = [CostTerm("Position", 0, 2, 0, NormType.QUADRATIC, 5.0, (0, 10), ()),
             CostTerm("Velocity", 1, 2, 2, NormType.QUADRATIC, 0.1, (0, 1), ())]
    r = np.array([1e-3, 2e-3, 3e-3, 4e-3])
    l = stage_cost(term_values(terms, r), np.array([5.0, 0.1]))
    assert l == pytest.approx(5 * 0.5 * (1e-6 + 4e-6) + 0.1 * 0.5 * (9e-6 + 16e-6), rel=1e-12)
    assert risk(l, 0.2) == pytest.approx((np.exp(0.2 * l) - 1) / 0.2, rel=1e-9)


def test_risk_properties():
    l = np.linspace(0.0, 5.0, 11)
    np.testing.assert_array_equal(risk(l, 0.0), l)  # identity at R = 0, exactly
    for R in (-1.0, -0.1, 1e-7, 0.5, 1.0):
        c = risk(l, R)
        assert c[0] == 0.0  # fixed point at 0
        assert np.all(c >= 0.0) and np.all(np.diff(c) > 0.0)  # non-negative, monotone
    # Near R = 0 the transform is continuous and accurate (expm1): no cancellation.
    np.testing.assert_allclose(risk(l, 1e-5), l * (1 + 0.5e-5 * l), rtol=1e-9)
    assert risk(np.array(2.0), 1e-6 * 0.5) == 2.0  # below the tolerance: exactly l


def test_total_return_is_mean_over_knots():
    costs = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 6.0]])
    np.testing.assert_array_equal(total_return(costs), [2.0, 2.0])


def test_evaluate_scores_failed_and_non_finite_rollouts_worst():
    terms, weights, nr = _terms()
    r = np.random.default_rng(2).normal(size=(4, 5, nr))
    r[2, 3, 0] = np.nan
    failed = np.array([False, True, False, False])
    ev = evaluate(terms, weights, 0.0, r, failed)
    np.testing.assert_array_equal(ev.failed, [False, True, True, False])
    assert np.isinf(ev.returns[1]) and np.isinf(ev.returns[2])
    assert np.all(np.isfinite(ev.returns[[0, 3]]))


class _LinearResidual:
    """r(x, u) = A x + B u + c: Gauss-Newton Hessians are then exact, so FD must match them."""

    def __init__(self, nr, nx, nu, seed=0):
        rng = np.random.default_rng(seed)
        self.A = rng.normal(size=(nr, nx)) * 0.5
        self.B = rng.normal(size=(nr, nu)) * 0.5
        self.c = rng.normal(size=nr) * 0.3

    def __call__(self, x, u):
        return self.A @ x + self.B @ u + self.c


def _fd_grad(f, z):
    return fd_gradient(f, z, _FD_STEP)


def _fd_hess(f, z):
    return np.stack([_fd_grad(lambda y, i=i: _fd_grad(f, y)[i], z) for i in range(z.size)])


@pytest.mark.parametrize("R", [0.0, 0.3, -0.5])
def test_derivatives_match_finite_differences(R):
    terms, weights, nr = _terms()
    nx, nu = 3, 2
    res = _LinearResidual(nr, nx, nu)
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=nx) * 0.3, rng.normal(size=nu) * 0.3

    def cost(z):
        r = res(z[:nx], z[nx:])
        return float(risk(stage_cost(term_values(terms, r), weights), R))

    d = stage_cost_derivatives(terms, weights, res(x, u), res.A, res.B)
    d = risk_derivatives(d, R)
    z = np.concatenate([x, u])
    assert d.value == pytest.approx(cost(z), rel=1e-12)
    g = _fd_grad(cost, z)
    H = _fd_hess(cost, z)
    scale = max(1.0, np.abs(H).max())
    np.testing.assert_allclose(d.x, g[:nx], atol=_TOL * scale, err_msg="c_x")
    np.testing.assert_allclose(d.u, g[nx:], atol=_TOL * scale, err_msg="c_u")
    # Finite differences of finite differences: allow 1e-4 relative to the Hessian's scale.
    np.testing.assert_allclose(d.xx, H[:nx, :nx], atol=1e-4 * scale, err_msg="c_xx")
    np.testing.assert_allclose(d.uu, H[nx:, nx:], atol=1e-4 * scale, err_msg="c_uu")
    np.testing.assert_allclose(d.xu, H[:nx, nx:], atol=1e-4 * scale, err_msg="c_xu")


@pytest.mark.parametrize("R", [0.7, -0.4])
def test_risk_derivatives_follow_the_specification_formulas(R):
    # c_z = e^{Rl} l_z and c_zw = e^{Rl} l_zw + R e^{Rl} l_z l_w^T, for every block.
    terms, weights, nr = _terms()
    res = _LinearResidual(nr, 3, 2, seed=4)
    x, u = np.full(3, 0.1), np.full(2, -0.2)
    l = stage_cost_derivatives(terms, weights, res(x, u), res.A, res.B)
    c = risk_derivatives(l, R)
    s = np.exp(R * l.value)
    assert c.value == pytest.approx(np.expm1(R * l.value) / R, rel=1e-14)
    np.testing.assert_allclose(c.x, s * l.x, rtol=1e-14)
    np.testing.assert_allclose(c.u, s * l.u, rtol=1e-14)
    np.testing.assert_allclose(c.xx, s * l.xx + R * s * np.outer(l.x, l.x), rtol=1e-14)
    np.testing.assert_allclose(c.uu, s * l.uu + R * s * np.outer(l.u, l.u), rtol=1e-14)
    np.testing.assert_allclose(c.xu, s * l.xu + R * s * np.outer(l.x, l.u), rtol=1e-14)
    # The outer products matter here: without them every Hessian block would be off.
    for block, g, h in (("xx", l.x, l.x), ("uu", l.u, l.u), ("xu", l.x, l.u)):
        assert np.abs(R * s * np.outer(g, h)).max() > 1e-3 * np.abs(getattr(c, block)).max()


def test_risk_neutral_derivatives_are_the_stage_costs():
    terms, weights, nr = _terms()
    res = _LinearResidual(nr, 3, 2, seed=6)
    l = stage_cost_derivatives(terms, weights, res(np.full(3, 0.2), np.zeros(2)), res.A, res.B)
    below = RISK_NEUTRAL_TOLERANCE * 0.5
    for R in (0.0, below, -below):
        assert risk_derivatives(l, R) is l
    # Just above the tolerance the transform is applied (and is close to the identity).
    above = risk_derivatives(l, RISK_NEUTRAL_TOLERANCE * 2)
    assert above is not l
    np.testing.assert_allclose(above.x, l.x, rtol=1e-5)


def test_stage_cost_derivatives_skip_zero_weights_exactly():
    terms, weights, nr = _terms()
    rng = np.random.default_rng(7)
    r, rx, ru = rng.normal(size=nr), rng.normal(size=(nr, 3)), rng.normal(size=(nr, 2))
    only = np.zeros_like(weights)
    only[1] = weights[1]
    d = stage_cost_derivatives(terms, only, r, rx, ru)
    single = stage_cost_derivatives(terms[1:2], weights[1:2], r, rx, ru)
    for name in ("value", "x", "u", "xx", "uu", "xu"):
        np.testing.assert_allclose(getattr(d, name), getattr(single, name), rtol=1e-14,
                                   err_msg=name)


def test_derivatives_are_vectorised_over_time():
    terms, weights, nr = _terms()
    rng = np.random.default_rng(5)
    T, nx, nu = 6, 3, 2
    r = rng.normal(size=(T, nr))
    rx, ru = rng.normal(size=(T, nr, nx)), rng.normal(size=(T, nr, nu))
    d = stage_cost_derivatives(terms, weights, r, rx, ru)
    one = stage_cost_derivatives(terms, weights, r[4], rx[4], ru[4])
    for name in ("value", "x", "u", "xx", "uu", "xu"):
        np.testing.assert_allclose(getattr(d, name)[4], getattr(one, name), rtol=1e-12)
    assert d.xx.shape == (T, nx, nx) and d.xu.shape == (T, nx, nu)


def test_risk_at_the_neutral_tolerance_is_applied():
    # MJPC's rule: the transform is skipped only strictly below the tolerance.
    l = np.array(2.0)
    assert risk(l, RISK_NEUTRAL_TOLERANCE) == pytest.approx(
        np.expm1(2.0 * RISK_NEUTRAL_TOLERANCE) / RISK_NEUTRAL_TOLERANCE, rel=1e-15)
    assert risk(l, RISK_NEUTRAL_TOLERANCE) != 2.0
    terms, weights, nr = _terms()
    res = _LinearResidual(nr, 3, 2, seed=8)
    d = stage_cost_derivatives(terms, weights, res(np.zeros(3), np.zeros(2)), res.A, res.B)
    assert risk_derivatives(d, RISK_NEUTRAL_TOLERANCE) is not d


def test_risk_returns_floats():
    assert risk(np.array([1, 2]), 0.0).dtype == np.float64
    assert risk([1, 2], 0.5).dtype == np.float64


def test_total_return_of_one_trajectory():
    assert total_return(np.array([1.0, 2.0, 6.0])) == 3.0


def test_scoring_non_finite_and_huge_costs_raises_no_warnings():
    # Diverged rollouts are expected while planning: scoring them must stay silent (no
    # RuntimeWarning per iteration in a server's log), and overflow is a failed rollout.
    terms, weights, nr = _terms()
    r = np.random.default_rng(9).normal(size=(3, 4, nr))
    r[0, 1, 0] = np.nan
    r[1, 2, 0] = 1e200  # its square overflows
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ev = evaluate(terms, weights, 1.0, r, np.zeros(3, dtype=bool))
        big = risk(np.array([1e6]), 10.0)
    np.testing.assert_array_equal(ev.failed, [True, True, False])
    assert big[0] == np.inf


def test_unit_weights_are_not_skipped():
    terms, weights, nr = _terms()
    rng = np.random.default_rng(10)
    r, rx, ru = rng.normal(size=nr), rng.normal(size=(nr, 3)), rng.normal(size=(nr, 2))
    ones = np.ones_like(weights)
    d = stage_cost_derivatives(terms, ones, r, rx, ru)
    parts = [stage_cost_derivatives(terms[i:i + 1], ones[i:i + 1], r, rx, ru)
             for i in range(len(terms))]
    for name in ("value", "x", "u", "xx", "uu", "xu"):
        np.testing.assert_allclose(getattr(d, name), sum(getattr(p, name) for p in parts),
                                   rtol=1e-13, err_msg=name)
    assert d.value == pytest.approx(float(stage_cost(term_values(terms, r), ones)), rel=1e-13)
