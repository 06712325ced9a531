"""The cross-entropy method: a Gaussian over plans refit to the elites (MJPC's "Cross Entropy").

The iteration is :class:`~recede.server.engine.planners.base.SamplingBasedPlanner`'s. The
distribution over plans is a Gaussian per spline node and actuator: its mean is the published
plan (resampled at the current time onto ``S`` nodes, the nominal and candidate 0), its variance
``var`` is kept by the planner per node index. Each iteration

1. draws candidates ``1 .. N-1`` as ``mean + N(0, max(sqrt(var), s_i))`` per node and actuator,
   with ``s_i = exploration`` (``std_initial``) for the first ``explore_fraction * N`` of them
   and ``std_min`` for the rest; noise is in action units (not scaled by the control range, as
   MJPC), then clamped;
2. after the rollouts takes the ``n_elite`` best candidates that did not fail, and sets the new
   mean to their node values' mean and ``var`` to their sample variance (``n_elite - 1`` in the
   denominator; unchanged when fewer than two elites did not fail).

The new mean is none of the candidates, so the template rolls it out and publishes it unless it
is worse than the nominal (then the best candidate is published; the variance is updated either
way). MJPC publishes the mean unconditionally; the check keeps a plan from getting worse at a
fixed state. The variance starts at ``exploration**2`` and is reset with the plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recede.server.engine.planners.base import PlanningProblem, SamplingBasedPlanner
from recede.server.engine.settings import setting


@dataclass(frozen=True)
class CrossEntropySettings:
    """The ``cross_entropy_*`` settings.

    MJPC's cross-entropy planner reads ``sampling_trajectories``, ``sampling_spline_points``,
    ``sampling_exploration`` and the unprefixed ``std_min``, ``n_elite`` and
    ``explore_fraction``; here they are ``cross_entropy_*`` with the same meanings and defaults
    (``spline_points`` excepted: MJPC's 512 is meant to be set by every task).
    """

    trajectories: int = setting(
        10, kind=int, lower=1, upper=4096, doc="candidate rollouts per iteration (N)")
    spline_points: int = setting(
        10, kind=int, lower=1, upper=512, doc="spline nodes of the plan (S)")
    exploration: float = setting(
        0.3, lower=0.0, doc="initial noise std, and the std of exploring candidates (action units)")
    std_min: float = setting(
        0.3, lower=0.0, doc="smallest noise std of the other candidates (action units)")
    n_elite: int = setting(
        0, kind=int, lower=0, upper=4096,
        doc="elite candidates the distribution is refit to; 0: max(N // 10, 2); at most N")
    explore_fraction: float = setting(
        0.0, lower=0.0, upper=1.0,
        doc="fraction of candidates drawn with at least the initial std")
    representation: int = setting(
        2, kind=int, choices={0: "zero", 1: "linear", 2: "cubic"},
        doc="spline interpolation (MJPC's default: zero-order)")

    @property
    def elites(self) -> int:
        """The number of elites: ``n_elite``, or ``max(N // 10, 2)`` for 0, at most ``N``."""
        n = self.n_elite if self.n_elite > 0 else max(self.trajectories // 10, 2)
        return min(n, self.trajectories)


class CrossEntropyPlanner(SamplingBasedPlanner):
    """The cross-entropy method over a spline of actions."""

    name = "cross_entropy"
    index = 5
    prefix = "cross_entropy"
    settings_type = CrossEntropySettings
    averages = True

    def __init__(self, problem: PlanningProblem, settings: CrossEntropySettings,
                 rng: np.random.Generator):
        N = settings.trajectories
        floor = np.full(N, settings.std_min)
        floor[:int(settings.explore_fraction * N)] = settings.exploration
        self._floor = floor[:, None, None]  # (N, 1, 1) the smallest std of each candidate
        super().__init__(problem, settings, rng)

    def reset(self, initial_action: np.ndarray | None = None) -> None:
        """Forgets the plan and restarts the variance at ``exploration**2``."""
        super().reset(initial_action)
        nu = len(self.problem.ctrl_lower)
        self.variance = np.full((self.settings.spline_points, nu), self.settings.exploration**2)

    def draw_candidates(self, rng: np.random.Generator, nominal: np.ndarray) -> np.ndarray:
        """``N`` draws from the Gaussian around the nominal (row 0 becomes the nominal)."""
        std = np.maximum(np.sqrt(self.variance)[None], self._floor)  # (N, S, nu)
        return nominal + std * rng.standard_normal(std.shape)

    def update_nominal(
        self, candidates: np.ndarray, returns: np.ndarray
    ) -> tuple[np.ndarray, int | None]:
        """The elites' mean (a new plan); the variance is refit to the elites.

        Args:
            candidates: ``(K, S, nu)`` node values; row 0 is the nominal.
            returns: ``(K,)`` total returns; ``inf`` for failed rollouts.

        Returns:
            ``(S, nu)`` the elite mean, and ``None`` (the plan is none of the candidates); the
            nominal and 0 when every candidate failed.
        """
        order = np.argsort(returns, kind="stable")[:self.settings.elites]
        elites = candidates[order[np.isfinite(returns[order])]]  # (E, S, nu)
        if len(elites) == 0:
            return candidates[0], 0
        if len(elites) >= 2:
            self.variance = elites.var(axis=0, ddof=1)
        return elites.mean(axis=0), None
