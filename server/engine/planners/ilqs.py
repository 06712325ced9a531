"""iLQS: predictive sampling and iLQG, switching to whichever improves (MJPC's "iLQS").

The planner holds a predictive-sampling planner and an iLQG planner over the same problem and
publishes the policy of the *active* one. Each iteration (as MJPC's):

1. If iLQG was active, its policy is re-simulated from the current state (closed loop, full
   feedback) and the actions fitted by least squares onto sampling's spline nodes
   (``theta = argmin |M theta - u|``, ``M`` the ``(T-1, S)`` interpolation matrix; clamped),
   which becomes sampling's plan. That rollout's return is the *reference*; if sampling was
   active, the reference is sampling's nominal return.
2. Sampling iterates. If a noisy candidate won (not the nominal) and beats the reference,
   sampling is active and the iteration ends.
3. Otherwise, if sampling was active, iLQG starts from sampling's nominal plan; iLQG iterates.
   iLQG becomes active if its result beats sampling's best (sampling was active) or iLQG's own
   nominal (iLQG was active). If nothing improved, the active planner stays.

MJPC compares with the first line-search rollout's return where iLQG was active; here it is
iLQG's nominal. The previous policy is simply the policy published before (MJPC picks it from
the two planners in four cases; publishing one policy makes each case right by construction).

Settings: iLQS has none of its own; it reads ``sampling_*`` and ``ilqg_*`` as MJPC does.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass
from typing import Any

import numpy as np

from recede.protocol.policy import FeedbackPolicy, feedback
from recede.server.engine.cost import evaluate
from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners.base import IterationStats, Planner, PlanningProblem
from recede.server.engine.planners.ilqg import ILQGPlanner, ILQGSettings
from recede.server.engine.planners.sampling import SamplingPlanner, SamplingSettings
from recede.server.engine.spline import SplinePolicy
from recede.server.engine.state import State

SAMPLING, ILQG = "sampling", "ilqg"


@dataclass(frozen=True, init=False, eq=False, repr=False)
class ILQSSettings:
    """iLQS's settings: none of its own (no ``ilqs_*``); predictive sampling's and iLQG's.

    Attributes:
        sampling: the ``sampling_*`` settings.
        ilqg: the ``ilqg_*`` settings.
    """

    def __init__(self, sampling: SamplingSettings | None = None,
                 ilqg: ILQGSettings | None = None):
        # Not dataclass fields: the settings of the own prefix (ilqs_*) are none.
        object.__setattr__(self, "sampling", sampling or SamplingSettings())
        object.__setattr__(self, "ilqg", ilqg or ILQGSettings())

    def __repr__(self) -> str:
        return f"ILQSSettings(sampling={self.sampling!r}, ilqg={self.ilqg!r})"



class ILQSPlanner(Planner):
    """Predictive sampling and iLQG, publishing the policy of the one that improves."""

    name = "ilqs"
    index = 3
    prefix = "ilqs"
    settings_type = ILQSSettings
    shared_prefixes = (SamplingPlanner.prefix, ILQGPlanner.prefix)
    stochastic = True
    differentiable = True

    def __init__(self, problem: PlanningProblem, settings: ILQSSettings, rng: np.random.Generator):
        super().__init__(problem, settings, rng)
        self.sampling = SamplingPlanner(problem, settings.sampling, rng)
        self.ilqg = ILQGPlanner(problem, settings.ilqg, rng)
        # Least-squares fit of spline nodes to knot actions: (S, T-1), fixed with the problem.
        self._fit = np.linalg.pinv(self.sampling._knots.matrix)
        self.reset()

    @classmethod
    def candidates(cls, settings: Any) -> int:
        """Sampling's candidates, the conversion rollout, and iLQG's two batches."""
        return settings.sampling.trajectories + 1 + 2 * settings.ilqg.num_rollouts

    def reset(self, initial_action: np.ndarray | None = None) -> None:
        """Both planners start over from ``initial_action``; sampling is active."""
        self.sampling.reset(initial_action)
        self.ilqg.reset(initial_action)
        self.active = SAMPLING
        self._restart(self.sampling.policy)

    def close(self) -> None:
        """Releases both planners' threads."""
        self.sampling.close()
        self.ilqg.close()

    def _ilqg_as_spline(self, start: State, config: CostConfig) -> float:
        """Fits iLQG's re-simulated actions onto sampling's nodes; returns that rollout's return."""
        p = self.problem
        lo, hi, T = p.ctrl_lower, p.ctrl_upper, p.horizon_steps
        times = start.time + np.arange(T) * p.timestep
        policy = self.ilqg.policy
        if isinstance(policy, FeedbackPolicy):
            plan, tangent = policy.schedule(times), self.ilqg._tangent
            rollout, failed = p.engine.closed_loop(
                start, 1, T,
                lambda k, q, v, a: feedback(tangent, *(x[k] for x in plan), q, v, a, 1.0, lo, hi))
        else:
            rollout, failed = p.engine.rollout(start, policy.actions(times)[None])
        ev = evaluate(p.task.spec.terms, config.weights, config.risk,
                      p.task.residuals(rollout, config.params), failed)
        theta = np.clip(self._fit @ rollout.ctrl[0, :-1], lo, hi)  # (S, nu)
        nodes = start.time + self.sampling._knots.node_offsets
        # The inner planners are this planner's parts: it sets their plans.
        self.sampling._adopt(SplinePolicy(nodes, theta, self.sampling.settings.representation,
                                          lo, hi))
        return float(ev.returns[0])

    def optimize(self, start: State, config: CostConfig) -> IterationStats:
        """One iteration: sampling, then iLQG unless sampling improved (see the module)."""
        t_begin = _time.perf_counter()
        p = self.problem
        previous = self.active
        phases: dict[str, float] = {}
        rollouts = failed = 0
        rollout_seconds = 0.0

        if previous == ILQG:
            t0 = _time.perf_counter()
            reference = self._ilqg_as_spline(start, config)
            phases["convert"] = _time.perf_counter() - t0
            rollouts, failed = 1, int(not np.isfinite(reference))
            rollout_seconds += phases["convert"]
        before = self.sampling.policy
        s = self.sampling.optimize(start, config)
        published = {SAMPLING: self.sampling.policy is not before, ILQG: False}
        phases.update({f"sampling.{k}": v for k, v in s.phases.items()})
        rollouts, failed = rollouts + s.rollouts, failed + s.failed
        rollout_seconds += s.rollout_seconds
        if previous == SAMPLING:
            reference = s.nominal_return
        stats = s
        if published[SAMPLING] and s.winner > 0 and s.best_return < reference:
            self.active = SAMPLING
        else:
            if previous == SAMPLING:  # iLQG starts from sampling's nominal
                nodes = start.time + self.sampling._knots.node_offsets
                self.ilqg._adopt(SplinePolicy(nodes, before.actions(nodes),
                                              self.sampling.settings.representation,
                                              p.ctrl_lower, p.ctrl_upper))
            seed = self.ilqg.policy
            g = self.ilqg.optimize(start, config)
            published[ILQG] = self.ilqg.policy is not seed
            phases.update({f"ilqg.{k}": v for k, v in g.phases.items()})
            rollouts, failed = rollouts + g.rollouts, failed + g.failed
            rollout_seconds += g.rollout_seconds
            if previous == ILQG:
                reference = g.nominal_return
            if published[ILQG] and g.best_return < (
                    s.best_return if previous == SAMPLING else g.nominal_return):
                self.active = ILQG
            if self.active == ILQG:
                stats = g
        planner = self.sampling if self.active == SAMPLING else self.ilqg
        if published[self.active]:
            self._publish(planner.policy, planner.best_trajectory(), planner._candidates)
            best_return, winner = stats.best_return, stats.winner
        else:  # nothing to publish (every rollout failed): the plan is kept
            best_return, winner = reference, 0
        return self._stats(t_begin, best_return, reference, winner, failed, rollouts,
                           rollout_seconds, phases)
