"""The iLQG backward pass: a Riccati recursion with regularisation and box-constrained actions.

Given the linearised dynamics ``dx' = A dx + B du`` and the quadratic cost model along a nominal
trajectory (:class:`~recede.server.engine.derivatives.Derivatives`), it computes per step an action
change ``k_t`` and a feedback gain ``K_t`` (``du = k_t + K_t dx``) that minimise the local model,
and the expected change of the total return. Actions are bounded: each step solves a box QP by
projected Newton, and a clamped action gets a zero row of feedback, since it cannot respond to the
state.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from recede.server.engine.cost import CostDerivatives

# Projected-Newton settings (as Tassa et al. 2014 and MJPC's mju_boxQP).
_BOXQP_MAX_ITERATIONS = 100
_BOXQP_MIN_GRADIENT = 1e-8
_BOXQP_MIN_RELATIVE_IMPROVEMENT = 1e-8
_BOXQP_STEP_DECREASE = 0.6
_BOXQP_MIN_STEP = 1e-22
_BOXQP_ARMIJO = 0.1


class Regularization(enum.IntEnum):
    """Where the backward pass adds ``mu`` (MJPC's ``ilqg_regularization_type``)."""

    CONTROL = 0  # Quu + mu I
    STATE_CONTROL = 1  # Qxu + mu A^T B, Quu + mu B^T B
    VALUE = 2  # Vxx + mu I inside Qxu and Quu
    NONE = 3


@dataclass(frozen=True)
class BoxQPResult:
    """Solution of ``min 1/2 x^T H x + g^T x`` subject to ``lower <= x <= upper``.

    Attributes:
        x: ``(n,)`` the minimiser.
        free: ``(n,)`` True where no bound is active.
    """

    x: np.ndarray
    free: np.ndarray


def box_qp(
    H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray,
    x0: np.ndarray | None = None, positive_definite: bool = False,
) -> BoxQPResult | None:
    """Projected-Newton box QP.

    Each iteration fixes the coordinates whose bound is active (at the bound, gradient pointing
    out), takes the Newton step on the others and backtracks (Armijo) along its projection.

    Args:
        H: ``(n, n)`` symmetric Hessian.
        g: ``(n,)`` gradient.
        lower: ``(n,)`` lower bounds.
        upper: ``(n,)`` upper bounds (``lower <= upper``).
        x0: warm start; zeros if None (either clamped into the box).
        positive_definite: ``H`` is known to be positive definite, so every free block is too
            (principal submatrices) and the checks are skipped.

    Returns:
        The solution, or None if ``H`` is not positive definite on the free set.
    """
    n = g.shape[0]
    x = np.minimum(np.maximum(np.zeros(n) if x0 is None else x0, lower), upper)  # in the box
    Hx = H @ x
    value = x @ (0.5 * Hx + g)
    checked = None  # the free set whose sub-Hessian is known to be positive definite

    for _ in range(_BOXQP_MAX_ITERATIONS):
        grad = g + Hx
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        if clamped.all():
            break
        idx = np.flatnonzero(~clamped)
        H_free, grad_free = H[idx[:, None], idx], grad[idx]
        if grad_free @ grad_free < _BOXQP_MIN_GRADIENT**2:
            break
        if not positive_definite and (checked is None or not np.array_equal(checked, idx)):
            try:
                np.linalg.cholesky(H_free)
            except np.linalg.LinAlgError:
                return None
            checked = idx
        step = np.zeros(n)
        step[idx] = -np.linalg.solve(H_free, grad_free)  # Newton on the free coordinates
        sdotg = step[idx] @ grad_free
        alpha = 1.0
        while True:
            candidate = np.minimum(np.maximum(x + alpha * step, lower), upper)
            H_candidate = H @ candidate
            new_value = candidate @ (0.5 * H_candidate + g)
            if new_value - value <= _BOXQP_ARMIJO * alpha * sdotg:
                break
            alpha *= _BOXQP_STEP_DECREASE
            if alpha < _BOXQP_MIN_STEP:
                return BoxQPResult(x, ~clamped)
        improvement = value - new_value
        x, Hx, value = candidate, H_candidate, new_value
        if improvement < _BOXQP_MIN_RELATIVE_IMPROVEMENT * abs(value):
            break
    grad = g + Hx
    free = ~(((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0)))
    return BoxQPResult(x, free)


@dataclass(frozen=True)
class BackwardPass:
    """Result of a successful backward pass over ``T`` knots.

    Attributes:
        k: ``(T-1, nu)`` action changes.
        K: ``(T-1, nu, nx)`` feedback gains.
        expected: ``(2,)`` terms of the expected change of the return:
            ``alpha * expected[0] + alpha**2 * expected[1]`` for step size ``alpha``.
        Vx: ``(nx,)`` value gradient at the first knot.
        Vxx: ``(nx, nx)`` value Hessian at the first knot.
    """

    k: np.ndarray
    K: np.ndarray
    expected: np.ndarray
    Vx: np.ndarray
    Vxx: np.ndarray


def backward_pass(
    A: np.ndarray,
    B: np.ndarray,
    cost: CostDerivatives,
    actions: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    mu: float,
    regularization: Regularization = Regularization.CONTROL,
    limits: bool = True,
) -> BackwardPass | None:
    """One Riccati recursion along a nominal trajectory.

    The terminal knot's action repeats the last action, so its action derivatives join those of
    step ``T-2``.

    Args:
        A: ``(T-1, nx, nx)`` dynamics Jacobians in the state.
        B: ``(T-1, nx, nu)`` dynamics Jacobians in the action.
        cost: ``(T, ...)`` cost derivatives per knot (of the total return's terms).
        actions: ``(T-1, nu)`` nominal actions (for the bounds on the changes).
        lower: ``(nu,)`` lower action bounds.
        upper: ``(nu,)`` upper action bounds.
        mu: regularisation (>= 0).
        regularization: where ``mu`` enters.
        limits: respect the action bounds (box QP) or not (plain Cholesky).

    Returns:
        The pass, or None where a regularised ``Quu`` was not positive definite (raise ``mu``).
    """
    T = cost.x.shape[0]
    nx, nu = B.shape[1], B.shape[2]
    # Stack state and action, z = (x, u), so each step needs two products with V:
    # Q_z = c_z + F^T V_x and Q_zz = c_zz + F^T V_xx F, with F = [A B].
    F = np.concatenate([A, B], axis=2)  # (T-1, nx, nz)
    cz = np.concatenate([cost.x[:-1], cost.u[:-1]], axis=1)
    czz = np.block([[cost.xx[:-1], cost.xu[:-1]],
                    [np.swapaxes(cost.xu[:-1], 1, 2), cost.uu[:-1]]])
    # The terminal knot acts with u_{T-2}: its action terms join step T-2.
    At, Bt, cxu_T = A[-1], B[-1], cost.xu[-1]
    cz[-1, nx:] += cost.u[-1]
    czz[-1, nx:, nx:] += cost.uu[-1] + Bt.T @ cxu_T + cxu_T.T @ Bt
    # Only Q_zz's upper blocks (Qxx, Qxu, Quu) are read below, so the lower-left (Qux) block is
    # left without the terminal cross term.
    czz[-1, :nx, nx:] += At.T @ cxu_T
    # Regularisation added to Q_zz's action columns: only Qxu_r and Quu_r are read from the
    # regularised matrix, so its state block (and lower-left block) may hold anything.
    if regularization is Regularization.CONTROL:
        reg = np.zeros((nx + nu, nx + nu))
        reg[nx:, nx:] = mu * np.eye(nu)
        reg = np.broadcast_to(reg, czz.shape)
    elif regularization in (Regularization.STATE_CONTROL, Regularization.VALUE):
        # mu B^T B and mu A^T B: from F^T (mu I) F, i.e. V_xx + mu I inside Q_xu and Q_uu.
        reg = mu * (np.swapaxes(F, 1, 2) @ F)
    else:
        reg = np.zeros_like(czz)
    k = np.zeros((T - 1, nu))
    K = np.zeros((T - 1, nu, nx))
    expected = np.zeros(2)
    Vx, Vxx = cost.x[-1].copy(), cost.xx[-1].copy()
    for t in range(T - 2, -1, -1):
        Ft = F[t]
        Qz = cz[t] + Ft.T @ Vx
        Qzz = czz[t] + Ft.T @ (Vxx @ Ft)
        Qzz_r = Qzz + reg[t]
        Qx, Qu = Qz[:nx], Qz[nx:]
        Qxx, Qxu, Quu = Qzz[:nx, :nx], Qzz[:nx, nx:], Qzz[nx:, nx:]
        Qxu_r, Quu_r = Qzz_r[:nx, nx:], Qzz_r[nx:, nx:]
        Quu_r = 0.5 * (Quu_r + Quu_r.T)
        try:
            np.linalg.cholesky(Quu_r)  # positive definite, or this pass fails
            sol = -np.linalg.solve(Quu_r, np.concatenate([Qu[:, None], Qxu_r.T], axis=1))
            kt, Kt = sol[:, 0], sol[:, 1:]
        except np.linalg.LinAlgError:
            if not limits:
                return None
            kt = None
        du_lo, du_hi = lower - actions[t], upper - actions[t]
        if limits and (kt is None or (kt < du_lo).any() or (kt > du_hi).any()):
            # Warm start: the clamped unconstrained step, whose active set is usually right.
            qp = box_qp(Quu_r, Qu, du_lo, du_hi, kt, positive_definite=kt is not None)
            if qp is None:
                return None
            kt, Kt = qp.x, np.zeros((nu, nx))
            f = qp.free
            if f.any():
                try:
                    # The box QP may stop before checking the free block (zero gradient), so
                    # it can still be singular here: then this pass fails (raise mu).
                    Kt[f] = -np.linalg.solve(Quu_r[np.ix_(f, f)], Qxu_r[:, f].T)
                except np.linalg.LinAlgError:
                    return None
        if not (np.isfinite(kt).all() and np.isfinite(Kt).all()):
            return None
        k[t], K[t] = kt, Kt
        Quu_k = Quu @ kt
        expected += (kt @ Qu, 0.5 * kt @ Quu_k)
        Vx = Qx + Kt.T @ (Quu_k + Qu) + Qxu @ kt
        QxuK = Qxu @ Kt
        Vxx = Qxx + Kt.T @ Quu @ Kt + QxuK + QxuK.T
        Vxx = 0.5 * (Vxx + Vxx.T)
    return BackwardPass(k, K, expected, Vx, Vxx)
