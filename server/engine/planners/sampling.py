"""Predictive sampling: random search around the nominal plan (MJPC's "Sampling" planner).

Each iteration resamples the current plan at the current time onto ``S`` spline nodes (the
nominal), draws ``N - 1`` candidates by adding Gaussian noise to every node and actuator, with
standard deviation ``exploration * (hi - lo) / 2`` (relative to half the control range), clamps
them, rolls all ``N`` out in one batch and publishes the candidate with the lowest total return.
Candidate 0 is the unperturbed nominal, so the plan never gets worse under a fixed cost and state.
With a second exploration value, each candidate uses it with probability 0.2 instead of the first.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass

import numpy as np

from recede.server.engine.cost import evaluate
from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners.base import (
    IterationStats,
    Planner,
    PlanningProblem,
    trajectory_of,
)
from recede.server.engine.settings import setting
from recede.server.engine.spline import Interpolation, KnotSchedule, SplinePolicy
from recede.server.engine.state import State

# Probability that a candidate uses the second exploration value (MJPC's choice).
_SECOND_EXPLORATION_PROBABILITY = 0.2


@dataclass(frozen=True)
class SamplingSettings:
    """The ``sampling_*`` settings."""

    trajectories: int = setting(
        10, kind=int, lower=1, upper=4096, doc="candidate rollouts per iteration (N)"
    )
    spline_points: int = setting(
        10, kind=int, lower=1, upper=512, doc="spline nodes of the plan (S)"
    )
    exploration: tuple = setting(
        (0.1, 0.0), kind=tuple, lower=0.0, count=(1, 2),
        doc="noise std relative to half the control range; optional second std (p = 0.2)",
    )
    representation: int = setting(
        2, kind=int, choices={0: "zero", 1: "linear", 2: "cubic"}, doc="spline interpolation"
    )


class SamplingPlanner(Planner):
    """Predictive sampling over a spline of actions."""

    name = "sampling"
    index = 0
    prefix = "sampling"
    settings_type = SamplingSettings
    stochastic = True

    def __init__(self, problem: PlanningProblem, settings: SamplingSettings, rng: np.random.Generator):
        super().__init__(problem, settings, rng)
        self._knots = KnotSchedule(problem.duration, problem.horizon_steps, problem.timestep,
                                   settings.spline_points, settings.representation,
                                   problem.ctrl_lower, problem.ctrl_upper)
        self._noise_scale = np.full((settings.trajectories, 1, 1), settings.exploration[0]) * (
            0.5 * (problem.ctrl_upper - problem.ctrl_lower))
        self.reset()

    def reset(self, initial_action: np.ndarray | None = None) -> None:
        p = self.problem
        self._restart(SplinePolicy.initial(initial_action, self.settings.representation,
                                           p.ctrl_lower, p.ctrl_upper))

    def sample_candidates(self, nominal: np.ndarray) -> np.ndarray:
        """Draws the candidates around a nominal plan.

        Args:
            nominal: ``(S, nu)`` node actions.

        Returns:
            ``(N, S, nu)`` candidates, clamped; candidate 0 is ``nominal`` itself.
        """
        p, s = self.problem, self.settings
        lo, hi = p.ctrl_lower, p.ctrl_upper
        N = s.trajectories
        scale = self._noise_scale  # (N, 1, nu): std * (hi - lo) / 2
        if len(s.exploration) > 1 and s.exploration[1] > 0.0:
            second = self.rng.random(N) < _SECOND_EXPLORATION_PROBABILITY
            std = np.where(second, s.exploration[1], s.exploration[0])
            scale = std[:, None, None] * (0.5 * (hi - lo))
        noise = self.rng.standard_normal((N,) + nominal.shape)
        values = nominal + noise * scale
        np.maximum(values, lo, out=values)
        np.minimum(values, hi, out=values)
        values[0] = nominal
        return values

    def optimize(self, start: State, config: CostConfig) -> IterationStats:
        t_begin = _time.perf_counter()
        p, s = self.problem, self.settings
        lo, hi = p.ctrl_lower, p.ctrl_upper
        N = s.trajectories
        kind = Interpolation(s.representation)

        # 1. The nominal: the current plan resampled onto fresh nodes from the start time.
        nodes = start.time + self._knots.node_offsets
        nominal = self._policy.actions(nodes)  # (S, nu), clamped

        # 2. Candidates: nominal plus noise relative to half the control range.
        values = self.sample_candidates(nominal)

        # 3. Actions at the knots (the terminal knot repeats the last action, as MJPC).
        actions = self._knots.actions(values)

        # 4. Roll out, score, pick the best; failed rollouts score inf.
        t_roll = _time.perf_counter()
        rollout, failed = p.engine.rollout(start, actions)
        rollout_seconds = _time.perf_counter() - t_roll
        residual = p.task.residuals(rollout, config.params)
        ev = evaluate(p.task.spec.terms, config.weights, config.risk, residual, failed)
        winner = int(np.argmin(ev.returns))
        nfailed = int(ev.failed.sum())

        if np.isfinite(ev.returns[winner]):
            self._publish(SplinePolicy(nodes, values[winner], kind, lo, hi),
                          trajectory_of(rollout, winner, ev, p.task.spec.traces), rollout)
        # else: every candidate failed; keep the current plan.
        best, nominal_return = float(ev.returns[winner]), float(ev.returns[0])
        return self._stats(t_begin, best, nominal_return, winner, nfailed, N, rollout_seconds,
                           {"rollout": rollout_seconds})
