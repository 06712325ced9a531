"""Gradient descent on a spline of actions (MJPC's "Gradient" planner).

Each iteration resamples the current plan at the current time onto ``S`` nodes ``theta``, rolls
it out, and computes the gradient of the total return with respect to the actions at the knots
by a backward (adjoint) pass over the trajectory's derivatives
(:func:`recede.server.engine.derivatives.return_gradient`). The spline is linear in its nodes, so
the gradient with respect to the nodes is exact: ``dJ/dtheta = W^T dJ/du`` with ``W`` the
interpolation matrix from nodes to knot actions. A line search over step sizes
``alpha = 1 .. min_linesearch_step`` (log-spaced) and 0 rolls all candidates
``clip(theta + alpha delta)`` out in one batch; the best non-failed candidate wins.

The direction ``delta`` is the negative gradient scaled so that its largest entry, relative to
its actuator's half control range, is 1: at ``alpha = 1`` some node moves by half its range.
The gradient is projected first: a node at a bound of its control range whose entry pushes it
further out gets a zero entry (its clipped step could not move it, and as the largest entry it
would shrink every other node's step).
MJPC steps along the raw gradient, whose useful step sizes then depend on the cost's scale (its
README's known limitation); the scaled direction makes the line search's range fit every task.

The same batch holds ``newton_steps`` Levenberg-Marquardt candidates: with ``H`` the
Gauss-Newton Hessian of the return in the nodes (from the same derivatives:
:func:`recede.server.engine.derivatives.return_hessian`), ``delta = -(H + mu I)^-1 g`` in
half-range units for ``mu = lambda_max 10^-k``, ``k = 0 .. newton_steps - 1``. Steepest descent
is ill-conditioned where one actuator's cost is strongly curved and another's flat: the panda's
shoulder, which moves the box, sets the step, and its wrist, which only turns it, barely moves
(the box ended 27-49 deg off its goal orientation on every seed); the Newton step scales each
direction by its curvature (10 deg or less). ``newton_steps = 0`` is MJPC's planner.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from recede.server.engine.cost import evaluate
from recede.server.engine.derivatives import (
    DerivativeEngine,
    Derivatives,
    return_gradient,
    return_hessian,
)
from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners.base import (
    IterationStats,
    Planner,
    PlanningProblem,
    line_search_steps,
    trajectory_of,
)
from recede.server.engine.settings import setting
from recede.server.engine.spline import KnotSchedule, SplinePolicy
from recede.server.engine.state import State


@dataclass(frozen=True)
class GradientSettings:
    """The ``gradient_*`` settings."""

    trajectories: int = setting(32, kind=int, lower=2, upper=512,
                                doc="line-search candidates per iteration")
    spline_points: int = setting(10, kind=int, lower=1, upper=512, doc="spline nodes of the plan")
    representation: int = setting(1, kind=int, choices={0: "zero", 1: "linear", 2: "cubic"},
                                  doc="spline interpolation")
    derivative_skip: int = setting(
        0, kind=int, lower=0, upper=511,
        doc="differentiate every (skip+1)-th knot, interpolate the rest")
    fd_epsilon: float = setting(1e-6, lower=0.0, lower_open=True, upper=1.0,
                                doc="finite-difference step of mjd_transitionFD")
    fd_centered: bool = setting(False, kind=bool, doc="centred (1) or forward (0) differences")
    min_linesearch_step: float = setting(1e-6, lower=0.0, lower_open=True, upper=1.0,
                                         doc="smallest line-search step (of half the range)")
    newton_steps: int = setting(
        6, kind=int, lower=0, upper=16,
        doc="Gauss-Newton (Levenberg-Marquardt) candidates per iteration, with damping "
        "1, 0.1, 0.01, ... of the largest curvature (0: none, as MJPC)")


class GradientPlanner(Planner):
    """Gradient descent with an exact spline gradient and a batched line search."""

    name = "gradient"
    index = 1
    prefix = "gradient"
    settings_type = GradientSettings
    differentiable = True

    @classmethod
    def candidates(cls, settings: GradientSettings, robust=None) -> int:
        """The line search's steps and the Gauss-Newton steps."""
        return settings.trajectories + settings.newton_steps

    def __init__(self, problem: PlanningProblem, settings: GradientSettings,
                 rng: np.random.Generator):
        super().__init__(problem, settings, rng)
        self.derivatives = DerivativeEngine.for_planner(problem.task, problem.model, settings)
        self.knots = KnotSchedule(problem.duration, problem.horizon_steps, problem.timestep,
                                  settings.spline_points, settings.representation,
                                  problem.ctrl_lower, problem.ctrl_upper)
        self._steps = line_search_steps(settings.trajectories, settings.min_linesearch_step)
        # (N,) Levenberg-Marquardt damping, relative to the largest curvature: 1, 0.1, ...
        self._damping = 10.0 ** -np.arange(settings.newton_steps, dtype=float)
        self.reset()

    def reset(self, initial_action: np.ndarray | None = None) -> None:
        """Starts over from ``initial_action`` held (or zeros, clamped)."""
        p = self.problem
        self._restart(SplinePolicy.initial(initial_action, self.settings.representation,
                                           p.ctrl_lower, p.ctrl_upper))

    def close(self) -> None:
        """Releases the rollout and derivative threads."""
        super().close()
        self.derivatives.close()

    def optimize(self, start: State, config: CostConfig) -> IterationStats:
        """One iteration: gradient by the adjoint pass, then a line search in one batch."""
        t_begin = _time.perf_counter()
        p, s = self.problem, self.settings
        lo, hi = p.ctrl_lower, p.ctrl_upper
        terms = p.task.spec.terms
        phases: dict[str, float] = {}

        # 1. Nominal: the plan resampled at the current time, rolled out.
        t0 = _time.perf_counter()
        nodes = start.time + self.knots.node_offsets
        theta = self._policy.actions(nodes)  # (S, nu)
        rollout, failed = p.engine.rollout(start, self.knots.actions(theta[None]))
        ev = evaluate(terms, config.weights, config.risk, p.task.residuals(rollout, config.params),
                      failed)
        nominal_return = float(ev.returns[0])
        phases["nominal"] = _time.perf_counter() - t0
        if not math.isfinite(nominal_return):
            return self._stats(t_begin, nominal_return, nominal_return, 0, 1, 1,
                               phases["nominal"], phases)
        traj = rollout.row(0)

        # 2. The exact gradient with respect to the nodes.
        t0 = _time.perf_counter()
        d = self.derivatives.compute(traj, config)
        du, _ = return_gradient(d)
        grad = self.knots.matrix.T @ du  # (S, nu)
        # Projected gradient: a node at a bound that the gradient pushes further out cannot
        # move, so its entry is dropped; left in, it could be the largest and shrink every
        # other node's step to nothing (a gripper closed on an object, held at its bound).
        grad = np.where(((theta <= lo) & (grad > 0.0)) | ((theta >= hi) & (grad < 0.0)),
                        0.0, grad)
        phases["derivatives"] = _time.perf_counter() - t0
        phases["derivatives.transition"] = d.transition_seconds
        half_range = 0.5 * (hi - lo)
        largest = np.abs(grad / half_range).max()
        if not (np.isfinite(grad).all() and largest > 0.0):
            return self._stats(t_begin, nominal_return, nominal_return, 0, 0, 1,
                               phases["nominal"], phases)
        direction = -grad / largest  # the largest node step at alpha = 1 is half its range

        # 3. Line search: every step size in one batch, the Gauss-Newton steps first.
        t0 = _time.perf_counter()
        values = np.clip(theta[None] + self._steps[:, None, None] * direction[None], lo, hi)
        if len(self._damping):
            values = np.concatenate([self._newton_candidates(theta, d, grad, half_range), values])
        trial, failed = p.engine.rollout(start, self.knots.actions(values))
        ev = evaluate(terms, config.weights, config.risk, p.task.residuals(trial, config.params),
                      failed)
        # The last step is alpha = 0: the nominal itself, rolled out again in the batch, so the
        # winner is never worse than the nominal (and finite, as the nominal is).
        winner = int(np.argmin(ev.returns))
        phases["linesearch"] = _time.perf_counter() - t0
        best = float(ev.returns[winner])
        self._publish(SplinePolicy(nodes, values[winner], s.representation, lo, hi),
                      trajectory_of(trial, winner, ev, p.task.spec.traces), trial)
        return self._stats(t_begin, best, nominal_return, winner, int(ev.failed.sum()),
                           1 + len(values), phases["nominal"] + phases["linesearch"], phases)

    def _newton_candidates(self, theta: np.ndarray, d: Derivatives, grad: np.ndarray,
                           half_range: np.ndarray) -> np.ndarray:
        """Levenberg-Marquardt steps on the nodes, one per damping value.

        The Gauss-Newton Hessian of the return in the nodes comes from forward sensitivities
        ``X_{t+1} = A_t X_t + B_t U_t`` (``U_t = dU_t/dtheta``, rows of the spline matrix) and
        the stage costs' Gauss-Newton Hessians. Nodes whose projected gradient is zero at a
        bound stay put; the rest solve ``(H + mu I) delta = -g`` in half-range units.

        Args:
            theta: ``(S, nu)`` the nominal's nodes.
            d: the nominal's derivatives.
            grad: ``(S, nu)`` the projected gradient with respect to the nodes.
            half_range: ``(nu,)`` half of each actuator's control range.

        Returns:
            ``(N, S, nu)`` clipped node values, one per damping value (none where the
            Hessian is not finite or no node can move).
        """
        p = self.problem
        H = return_hessian(d, self.knots.matrix)  # (P, P) with P = S nu
        scale = np.tile(half_range, theta.shape[0])  # (P,) half-range units
        g = grad.reshape(-1) * scale
        free = g != 0.0  # projected out at a bound, or without effect
        if not (free.any() and np.isfinite(H).all()):
            return np.empty((0,) + theta.shape)
        Hn = H[np.ix_(free, free)] * np.outer(scale[free], scale[free])
        curvature, basis = np.linalg.eigh(Hn)
        curvature = np.maximum(curvature, 0.0)
        mu = self._damping[:, None] * max(curvature[-1], 1e-12)  # (N, 1)
        coefficients = -(basis.T @ g[free])[None] / (curvature[None] + mu)  # (N, F)
        steps = np.zeros((len(mu), theta.size))
        steps[:, free] = coefficients @ basis.T * scale[free]
        values = theta.reshape(-1)[None] + steps
        return np.clip(values.reshape((-1,) + theta.shape), p.ctrl_lower, p.ctrl_upper)
