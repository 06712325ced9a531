"""The nine cost norms of MJPC, with analytic gradients and Hessians.

A norm ``n(r)`` maps a term's residual vector ``r`` (its last axis, length ``n``) to a non-negative
scalar that is smallest at ``r = 0``. Every function here is vectorised over any leading axes, so
one call evaluates a whole ``(batch, time)`` rollout.

The ids are MJPC's ``NormType`` (id 4 is intentionally unused there, and here):

==== ============== ====== ==============================================================
 id   name           params value ``y``
==== ============== ====== ==============================================================
 -1   null           0      ``r_0`` (dim must be 1; may be negative)
  0   quadratic      0      ``1/2 |r|^2``
  1   l22            p, q   ``(|r|^q + p^q)^(1/q) - p``
  2   l2             p      ``sqrt(|r|^2 + p^2) - p``
  3   cosh           p      ``sum p^2 (cosh(r_i/p) - 1)``
  5   power          p      ``sum |r_i|^p``
  6   smooth_abs     p      ``sum sqrt(r_i^2 + p^2) - p``
  7   smooth_abs2    p, q   ``sum (|r_i|^q + p^q)^(1/q) - p``
  8   rectify        p      ``sum p log(1 + exp(r_i/p))`` (softplus)
==== ============== ====== ==============================================================

Where a Hessian is unbounded (``power`` with ``p < 2`` or ``l22``/``smooth_abs2`` with ``q < 2``,
at a zero residual) it is reported as 0 there, so Gauss-Newton Hessians stay finite.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

# Floor for squared norms that appear in denominators (MJPC uses mjMINVAL = 1e-15).
_MIN_VALUE = 1e-15


class NormType(enum.IntEnum):
    """MJPC's norm ids, as written first in a cost term's ``user`` attribute."""

    NULL = -1
    QUADRATIC = 0
    L22 = 1
    L2 = 2
    COSH = 3
    POWER = 5
    SMOOTH_ABS = 6
    SMOOTH_ABS2 = 7
    RECTIFY = 8


#: Number of parameters each norm reads from the ``user`` attribute (after the weight bounds).
NORM_PARAMETER_COUNT: dict[NormType, int] = {
    NormType.NULL: 0,
    NormType.QUADRATIC: 0,
    NormType.L22: 2,
    NormType.L2: 1,
    NormType.COSH: 1,
    NormType.POWER: 1,
    NormType.SMOOTH_ABS: 1,
    NormType.SMOOTH_ABS2: 2,
    NormType.RECTIFY: 1,
}


@dataclass(frozen=True)
class NormDerivatives:
    """A norm's value and derivatives at a batch of residuals.

    Attributes:
        value: ``(...)`` norm values.
        gradient: ``(..., n)`` dn/dr.
        hessian: ``(..., n, n)`` d2n/dr2.
        diagonal: ``(..., n)`` the Hessian's diagonal when the Hessian is diagonal (norms that
            sum a function of each entry), else None; lets callers skip dense products.
    """

    value: np.ndarray
    gradient: np.ndarray
    hessian: np.ndarray
    diagonal: np.ndarray | None = None


def norm_value(norm: NormType | int, r: np.ndarray, params: tuple[float, ...] = ()) -> np.ndarray:
    """Evaluates a norm over the last axis.

    Args:
        norm: the norm id.
        r: ``(..., n)`` residuals.
        params: the norm's parameters (see the module table).

    Returns:
        ``(...)`` values.
    """
    return value_kernel(NormType(norm), tuple(params))(np.asarray(r, dtype=float))


@lru_cache(maxsize=None)
def value_kernel(norm: NormType, params: tuple[float, ...]) -> Callable[[np.ndarray], np.ndarray]:
    """A function ``r (..., n) -> (...)`` for one norm and parameter set, built once.

    Planners score every rollout through these, so each kernel is a few numpy calls with the
    parameters already bound.
    """
    p = params[0] if params else 0.0
    if norm is NormType.NULL:
        return lambda r: r[..., 0].copy()
    if norm is NormType.QUADRATIC:
        return lambda r: 0.5 * np.add.reduce(r * r, axis=-1)
    if norm is NormType.L22:
        q = params[1]
        return lambda r: (np.add.reduce(r * r, axis=-1) ** (0.5 * q) + p**q) ** (1.0 / q) - p
    if norm is NormType.L2:
        return lambda r: np.sqrt(np.add.reduce(r * r, axis=-1) + p * p) - p
    if norm is NormType.COSH:
        return lambda r: p * p * np.add.reduce(np.cosh(r / p) - 1.0, axis=-1)
    if norm is NormType.POWER:
        return lambda r: np.add.reduce(np.abs(r) ** p, axis=-1)
    if norm is NormType.SMOOTH_ABS:
        return lambda r: np.add.reduce(np.sqrt(r * r + p * p) - p, axis=-1)
    if norm is NormType.SMOOTH_ABS2:
        q = params[1]
        return lambda r: np.add.reduce((np.abs(r) ** q + p**q) ** (1.0 / q) - p, axis=-1)
    # RECTIFY: softplus, written with logaddexp so large r/p cannot overflow.
    return lambda r: p * np.add.reduce(np.logaddexp(0.0, r / p), axis=-1)


def norm_derivatives(
    norm: NormType | int, r: np.ndarray, params: tuple[float, ...] = ()
) -> NormDerivatives:
    """Evaluates a norm with its analytic gradient and Hessian.

    Args:
        norm: the norm id.
        r: ``(..., n)`` residuals.
        params: the norm's parameters.

    Returns:
        The value ``(...)``, gradient ``(..., n)`` and Hessian ``(..., n, n)``.
    """
    norm = NormType(norm)
    r = np.asarray(r, dtype=float)
    n = r.shape[-1]
    p = params[0] if params else 0.0
    eye = np.eye(n)
    value = norm_value(norm, r, params)

    if norm is NormType.NULL:
        gradient = np.ones_like(r)
        return NormDerivatives(value, gradient, np.zeros(r.shape + (n,)))
    if norm is NormType.QUADRATIC:
        return NormDerivatives(value, r.copy(), np.broadcast_to(eye, r.shape + (n,)).copy(),
                               np.ones_like(r))
    if norm is NormType.L22:
        q = params[1]
        c = np.einsum("...i,...i->...", r, r)
        c_safe = np.maximum(c, _MIN_VALUE)
        a = c ** (0.5 * q) + p**q
        s = a ** (1.0 / q)
        d = c_safe ** (0.5 * q - 1.0)
        b = s * d / a
        gradient = b[..., None] * r
        scale = (1.0 - q) * d / a + (q - 2.0) / c_safe
        outer = r[..., :, None] * r[..., None, :]
        hessian = b[..., None, None] * (eye + outer * scale[..., None, None])
        if q < 2.0:
            # The Hessian is unbounded at r = 0; report 0 there (see module docstring).
            hessian = np.where((c > 0.0)[..., None, None], hessian, 0.0)
        return NormDerivatives(value, gradient, hessian)
    if norm is NormType.L2:
        # s >= p > 0: norm parameters are positive (checked when the task is parsed).
        inv_s = 1.0 / np.sqrt(np.einsum("...i,...i->...", r, r) + p * p)
        gradient = r * inv_s[..., None]
        outer = gradient[..., :, None] * gradient[..., None, :]
        hessian = (eye - outer) * inv_s[..., None, None]
        return NormDerivatives(value, gradient, hessian)

    # The remaining norms are sums of scalar functions: diagonal Hessians.
    if norm is NormType.COSH:
        gradient = p * np.sinh(r / p)
        diagonal = np.cosh(r / p)
    elif norm is NormType.POWER:
        a = np.abs(r)
        gradient = np.sign(r) * p * a ** (p - 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):  # 0 ** (p - 2); 0 * inf at p = 1
            diagonal = p * (p - 1.0) * a ** (p - 2.0)
        diagonal = np.where(np.isfinite(diagonal), diagonal, 0.0)
    elif norm is NormType.SMOOTH_ABS:
        s = np.sqrt(r * r + p * p)
        gradient = r / s
        diagonal = (1.0 - gradient * gradient) / s
    elif norm is NormType.SMOOTH_ABS2:
        q = params[1]
        a = np.abs(r)
        d = a**q
        e = d + p**q
        s = e ** (1.0 / q)
        with np.errstate(divide="ignore"):  # 0 ** (q - 2) for q < 2; s, e > 0 (never 0 * inf)
            c = s * a ** (q - 2.0) / e
        c = np.where(np.isfinite(c), c, 0.0)
        gradient = c * r
        diagonal = c * (q - 1.0) * (1.0 - d / e)
    else:  # RECTIFY
        x = r / p
        sigma = 0.5 * (1.0 + np.tanh(0.5 * x))  # the logistic function, overflow-free
        gradient = sigma
        diagonal = sigma * (1.0 - sigma) / p
    hessian = diagonal[..., :, None] * eye
    return NormDerivatives(value, gradient, hessian, diagonal)
