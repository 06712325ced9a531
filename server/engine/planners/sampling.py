"""Predictive sampling: random search around the nominal plan (MJPC's "Sampling" planner).

The iteration is :class:`~recede.server.engine.planners.base.SamplingBasedPlanner`'s: the plan
resampled at the current time onto ``S`` spline nodes is the nominal, and the best of ``N``
candidates wins. Here the ``N - 1`` candidates besides the nominal add Gaussian noise to every
node and actuator, with standard deviation ``exploration * (hi - lo) / 2`` (relative to half the
control range). With a second exploration value, each candidate uses it with probability 0.2
instead of the first.

With ``sliding_plan`` (MJPC's ``sampling_sliding_plan``) the nominal keeps the plan's own nodes
instead of resampling it: nodes that can no longer affect the horizon are dropped (all but the
last one at or before the start time, and one more before it for cubic plans), a plan without
nodes gets one zero node at the start time, and copies of the last node are appended
``max(H / (S - e), 1e-5)`` apart until there are ``S`` (``H`` the horizon's duration, ``e`` = 1,
2 or 4 for zero-order, linear or cubic; ``H`` apart if ``S <= e``). If the first node lies after
the start time (the clock went back), the plan is first shifted to start there. MJPC shifts the
previous policy too; here published policies never change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recede.server.engine.planners.base import PlanningProblem, SamplingBasedPlanner
from recede.server.engine.settings import setting
from recede.server.engine.spline import Interpolation

# Probability that a candidate uses the second exploration value (MJPC's choice).
_SECOND_EXPLORATION_PROBABILITY = 0.2
# Nodes a sliding plan keeps beyond the horizon, by interpolation (MJPC's).
_SLIDING_EXTRA_NODES = {0: 1, 1: 2, 2: 4}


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
    sliding_plan: bool = setting(
        False, kind=bool, doc="keep the plan's nodes and append new ones (1), or resample (0)"
    )


class SamplingPlanner(SamplingBasedPlanner):
    """Predictive sampling over a spline of actions."""

    name = "sampling"
    index = 0
    prefix = "sampling"
    settings_type = SamplingSettings

    def __init__(self, problem: PlanningProblem, settings: SamplingSettings,
                 rng: np.random.Generator):
        self._half_range = 0.5 * (problem.ctrl_upper - problem.ctrl_lower)
        self._noise_scale = np.full((settings.trajectories, 1, 1),
                                    settings.exploration[0]) * self._half_range
        super().__init__(problem, settings, rng)

    def nominal(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """The resampled plan, or with ``sliding_plan`` the plan's own nodes slid to ``time``."""
        if not self.settings.sliding_plan:
            return super().nominal(time)
        policy, S, p = self._policy, self.settings.spline_points, self.problem
        times, values = policy.times, policy.values
        if len(times) and times[0] > time:  # the clock went back: the plan starts now
            times = times - times[0] + time
        keep = int(np.searchsorted(times, time, side="right")) - 1  # the last node <= time
        if keep > 0 and self.settings.representation == Interpolation.CUBIC:
            keep -= 1  # a cubic segment's slope reads the node before it
        times, values = times[max(keep, 0):], values[max(keep, 0):]
        if len(times) == 0:
            times, values = np.array([time]), policy.actions(np.array([time]))
        extra = _SLIDING_EXTRA_NODES[self.settings.representation]
        spacing = max(p.duration / (S - extra), 1e-5) if S > extra else p.duration
        missing = max(S - len(times), 0)
        times = np.concatenate([times, times[-1] + spacing * np.arange(1, missing + 1)])
        values = np.concatenate([values, np.repeat(values[-1:], missing, axis=0)])
        return times - time, values

    def draw_candidates(self, rng: np.random.Generator, nominal: np.ndarray) -> np.ndarray:
        """``N`` noisy copies of the nominal (the base puts the nominal itself in row 0)."""
        s = self.settings
        N = s.trajectories
        scale = self._noise_scale  # (N, 1, nu): std * (hi - lo) / 2
        if len(s.exploration) > 1 and s.exploration[1] > 0.0:
            second = rng.random(N) < _SECOND_EXPLORATION_PROBABILITY
            std = np.where(second, s.exploration[1], s.exploration[0])
            scale = std[:, None, None] * self._half_range
        noise = rng.standard_normal((N,) + nominal.shape)
        return nominal + noise * scale
