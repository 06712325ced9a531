"""Norms: values against their definitions, analytic derivatives against finite differences."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import fd_gradient

from recede.server.engine.norms import (
    NORM_PARAMETER_COUNT,
    NormType,
    norm_derivatives,
    norm_value,
    value_kernel,
)

# Central differences with step 1e-6 are accurate to ~1e-9 relative on these smooth functions;
# 1e-6 leaves room for round-off in the Hessian (differences of gradients).
_FD_STEP = 1e-6
_GRAD_TOL = 1e-6
_HESS_TOL = 1e-5
# At r = 0 the floor on squared norms (1e-15) leaves l22 with q = 4 a curvature of 1e-15 / p^3
# (8e-12 at p = 0.05) where the exact value is 0; anything this small is the floor, not a bug.
_ZERO_TOL = 1e-10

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
# Extra parameter sets that exercise the non-trivial exponents, including those below 2 (where
# the Hessian is unbounded at a zero entry) and between 2 and 3.
EXTRA = [(NormType.L22, (0.05, 4.0)), (NormType.SMOOTH_ABS2, (0.2, 4.0)), (NormType.POWER, (2.5,)),
         (NormType.POWER, (1.5,)), (NormType.L22, (0.1, 1.5)), (NormType.SMOOTH_ABS2, (0.1, 1.5)),
         (NormType.POWER, (2.0,)), (NormType.SMOOTH_ABS2, (0.2, 2.0)), (NormType.POWER, (1.0,))]
CASES = [(n, p) for n, p in PARAMS.items()] + EXTRA
POINTS = [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [1.0, 1.0], [-1.0, -1.0], [0.3, -0.7]]


def _smooth_at(norm, params, point) -> bool:
    """Whether finite differences of the gradient can check the Hessian at ``point``.

    Entrywise powers ``|r_i|^p`` (power, smooth_abs2 with exponent ``q``) have a Hessian that is
    unbounded (exponent < 2) or only Hoelder-continuous (2 < exponent < 3) at a zero entry, and
    l22 likewise at ``r = 0``; central differences are then off by ``step^(exponent-2)``, so
    those points are checked against exact values in ``test_exact_values_at_zero`` instead.
    """
    if norm is NormType.POWER:
        exponent, entrywise = params[0], True
    elif norm is NormType.SMOOTH_ABS2:
        exponent, entrywise = params[1], True
    elif norm is NormType.L22:
        exponent, entrywise = params[1], False
    else:
        return True
    if exponent == 2.0 or exponent >= 3.0:
        return True
    zero = np.any(np.asarray(point) == 0.0) if entrywise else np.all(np.asarray(point) == 0.0)
    return not zero


DIAGONAL = {NormType.QUADRATIC, NormType.COSH, NormType.POWER, NormType.SMOOTH_ABS,
            NormType.SMOOTH_ABS2, NormType.RECTIFY}
FD_CASES = [(n, p, x) for n, p in CASES for x in POINTS if _smooth_at(n, p, x)]


def _fd_gradient(f, r):
    return fd_gradient(f, r, _FD_STEP)


def test_parameter_counts_cover_every_norm():
    assert set(NORM_PARAMETER_COUNT) == set(NormType)
    for norm, params in PARAMS.items():
        assert len(params) == NORM_PARAMETER_COUNT[norm]


@pytest.mark.parametrize("norm,params,point", FD_CASES, ids=lambda c: str(c))
def test_gradient_and_hessian_match_finite_differences(norm, params, point):
    r = np.array(point[:1] if norm is NormType.NULL else point)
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
    # Norms that sum a function of each entry (and the quadratic) report their Hessian's
    # diagonal, which callers use instead of dense products.
    if norm in DIAGONAL:
        np.testing.assert_array_equal(d.hessian, np.diag(d.diagonal), err_msg="diagonal")
    else:
        assert d.diagonal is None


# Exact value, gradient and Hessian diagonal at r = (0, 0), derived by hand from each definition.
# Where the true Hessian is unbounded (exponent < 2) the norm reports 0 (the module's contract);
# l2, smooth_abs, l22 and smooth_abs2 with exponent 2 have curvature 1/p; cosh has 1, softplus
# sigma'(0) / p = 1 / (4 p); exponents above 2 have none.
ZERO_CASES = [
    (NormType.NULL, (), 0.0, 1.0, 0.0),
    (NormType.QUADRATIC, (), 0.0, 0.0, 1.0),
    (NormType.L22, (0.1, 2.0), 0.0, 0.0, 10.0),
    (NormType.L22, (0.05, 4.0), 0.0, 0.0, 0.0),
    (NormType.L22, (0.1, 1.5), 0.0, 0.0, 0.0),
    (NormType.L2, (0.1,), 0.0, 0.0, 10.0),
    (NormType.COSH, (0.3,), 0.0, 0.0, 1.0),
    (NormType.POWER, (3.0,), 0.0, 0.0, 0.0),
    (NormType.POWER, (2.5,), 0.0, 0.0, 0.0),
    (NormType.POWER, (2.0,), 0.0, 0.0, 2.0),
    (NormType.POWER, (1.5,), 0.0, 0.0, 0.0),
    (NormType.POWER, (1.0,), 0.0, 0.0, 0.0),
    (NormType.SMOOTH_ABS, (0.1,), 0.0, 0.0, 10.0),
    (NormType.SMOOTH_ABS2, (0.2, 2.0), 0.0, 0.0, 5.0),
    (NormType.SMOOTH_ABS2, (0.2, 4.0), 0.0, 0.0, 0.0),
    (NormType.SMOOTH_ABS2, (0.1, 1.5), 0.0, 0.0, 0.0),
    (NormType.RECTIFY, (0.1,), 2 * 0.1 * np.log(2.0), 0.5, 2.5),
]


@pytest.mark.parametrize("norm,params,value,gradient,curvature", ZERO_CASES,
                         ids=lambda c: str(c))
def test_exact_values_at_zero(norm, params, value, gradient, curvature):
    n = 1 if norm is NormType.NULL else 2
    d = norm_derivatives(norm, np.zeros(n), params)
    assert np.all(np.isfinite(d.hessian))
    np.testing.assert_allclose(d.value, value, atol=_ZERO_TOL, err_msg="value")
    np.testing.assert_allclose(d.gradient, np.full(n, gradient), atol=_ZERO_TOL, err_msg="gradient")
    np.testing.assert_allclose(d.hessian, curvature * np.eye(n), atol=_ZERO_TOL, err_msg="Hessian")
    # A zero entry next to a non-zero one: entrywise norms keep the same curvature there.
    if norm in (NormType.POWER, NormType.SMOOTH_ABS2):
        d = norm_derivatives(norm, np.array([0.0, 0.7]), params)
        assert d.gradient[0] == 0.0 and d.hessian[0, 0] == pytest.approx(curvature, abs=_ZERO_TOL)
        assert d.hessian[0, 1] == 0.0 and np.isfinite(d.hessian).all()


def test_unbounded_curvature_is_large_near_zero():
    # Exponents below 2: the curvature grows without bound as an entry goes to 0, which is why
    # the reported 0 at exactly 0 is a convention, not a limit. Checked against the formula.
    for norm, params, q in [(NormType.POWER, (1.5,), 1.5), (NormType.SMOOTH_ABS2, (0.1, 1.5), 1.5)]:
        x = 1e-8
        d = norm_derivatives(norm, np.array([x]), params)
        if norm is NormType.POWER:
            expected = q * (q - 1) * x ** (q - 2)
        else:
            p = params[0]
            e = x**q + p**q
            expected = (q - 1) * e ** (1 / q) * x ** (q - 2) / e * (1 - x**q / e)
        assert d.hessian[0, 0] == pytest.approx(expected, rel=1e-9) and expected > 1e3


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


@pytest.fixture(autouse=True)
def _fresh_kernels():
    """Builds every value kernel inside the test that uses it (they are cached per process)."""
    value_kernel.cache_clear()
    yield
    value_kernel.cache_clear()


@pytest.mark.parametrize("norm,params", CASES, ids=lambda c: str(c))
def test_integer_residuals_are_read_as_floats(norm, params):
    r = np.array([[1, -2], [0, 3]])[..., :1 if norm is NormType.NULL else 2]
    d = norm_derivatives(norm, r, params)
    f = norm_derivatives(norm, r.astype(float), params)
    assert d.value.dtype == d.gradient.dtype == d.hessian.dtype == np.float64
    np.testing.assert_array_equal(d.value, f.value)
    np.testing.assert_array_equal(d.gradient, f.gradient)
    np.testing.assert_array_equal(norm_value(norm, r, params), f.value)
    assert norm_value(norm, r.tolist(), params).dtype == np.float64


@pytest.mark.parametrize("norm,params,value,gradient,curvature", ZERO_CASES,
                         ids=lambda c: str(c))
def test_zero_residuals_raise_no_warnings(norm, params, value, gradient, curvature):
    # Powers below 2 divide by zero at r = 0 internally; that must stay silent (it happens at
    # every knot where a term is satisfied).
    n = 1 if norm is NormType.NULL else 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        norm_derivatives(norm, np.zeros((2, n)), params)
        norm_derivatives(norm, np.array([[0.0] * (n - 1) + [0.5]]), params)
