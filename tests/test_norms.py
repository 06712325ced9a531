"""Norms: values against their definitions, analytic derivatives against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import fd_gradient
from recede.server.norms import NORM_PARAMETER_COUNT, NormType, norm_derivatives, norm_value

# Central differences with step 1e-6 are accurate to ~1e-9 relative on these smooth functions;
# 1e-6 leaves room for round-off in the Hessian (differences of gradients).
_FD_STEP = 1e-6
_GRAD_TOL = 1e-6
_HESS_TOL = 1e-5

PARAMS = {
    NormType.NULL: (),
    NormType.QUADRATIC: (),
    NormType.L22: (0.1, 2.0),
    NormType.L2: (0.1,),
    NormType.COSH: (0.3,),
    NormType.POWER: (3.0,),
    NormType.SMOOTH_ABS: (0.1,),
    NormType.SMOOTH_ABS2: (0.1, 2.0),
    NormType.RECTIFY: (0.1,),
}
# Extra parameter sets that exercise the non-trivial exponents.
EXTRA = [(NormType.L22, (0.05, 4.0)), (NormType.SMOOTH_ABS2, (0.2, 4.0)), (NormType.POWER, (2.5,))]
CASES = [(n, p) for n, p in PARAMS.items()] + EXTRA
POINTS = [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [1.0, 1.0], [-1.0, -1.0], [0.3, -0.7]]


def _fd_gradient(f, r):
    return fd_gradient(f, r, _FD_STEP)


def test_parameter_counts_cover_every_norm():
    assert set(NORM_PARAMETER_COUNT) == set(NormType)
    for norm, params in PARAMS.items():
        assert len(params) == NORM_PARAMETER_COUNT[norm]


@pytest.mark.parametrize("norm,params", CASES, ids=lambda c: str(c))
@pytest.mark.parametrize("point", POINTS)
def test_gradient_and_hessian_match_finite_differences(norm, params, point):
    r = np.array(point[:1] if norm is NormType.NULL else point)
    if norm in (NormType.POWER,) and np.any(r == 0) and params[0] < 3:
        pytest.skip("the power norm's Hessian is not differentiable at 0 for p < 3")
    d = norm_derivatives(norm, r, params)
    value = lambda x: float(norm_value(norm, x, params))  # noqa: E731
    grad = lambda x: norm_derivatives(norm, x, params).gradient  # noqa: E731
    np.testing.assert_allclose(d.value, value(r), rtol=1e-12, err_msg="value")
    scale = max(1.0, np.abs(d.gradient).max())
    np.testing.assert_allclose(d.gradient, _fd_gradient(value, r), atol=_GRAD_TOL * scale,
                               err_msg=f"gradient of {norm.name}")
    fd_hessian = np.stack([_fd_gradient(lambda x, i=i: grad(x)[i], r) for i in range(r.size)])
    scale = max(1.0, np.abs(d.hessian).max())
    np.testing.assert_allclose(d.hessian, fd_hessian, atol=_HESS_TOL * scale,
                               err_msg=f"Hessian of {norm.name}")


def test_values_match_definitions():
    r = np.array([0.3, -0.4])  # |r| = 0.5
    p = 0.1
    assert norm_value(NormType.QUADRATIC, r) == pytest.approx(0.125)
    assert norm_value(NormType.L2, r, (p,)) == pytest.approx(np.sqrt(0.25 + 0.01) - 0.1)
    assert norm_value(NormType.L22, r, (p, 2.0)) == pytest.approx(np.sqrt(0.25 + 0.01) - 0.1)
    assert norm_value(NormType.L22, r, (p, 4.0)) == pytest.approx((0.5**4 + p**4) ** 0.25 - p)
    assert norm_value(NormType.COSH, r, (p,)) == pytest.approx(
        sum(p * p * (np.cosh(x / p) - 1) for x in r))
    assert norm_value(NormType.POWER, r, (3.0,)) == pytest.approx(0.3**3 + 0.4**3)
    assert norm_value(NormType.SMOOTH_ABS, r, (p,)) == pytest.approx(
        sum(np.sqrt(x * x + p * p) - p for x in r))
    assert norm_value(NormType.SMOOTH_ABS2, r, (p, 3.0)) == pytest.approx(
        sum((abs(x) ** 3 + p**3) ** (1 / 3) - p for x in r))
    assert norm_value(NormType.RECTIFY, r, (p,)) == pytest.approx(
        sum(p * np.log1p(np.exp(x / p)) for x in r))
    assert norm_value(NormType.NULL, np.array([-2.5])) == -2.5


def test_norms_are_zero_at_zero_and_positive_elsewhere():
    for norm, params in PARAMS.items():
        if norm in (NormType.NULL, NormType.RECTIFY):
            continue  # null is signed; softplus is positive at 0 by definition
        assert norm_value(norm, np.zeros(3), params) == pytest.approx(0.0, abs=1e-15)
        assert norm_value(norm, np.full(3, 0.2), params) > 0.0


@pytest.mark.parametrize("norm,params", CASES, ids=lambda c: str(c))
def test_vectorised_over_leading_axes(norm, params):
    rng = np.random.default_rng(0)
    n = 1 if norm is NormType.NULL else 3
    r = rng.normal(size=(4, 5, n))
    d = norm_derivatives(norm, r, params)
    assert d.value.shape == (4, 5) and d.gradient.shape == (4, 5, n)
    assert d.hessian.shape == (4, 5, n, n)
    single = norm_derivatives(norm, r[2, 3], params)
    np.testing.assert_allclose(d.value[2, 3], single.value, rtol=1e-14)
    np.testing.assert_allclose(d.gradient[2, 3], single.gradient, rtol=1e-14)
    np.testing.assert_allclose(d.hessian[2, 3], single.hessian, rtol=1e-14)


def test_large_residuals_do_not_overflow():
    r = np.array([1e3, -1e3])
    assert np.isfinite(norm_value(NormType.RECTIFY, r, (0.1,)))
    d = norm_derivatives(NormType.RECTIFY, r, (0.1,))
    assert np.all(np.isfinite(d.gradient)) and np.all(np.isfinite(d.hessian))
