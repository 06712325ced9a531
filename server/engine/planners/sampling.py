"""Predictive sampling: random search around the nominal plan (MJPC's "Sampling" planner).

The iteration is :class:`~recede.server.engine.planners.base.SamplingBasedPlanner`'s: the plan
resampled at the current time onto ``S`` spline nodes is the nominal, and the best of ``N``
candidates wins. Here the ``N - 1`` candidates besides the nominal add Gaussian noise to every
node and actuator, with standard deviation ``exploration * (hi - lo) / 2`` (relative to half the
control range). With a second exploration value, each candidate uses it with probability 0.2
instead of the first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recede.server.engine.planners.base import PlanningProblem, SamplingBasedPlanner
from recede.server.engine.settings import setting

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
