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
The same batch also tries each actuator's own part of the direction (``delta`` with the other
actuators' entries zeroed, rescaled so that its largest entry is its half range) at
``actuator_steps`` step sizes ``1, 10^-0.5, 10^-1, ...``: a subspace search against gradient
descent's ill-conditioning, where an actuator with a strongly curved cost (an arm's shoulder,
which moves the load) sets the full direction's step and a weakly coupled one (its wrist, which
only turns it) barely moves: the panda's wrist, which alone never turned the box back.
The gradient is projected first: a node at a bound of its control range whose entry pushes it
further out gets a zero entry (its clipped step could not move it, and as the largest entry it
would shrink every other node's step).
MJPC steps along the raw gradient, whose useful step sizes then depend on the cost's scale (its
README's known limitation); the scaled direction makes the line search's range fit every task.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from recede.server.engine.cost import evaluate
from recede.server.engine.derivatives import DerivativeEngine, return_gradient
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
    actuator_steps: int = setting(
        4, kind=int, lower=0, upper=16,
        doc="step sizes tried along each actuator's own part of the direction "
        "(1, 10^-0.5, 0.1, ...; 0: the full direction only, as MJPC)")


# The most actuators searched along their own directions in one iteration (it bounds the work).
_MAX_OWN_SEARCHES = 16


class GradientPlanner(Planner):
    """Gradient descent with an exact spline gradient and a batched line search."""

    name = "gradient"
    index = 1
    prefix = "gradient"
    settings_type = GradientSettings
    differentiable = True

    @classmethod
    def candidates(cls, settings: GradientSettings, robust=None) -> int:
        """The line search's steps, and each actuator's own steps for up to 16 actuators."""
        return settings.trajectories + settings.actuator_steps * _MAX_OWN_SEARCHES

    def __init__(self, problem: PlanningProblem, settings: GradientSettings,
                 rng: np.random.Generator):
        super().__init__(problem, settings, rng)
        self.derivatives = DerivativeEngine.for_planner(problem.task, problem.model, settings)
        self.knots = KnotSchedule(problem.duration, problem.horizon_steps, problem.timestep,
                                  settings.spline_points, settings.representation,
                                  problem.ctrl_lower, problem.ctrl_upper)
        self._steps = line_search_steps(settings.trajectories, settings.min_linesearch_step)
        # (K,) the step sizes along each actuator's own direction: 1, 10^-0.5, 10^-1, ...
        self._actuator_steps = 10.0 ** (-0.5 * np.arange(settings.actuator_steps))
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

        # 3. Line search: every step size in one batch, the actuators' own directions first.
        t0 = _time.perf_counter()
        values = np.clip(theta[None] + self._steps[:, None, None] * direction[None], lo, hi)
        if len(self._actuator_steps):
            values = np.concatenate([self._actuator_candidates(theta, grad, half_range), values])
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

    def _actuator_candidates(self, theta: np.ndarray, grad: np.ndarray,
                             half_range: np.ndarray) -> np.ndarray:
        """The candidates along each actuator's own part of the direction.

        Args:
            theta: ``(S, nu)`` the nominal's nodes.
            grad: ``(S, nu)`` the (projected) gradient with respect to them.
            half_range: ``(nu,)`` half of each actuator's control range.

        Returns:
            ``(A * K, S, nu)`` clipped node values: for each of the ``A`` actuators with a
            non-zero gradient (at most :data:`_MAX_OWN_SEARCHES` of them, those whose gradient
            is largest relative to their range), ``theta`` with only that actuator's nodes moved
            along ``-grad``, its largest by ``alpha`` half ranges, for the ``K`` step sizes.
        """
        lo, hi = self.problem.ctrl_lower, self.problem.ctrl_upper
        largest = np.abs(grad).max(axis=0) / half_range  # (nu,)
        moving = np.flatnonzero(largest > 0.0)  # (A,)
        if len(moving) > _MAX_OWN_SEARCHES:  # the actuators whose gradient is largest
            moving = np.sort(moving[np.argsort(-largest[moving])[:_MAX_OWN_SEARCHES]])
        own = np.zeros((len(moving),) + theta.shape)  # (A, S, nu)
        own[np.arange(len(moving)), :, moving] = -grad[:, moving].T / largest[moving, None]
        steps = self._actuator_steps[None, :, None, None]  # (1, K, 1, 1)
        values = theta[None, None] + steps * own[:, None]  # (A, K, S, nu)
        return np.clip(values.reshape((-1,) + theta.shape), lo, hi)
