"""iLQG: iterative LQR with a time-varying feedback policy (MJPC's "iLQG" planner).

Each iteration:

1. **Nominal.** The current policy is re-simulated in closed loop from the current state, in
   ``N`` copies whose feedback is scaled by ``1 .. min_linesearch_step`` (log-spaced) and 0; the
   best copy that did not fail is the nominal. The policy is indexed by absolute time, so this is
   how the plan follows the moving start time.
2. **Derivatives** along the nominal (:mod:`recede.server.engine.derivatives`).
3. **Backward pass** (:mod:`recede.server.engine.riccati`) with adaptive regularisation; actions are
   box-constrained, so clamped actions get zero feedback.
4. **Line search.** ``N`` closed-loop rollouts of ``u = u_nom + alpha k + K (x - x_nom)`` with
   ``alpha`` from 1 down to ``min_linesearch_step`` and 0, in one batch; the best non-failed wins.
   Regularisation follows the ratio of actual to expected improvement.

The published policy's action at time ``t`` interpolates the nominal actions and adds
``K(t) (x - x_nom(t))``, the state difference taken on the configuration manifold; without a
state it is the nominal action. Actions are clamped to the control range. The policy
(:class:`~recede.protocol.policy.FeedbackPolicy`, with the planner's ``DofPerturbation`` as its
joint layout) is shared with clients, which evaluate it with the same code.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from recede.protocol.policy import FeedbackPolicy, feedback
from recede.server.engine.cost import evaluate
from recede.server.engine.derivatives import DerivativeEngine
from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners.base import (
    IterationStats,
    Planner,
    PlanningProblem,
    line_search_steps,
    trajectory_of,
)
from recede.server.engine.riccati import Regularization, backward_pass
from recede.server.engine.settings import setting
from recede.server.engine.spline import Interpolation, SplinePolicy
from recede.server.engine.state import State
from recede.server.engine.tangent import DofPerturbation

# Regularisation schedule (MJPC's): bounds, start, factor, retries of a failed backward pass.
_MU_MIN, _MU_MAX, _MU_START, _MU_FACTOR = 1e-6, 1e6, 1.0, 2.0
_MAX_REGULARIZATION_TRIES = 5


@dataclass(frozen=True)
class ILQGSettings:
    """The ``ilqg_*`` settings."""

    num_rollouts: int = setting(
        10, kind=int, lower=1, upper=512,
        doc="closed-loop rollouts per phase: nominal feedback scalings and line-search steps")
    representation: int = setting(
        1, kind=int, choices={0: "zero", 1: "linear", 2: "cubic"},
        doc="interpolation of the nominal actions in time")
    regularization_type: int = setting(
        0, kind=int, choices={0: "control", 1: "state-control", 2: "value", 3: "none"},
        doc="where the backward pass regularises")
    derivative_skip: int = setting(
        0, kind=int, lower=0, upper=511,
        doc="differentiate every (skip+1)-th knot, interpolate the rest")
    fd_epsilon: float = setting(
        1e-6, lower=0.0, lower_open=True, upper=1.0,
        doc="finite-difference step of mjd_transitionFD")
    fd_centered: bool = setting(False, kind=bool, doc="centred (1) or forward (0) differences")
    min_linesearch_step: float = setting(
        1e-3, lower=0.0, lower_open=True, upper=1.0, doc="smallest line-search step")
    action_limits: bool = setting(True, kind=bool, doc="box-constrain actions in the backward pass")


def regularization_factor(improvement: float, expected: np.ndarray, step: float) -> float:
    """How the line search's outcome scales the regularisation (MJPC's rule).

    Args:
        improvement: actual decrease of the return (nominal minus published).
        expected: the backward pass's ``(2,)`` expected-change terms.
        step: the accepted step size (0 when the nominal was kept).

    Returns:
        ``4`` without an improvement; ``1/2`` when the model predicted well (actual over expected
        decrease above 0.5) or the step was long (> 0.3); ``2`` when it predicted badly (< 0.1)
        or the step was short (< 0.06); else ``1``.
    """
    predicted = -(step * expected[0] + step * step * expected[1])
    # (MJPC clips this ratio to [0, 2]; the thresholds below make the clip irrelevant.)
    surprise = improvement / predicted if predicted > 0 else 0.0
    if not (improvement > 0 and step > 0):
        return _MU_FACTOR**2
    if surprise > 0.5 or step > 0.3:
        return 1.0 / _MU_FACTOR
    if surprise < 0.1 or step < 0.06:
        return _MU_FACTOR
    return 1.0


class ILQGPlanner(Planner):
    """iLQG over direct (per-knot) actions with feedback."""

    name = "ilqg"
    index = 2
    prefix = "ilqg"
    settings_type = ILQGSettings
    differentiable = True

    def __init__(self, problem: PlanningProblem, settings: ILQGSettings, rng: np.random.Generator):
        super().__init__(problem, settings, rng)
        self.derivatives = DerivativeEngine.for_planner(problem.task, problem.model, settings)
        self._tangent = DofPerturbation(problem.model)
        self.reset()

    def reset(self, initial_action: np.ndarray | None = None) -> None:
        """Starts over from ``initial_action`` held (or zeros), with the initial regularization."""
        p = self.problem
        self._restart(SplinePolicy.initial(initial_action, Interpolation.ZERO, p.ctrl_lower,
                                           p.ctrl_upper))
        self.regularization = _MU_START
        self._rate = 1.0

    def close(self) -> None:
        """Releases the rollout and derivative threads."""
        super().close()
        self.derivatives.close()

    def _scale_regularization(self, factor: float) -> None:
        self._rate = max(self._rate * factor, factor) if factor > 1 else min(
            self._rate * factor, factor)
        self.regularization = min(max(self.regularization * self._rate, _MU_MIN), _MU_MAX)

    def _score(self, rollout, failed: np.ndarray, config: CostConfig):
        residual = self.problem.task.residuals(rollout, config.params)
        return evaluate(self.problem.task.spec.terms, config.weights, config.risk, residual,
                        failed)

    def optimize(self, start: State, config: CostConfig) -> IterationStats:
        """One iteration: derivatives, the backward pass, then the line search in one batch."""
        t_begin = _time.perf_counter()
        p, s = self.problem, self.settings
        T, N, dt = p.horizon_steps, s.num_rollouts, p.timestep
        lo, hi = p.ctrl_lower, p.ctrl_upper
        phases: dict[str, float] = {}

        # 1. Nominal: the current policy re-simulated from the current state.
        t0 = _time.perf_counter()
        policy = self._policy
        if isinstance(policy, FeedbackPolicy):
            scales = line_search_steps(N, s.min_linesearch_step)
            plan = policy.schedule(start.time + np.arange(T) * dt)
            nominal, failed = p.engine.closed_loop(
                start, N, T,
                lambda k, q, v, a: feedback(self._tangent, *(x[k] for x in plan), q, v, a,
                                            scales, lo, hi))
        else:
            actions = policy.actions(start.time + np.arange(T) * dt)[None]
            nominal, failed = p.engine.rollout(start, actions)
        ev = self._score(nominal, failed, config)
        best = int(np.argmin(ev.returns))
        phases["nominal"] = _time.perf_counter() - t0
        nominal_return = float(ev.returns[best])
        rollouts = nominal.shape[0]
        if not math.isfinite(nominal_return):
            return self._stats(t_begin, nominal_return, nominal_return, 0, int(ev.failed.sum()),
                               rollouts, phases["nominal"], phases)
        traj = nominal.row(best)
        u_nom = traj.ctrl[0, :-1]

        # 2. Derivatives along the nominal.
        t0 = _time.perf_counter()
        d = self.derivatives.compute(traj, config)
        phases["derivatives"] = _time.perf_counter() - t0

        # 3. Backward pass, raising the regularisation until it succeeds.
        t0 = _time.perf_counter()
        bp = None
        finite = all(np.isfinite(a).all() for a in (d.A, d.B, d.cost.x, d.cost.u, d.cost.xx,
                                                   d.cost.uu, d.cost.xu))
        for _ in range(_MAX_REGULARIZATION_TRIES if finite else 0):
            bp = backward_pass(d.A, d.B, d.cost, u_nom, lo, hi, self.regularization,
                               Regularization(s.regularization_type), s.action_limits)
            if bp is not None:
                break
            self._scale_regularization(_MU_FACTOR)
        phases["backward"] = _time.perf_counter() - t0
        if bp is None:  # no usable local model (indefinite, or non-finite derivatives)
            return self._stats(t_begin, nominal_return, nominal_return, 0, 0, rollouts,
                               phases["nominal"], phases)

        # 4. Line search over step sizes, closed loop around the nominal, in one batch.
        t0 = _time.perf_counter()
        steps = line_search_steps(N, s.min_linesearch_step)
        ref_q, ref_v, ref_a = traj.qpos[0], traj.qvel[0], traj.act[0]
        tangent = self._tangent

        def controller(k: int, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
            u = u_nom[k] + steps[:, None] * bp.k[k]
            return feedback(tangent, u, ref_q[k], ref_v[k], ref_a[k], bp.K[k], q, v, a, 1.0,
                            lo, hi)

        trial, failed = p.engine.closed_loop(start, N, T, controller)
        ev_trial = self._score(trial, failed, config)
        winner = int(np.argmin(ev_trial.returns))
        phases["linesearch"] = _time.perf_counter() - t0
        rollouts += N
        if ev_trial.returns[winner] <= nominal_return:
            source, index, source_ev, step = trial, winner, ev_trial, float(steps[winner])
        else:  # nothing improved (or all failed): keep the nominal
            source, index, source_ev, step = nominal, best, ev, 0.0
        best_return = float(source_ev.returns[index])
        factor = regularization_factor(nominal_return - best_return, bp.expected, step)
        if factor != 1.0:
            self._scale_regularization(factor)

        # 5. Publish the winner with the new gains.
        win = source.row(index)
        self._publish(
            FeedbackPolicy(tangent, win.time[0], win.qpos[0], win.qvel[0], win.act[0],
                           win.ctrl[0, :-1], bp.K, s.representation, lo, hi),
            trajectory_of(source, index, source_ev, p.task.spec.traces), trial)
        phases["derivatives.transition"] = d.transition_seconds
        phases["derivatives.residual"] = d.residual_seconds
        phases["derivatives.cost"] = d.cost_seconds
        return self._stats(t_begin, best_return, nominal_return, index,
                           int(ev_trial.failed.sum()), rollouts,
                           phases["nominal"] + phases["linesearch"], phases)


__all__ = ["FeedbackPolicy", "ILQGPlanner", "ILQGSettings", "regularization_factor"]
