"""Derivatives along a trajectory: dynamics Jacobians, residual Jacobians and cost derivatives.

Shared by the derivative-based planners (gradient descent, iLQG). Along a nominal trajectory of
``T`` knots (states ``x_t`` in the tangent space ``(dq, qvel, act)``, actions ``u_t``):

* dynamics ``x_{t+1} = f(x_t, u_t)`` linearised as ``A_t = df/dx``, ``B_t = df/du`` for
  ``t < T - 1`` by ``mujoco.mjd_transitionFD``, which also gives the sensor Jacobians
  ``C_t = ds/dx`` and ``D_t = ds/du``; the knots are spread over threads (the call releases the
  GIL), and with ``skip = k`` only every ``(k + 1)``-th knot (and the last two) is evaluated and
  the rest are interpolated linearly;
* residual Jacobians ``dr/dx`` and ``dr/du`` by differences of the vectorised Python residual
  (central when the dynamics use central differences, else forward), all perturbations in one
  batch: each perturbed knot gets its perturbed state or action and the sensor values linearised
  by ``C``/``D``, so no physics runs again;
* cost derivatives of the total return ``J = (1/T) sum_t rho(l_t)`` per knot, with the
  specification's gradients and Gauss-Newton Hessians, risk included
  (:mod:`recede.server.engine.cost`), already divided by ``T``.

The terminal knot's action repeats ``u_{T-2}``, so its action derivatives belong to ``u_{T-2}``;
:func:`return_gradient` and the planners' backward passes account for that.
"""

from __future__ import annotations

import time as _time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np

from recede.server.engine.cost import CostDerivatives, risk_derivatives, stage_cost_derivatives
from recede.server.engine.errors import InvalidArgumentError
from recede.server.engine.parameters import CostConfig
from recede.server.engine.rollout import available_cpus
from recede.server.engine.tangent import DofPerturbation
from recede.server.engine.task import Rollout, Task

# Step of the residual's differences: the residual is pure numpy without physics, so the error
# is round-off (~1e-16 / 1e-6) plus the curvature term, O(step) forward and O(step^2) central.
RESIDUAL_STEP = 1e-6
_S = mujoco.mjtState
# What a knot sets before differencing (in mjtState bit order, as mj_setState lays it out).
_KNOT_STATE = int(_S.mjSTATE_TIME | _S.mjSTATE_QPOS | _S.mjSTATE_QVEL | _S.mjSTATE_ACT
                  | _S.mjSTATE_CTRL | _S.mjSTATE_MOCAP_POS | _S.mjSTATE_MOCAP_QUAT
                  | _S.mjSTATE_USERDATA)


@dataclass(frozen=True)
class Derivatives:
    """Derivatives along one trajectory of ``T`` knots (``nx = 2 nv + na``).

    Attributes:
        A: ``(T-1, nx, nx)`` dynamics Jacobians in the state.
        B: ``(T-1, nx, nu)`` dynamics Jacobians in the action.
        cost: per-knot derivatives of ``rho(l_t) / T`` (so they sum to those of ``J``).
        transition_seconds: wall time in ``mjd_transitionFD``.
        residual_seconds: wall time differencing the residual.
        cost_seconds: wall time assembling cost derivatives.
    """

    A: np.ndarray
    B: np.ndarray
    cost: CostDerivatives
    transition_seconds: float
    residual_seconds: float
    cost_seconds: float


def check_differentiable(model: mujoco.MjModel) -> None:
    """Raises if ``mjd_transitionFD`` cannot differentiate ``model``'s integrator.

    Raises:
        InvalidArgumentError: for RK4, naming ``agent_integrator`` and the alternatives.
    """
    if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        raise InvalidArgumentError(
            "derivative planners need a planning integrator that mjd_transitionFD supports; the "
            "planning model uses RK4: set agent_integrator to 0 (Euler), 2 (implicit) or 3 "
            "(implicitfast)"
        )


def evaluated_knots(T: int, skip: int) -> np.ndarray:
    """Knots where transition derivatives are computed.

    Every ``(skip+1)``-th, and ``T-2``, ``T-1``.
    """
    knots = set(range(0, T, skip + 1)) | {max(T - 2, 0), T - 1}
    return np.array(sorted(knots))


class DerivativeEngine:
    """Computes :class:`Derivatives` along trajectories of one task and planning model.

    Args:
        task: the task (residual and cost terms).
        model: the planning model.
        epsilon: finite-difference step of ``mjd_transitionFD``.
        centered: centred (True) or forward (False) differences for the dynamics.
        skip: evaluate transition derivatives at every ``(skip+1)``-th knot, interpolate the rest.
        nthread: threads for ``mjd_transitionFD`` (None: all CPUs).

    Raises:
        InvalidArgumentError: the model's integrator is RK4.
    """

    def __init__(
        self,
        task: Task,
        model: mujoco.MjModel,
        *,
        epsilon: float = 1e-6,
        centered: bool = False,
        skip: int = 0,
        nthread: int | None = None,
    ):
        check_differentiable(model)
        self.task, self.model = task, model
        self.epsilon, self.centered, self.skip = epsilon, centered, skip
        self.nthread = max(1, available_cpus() if nthread is None else nthread)
        self._datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        self._workers = (
            ThreadPoolExecutor(self.nthread - 1, thread_name_prefix="recede-derivatives")
            if self.nthread > 1 else None
        )
        self._perturb = DofPerturbation(model)
        self.nx = 2 * model.nv + model.na

    @classmethod
    def for_planner(cls, task: Task, model: mujoco.MjModel, settings) -> DerivativeEngine:
        """An engine from a planner's ``fd_epsilon``, ``fd_centered`` and ``derivative_skip``."""
        return cls(task, model, epsilon=settings.fd_epsilon, centered=settings.fd_centered,
                   skip=settings.derivative_skip)

    def close(self) -> None:
        """Stops the worker threads."""
        if self._workers is not None:
            self._workers.shutdown()
            self._workers = None

    def _transition(self, k: int, knots: np.ndarray, states: np.ndarray, out: tuple) -> None:
        m, d = self.model, self._datas[k]
        A, B, C, D = out
        T = states.shape[0]
        for t in knots:
            mujoco.mj_setState(m, d, states[t], _KNOT_STATE)
            d.qacc_warmstart[:] = 0.0  # as a rollout starts: results do not depend on history
            last = t == T - 1  # the terminal knot needs only sensor Jacobians
            mujoco.mjd_transitionFD(
                m, d, self.epsilon, self.centered,
                None if last else A[t], None if last else B[t], C[t], D[t],
            )

    def transition_jacobians(self, traj: Rollout) -> tuple[np.ndarray, ...]:
        """``A (T-1, nx, nx)``, ``B (T-1, nx, nu)``, ``C (T, ns, nx)``, ``D (T, ns, nu)``."""
        m, T = self.model, traj.shape[1]
        nx, nu, ns = self.nx, m.nu, m.nsensordata
        A, B = np.zeros((T, nx, nx)), np.zeros((T, nx, nu))
        C, D = np.zeros((T, ns, nx)), np.zeros((T, ns, nu))
        knots = evaluated_knots(T, self.skip)
        states = np.concatenate([
            traj.time[0, :, None], traj.qpos[0], traj.qvel[0], traj.act[0], traj.ctrl[0],
            traj.mocap_pos[0].reshape(T, -1), traj.mocap_quat[0].reshape(T, -1), traj.userdata[0],
        ], axis=1)  # laid out as _KNOT_STATE, in mjtState bit order
        workers = self._workers  # None when single-threaded or closed: all knots differenced here
        parts = np.array_split(knots, self.nthread if workers is not None else 1)
        futures = [
            workers.submit(self._transition, k, parts[k], states, (A, B, C, D))
            for k in range(1, len(parts)) if len(parts[k])
        ]
        self._transition(0, parts[0], states, (A, B, C, D))
        for f in futures:
            f.result()
        if len(knots) < T:
            # Linear interpolation between evaluated knots (T-1 has no A, B: it is excluded).
            for M, last in ((A, T - 2), (B, T - 2), (C, T - 1), (D, T - 1)):
                ks = knots[knots <= last]
                flat = M[: last + 1].reshape(last + 1, -1)
                for j in range(len(ks) - 1):
                    a, b = ks[j], ks[j + 1]
                    if b - a > 1:
                        w = ((np.arange(a + 1, b) - a) / (b - a))[:, None]
                        flat[a + 1:b] = (1 - w) * flat[a] + w * flat[b]
        return A[:-1], B[:-1], C, D

    def residual_jacobians(
        self, traj: Rollout, C: np.ndarray, D: np.ndarray, params
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Residuals and their Jacobians along a ``(1, T)`` trajectory.

        Returns:
            ``r (T, nr)``, ``dr/dx (T, nr, nx)``, ``dr/du (T, nr, nu)``.
        """
        m = self.model
        nv, na, nu, nx = m.nv, m.na, m.nu, self.nx
        h = RESIDUAL_STEP
        ndir = nx + nu
        signs = (1.0, -1.0) if self.centered else (1.0,)
        nb = 1 + len(signs) * ndir  # nominal, then +h for every direction (then -h)
        qpos = np.repeat(traj.qpos, nb, axis=0)
        qvel = np.repeat(traj.qvel, nb, axis=0)
        act = np.repeat(traj.act, nb, axis=0)
        ctrl = np.repeat(traj.ctrl, nb, axis=0)
        sens = np.repeat(traj.sensordata, nb, axis=0)
        for sign, base in zip(signs, (1, 1 + ndir)):
            q, v, a, u = (slice(base, base + nv), slice(base + nv, base + 2 * nv),
                          slice(base + 2 * nv, base + nx), slice(base + nx, base + ndir))
            qpos[q] = self._perturb.apply(traj.qpos[0], sign * h)
            idx = np.arange(nv)
            qvel[v][idx, :, idx] += sign * h
            if na:
                act[a][np.arange(na), :, np.arange(na)] += sign * h
            ctrl[u][np.arange(nu), :, np.arange(nu)] += sign * h
            # Sensors follow their linearisation: s + h C e_k (state) or s + h D e_j (action).
            sens[base:base + nx] += sign * h * np.moveaxis(C, 2, 0)
            sens[base + nx:base + ndir] += sign * h * np.moveaxis(D, 2, 0)
        batch = Rollout(
            time=np.repeat(traj.time, nb, axis=0), qpos=qpos, qvel=qvel, act=act, ctrl=ctrl,
            sensordata=sens, mocap_pos=traj.mocap_pos[0, 0], mocap_quat=traj.mocap_quat[0, 0],
            userdata=traj.userdata[0, 0], sensor_slices=traj._sensor_slices,
        )
        r = self.task.residuals(batch, params)  # (nb, T, nr)
        if self.centered:
            jac = (r[1:1 + ndir] - r[1 + ndir:]) / (2 * h)  # (ndir, T, nr)
        else:
            jac = (r[1:] - r[0]) / h
        jac = np.moveaxis(jac, 0, 2)  # (T, nr, ndir)
        return r[0], jac[..., :nx], jac[..., nx:]

    def compute(self, traj: Rollout, config: CostConfig) -> Derivatives:
        """All derivatives along a ``(1, T)`` trajectory under a cost snapshot."""
        t0 = _time.perf_counter()
        A, B, C, D = self.transition_jacobians(traj)
        t1 = _time.perf_counter()
        r, rx, ru = self.residual_jacobians(traj, C, D, config.params)
        t2 = _time.perf_counter()
        d = risk_derivatives(
            stage_cost_derivatives(self.task.spec.terms, config.weights, r, rx, ru), config.risk)
        s = 1.0 / traj.shape[1]
        cost = CostDerivatives(d.value * s, d.x * s, d.u * s, d.xx * s, d.uu * s, d.xu * s)
        return Derivatives(A, B, cost, t1 - t0, t2 - t1, _time.perf_counter() - t2)


def return_gradient(d: Derivatives) -> tuple[np.ndarray, np.ndarray]:
    """Gradient of the total return by a backward (adjoint) pass.

    Args:
        d: derivatives along the trajectory.

    Returns:
        ``dJ/du (T-1, nu)`` for the actions between knots (the terminal knot's repeated action
        counts towards the last one) and ``dJ/dx_0 (nx,)`` in the tangent space.
    """
    cx, cu = d.cost.x, d.cost.u
    T = cx.shape[0]
    du = np.empty((T - 1, cu.shape[1]))
    lam = cx[-1]
    for t in range(T - 2, -1, -1):
        du[t] = cu[t] + d.B[t].T @ lam
        lam = cx[t] + d.A[t].T @ lam
    du[-1] += cu[-1]
    return du, lam


def return_hessian(d: Derivatives, matrix: np.ndarray) -> np.ndarray:
    """The Gauss-Newton Hessian of the total return with respect to a spline's nodes.

    Forward sensitivities ``X_{t+1} = A_t X_t + B_t U_t`` (``X_0 = 0``; ``U_t`` the rows of
    ``matrix``, one per actuator) carry the stage costs' Gauss-Newton Hessians back to the
    nodes: ``H = sum_t [X_t; U_t]^T [[l_xx, l_xu], [l_ux, l_uu]] [X_t; U_t]``.

    Args:
        d: derivatives along a trajectory of ``T`` knots (``A (T-1, nx, nx)``, ``B (T-1, nx,
            nu)`` and the stage costs' ``xx (T, nx, nx)``, ``xu (T, nx, nu)``, ``uu (T, nu,
            nu)``).
        matrix: ``(T-1, S)`` the interpolation matrix from nodes to the actions between knots
            (the terminal knot repeats the last action).

    Returns:
        ``(S nu, S nu)`` the Hessian, node-major (``theta.reshape(-1)``'s order).
    """
    A, B, c = d.A, d.B, d.cost
    T1, S = matrix.shape
    nx, nu = B.shape[1], B.shape[2]
    # U[t]: (nu, S nu), the action at knot t as a function of the nodes.
    U = np.einsum("ts,jk->tjsk", matrix, np.eye(nu)).reshape(T1, nu, S * nu)
    U = np.concatenate([U, U[-1:]])  # (T, nu, P): the terminal knot repeats the last action
    X = np.zeros((T1 + 1, nx, S * nu))
    for t in range(T1):  # forward sensitivities, a recurrence as the adjoint pass
        X[t + 1] = A[t] @ X[t] + B[t] @ U[t]
    Xt, Ut = X.transpose(0, 2, 1), U.transpose(0, 2, 1)
    cross = (Xt @ c.xu @ U).sum(axis=0)
    H = (Xt @ c.xx @ X).sum(axis=0) + (Ut @ c.uu @ U).sum(axis=0) + cross + cross.T
    return 0.5 * (H + H.T)
