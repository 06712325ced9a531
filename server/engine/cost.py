"""Stage costs, the risk transform, the total return and their derivatives.

The formulas are the specification's ("Cost Function" and "Cost Derivatives"):

* stage cost ``l(x, u) = sum_i w_i n_i(r_i(x, u))``;
* risk transform ``c = rho(l; R) = (exp(R l) - 1) / R``, exactly ``l`` at ``R = 0``;
* total return of a trajectory with knots ``t = 0 .. T-1``:
  ``J = (1/T) sum_t rho(l(x_t, u_t); R)``. The mean (not the sum) is MJPC's convention, so cost
  weights carry over from MJPC tasks unchanged, and returns of different horizons compare.
* gradients ``l_x = sum_i w_i J_i^T dn_i/dr`` and Gauss-Newton Hessians
  ``l_xx ~ sum_i w_i J_i^T d2n_i/dr2 J_i`` (likewise ``l_u``, ``l_uu``, ``l_xu``), with
  ``J_i = dr_i/dx`` or ``dr_i/du``; and for ``c``: ``c_x = e^{Rl} l_x``,
  ``c_xx ~ e^{Rl} l_xx + R e^{Rl} l_x l_x^T`` (likewise for ``u`` and ``xu``).

Everything is vectorised over leading ``(batch, time)`` axes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from recede.server.engine.norms import norm_derivatives, value_kernel
from recede.server.engine.spec import CostTerm

# Below this |R| the transform is the identity, as in MJPC (kRiskNeutralTolerance).
RISK_NEUTRAL_TOLERANCE = 1e-6


def term_values(terms: Sequence[CostTerm], residual: np.ndarray) -> np.ndarray:
    """Unweighted norm of every cost term.

    Args:
        terms: the task's cost terms, in residual order.
        residual: ``(..., nr)`` stacked residuals.

    Returns:
        ``(..., M)`` values ``n_i(r_i)``.
    """
    out = np.empty(residual.shape[:-1] + (len(terms),))
    for i, term in enumerate(terms):
        out[..., i] = value_kernel(term.norm, term.params)(residual[..., term.slice])
    return out


def stage_cost(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``l = sum_i w_i n_i``.

    Args:
        values: ``(..., M)`` unweighted term values.
        weights: ``(M,)`` weights.

    Returns:
        ``(...)`` stage costs.
    """
    return values @ weights


def risk(l: np.ndarray, R: float) -> np.ndarray:
    """The risk transform ``rho(l; R) = (exp(R l) - 1) / R``.

    ``expm1`` keeps it accurate for small ``R l``; at ``|R| < 1e-6`` it returns ``l`` itself.

    Args:
        l: stage costs, any shape.
        R: the risk parameter (> 0 risk-averse, < 0 risk-seeking).

    Returns:
        The transformed costs, same shape.
    """
    l = np.asarray(l, dtype=float)
    if abs(R) < RISK_NEUTRAL_TOLERANCE:
        return l
    with np.errstate(over="ignore"):
        return np.expm1(R * l) / R


def total_return(costs: np.ndarray) -> np.ndarray:
    """The total return of trajectories: the mean of ``rho(l)`` over knots.

    Args:
        costs: ``(..., T)`` transformed stage costs.

    Returns:
        ``(...)`` returns.
    """
    return np.add.reduce(costs, axis=-1) / costs.shape[-1]


@dataclass(frozen=True)
class CostDerivatives:
    """A stage cost and its derivatives at each knot.

    Attributes:
        value: ``(...)`` the cost.
        x: ``(..., nx)`` gradient in the state.
        u: ``(..., nu)`` gradient in the action.
        xx: ``(..., nx, nx)`` Gauss-Newton Hessian in the state.
        uu: ``(..., nu, nu)`` Gauss-Newton Hessian in the action.
        xu: ``(..., nx, nu)`` Gauss-Newton cross term.
    """

    value: np.ndarray
    x: np.ndarray
    u: np.ndarray
    xx: np.ndarray
    uu: np.ndarray
    xu: np.ndarray


def stage_cost_derivatives(
    terms: Sequence[CostTerm],
    weights: np.ndarray,
    residual: np.ndarray,
    residual_x: np.ndarray,
    residual_u: np.ndarray,
) -> CostDerivatives:
    """Gradients and Gauss-Newton Hessians of ``l`` from residual Jacobians.

    Args:
        terms: the cost terms.
        weights: ``(M,)`` weights.
        residual: ``(..., nr)`` residuals.
        residual_x: ``(..., nr, nx)`` dr/dx.
        residual_u: ``(..., nr, nu)`` dr/du.

    Returns:
        The derivatives of ``l``.
    """
    lead = residual.shape[:-1]
    nx, nu = residual_x.shape[-1], residual_u.shape[-1]
    value = np.zeros(lead)
    lx, lu = np.zeros(lead + (nx,)), np.zeros(lead + (nu,))
    lxx, luu = np.zeros(lead + (nx, nx)), np.zeros(lead + (nu, nu))
    lxu = np.zeros(lead + (nx, nu))
    for term, w in zip(terms, weights):
        if w == 0.0:
            continue
        d = norm_derivatives(term.norm, residual[..., term.slice], term.params)
        jx, ju = residual_x[..., term.slice, :], residual_u[..., term.slice, :]
        # Batched matrix products (much faster than einsum for these shapes).
        g = d.gradient[..., None, :]
        jxT, juT = np.swapaxes(jx, -1, -2), np.swapaxes(ju, -1, -2)
        value += w * d.value
        lx += w * (g @ jx)[..., 0, :]
        lu += w * (g @ ju)[..., 0, :]
        if d.diagonal is not None:  # diagonal Hessian: scale rows instead of a dense product
            hjx, hju = d.diagonal[..., None] * jx, d.diagonal[..., None] * ju
        else:
            hjx, hju = d.hessian @ jx, d.hessian @ ju
        lxx += w * (jxT @ hjx)
        luu += w * (juT @ hju)
        lxu += w * (jxT @ hju)
    return CostDerivatives(value, lx, lu, lxx, luu, lxu)


def risk_derivatives(d: CostDerivatives, R: float) -> CostDerivatives:
    """Derivatives of ``c = rho(l; R)`` from those of ``l`` (chain rule, Gauss-Newton).

    Args:
        d: derivatives of the stage cost ``l``.
        R: the risk parameter.

    Returns:
        The derivatives of ``c``: ``c_x = e^{Rl} l_x`` and
        ``c_xx ~ e^{Rl} l_xx + R e^{Rl} l_x l_x^T`` (likewise ``u``, ``xu``).
    """
    if abs(R) < RISK_NEUTRAL_TOLERANCE:
        return d
    s = np.exp(R * d.value)
    s1, s2 = s[..., None], (R * s)[..., None, None]
    return CostDerivatives(
        value=risk(d.value, R),
        x=s1 * d.x,
        u=s1 * d.u,
        xx=s1[..., None] * d.xx + s2 * d.x[..., :, None] * d.x[..., None, :],
        uu=s1[..., None] * d.uu + s2 * d.u[..., :, None] * d.u[..., None, :],
        xu=s1[..., None] * d.xu + s2 * d.x[..., :, None] * d.u[..., None, :],
    )


@dataclass(frozen=True)
class Evaluation:
    """Costs of a batch of rollouts.

    Attributes:
        term_values: ``(B, T, M)`` unweighted term values.
        costs: ``(B, T)`` risk-transformed stage costs ``rho(l)``.
        returns: ``(B,)`` total returns; ``inf`` for failed rollouts.
        failed: ``(B,)`` rollouts that diverged or produced non-finite costs.
    """

    term_values: np.ndarray
    costs: np.ndarray
    returns: np.ndarray
    failed: np.ndarray


def evaluate(
    terms: Sequence[CostTerm],
    weights: np.ndarray,
    R: float,
    residual: np.ndarray,
    failed: np.ndarray,
) -> Evaluation:
    """Scores rollouts: term values, stage costs, the risk transform and total returns.

    Args:
        terms: the cost terms.
        weights: ``(M,)`` weights.
        R: the risk parameter.
        residual: ``(B, T, nr)`` residuals.
        failed: ``(B,)`` rollouts already known to have diverged.

    Returns:
        The evaluation; failed or non-finite rollouts score ``inf`` (worst).
    """
    with np.errstate(all="ignore"):
        values = term_values(terms, residual)
        costs = risk(stage_cost(values, weights), R)
        returns = total_return(costs)
    failed = failed | ~np.isfinite(returns)
    returns = np.where(failed, np.inf, returns)
    return Evaluation(values, costs, returns, failed)
