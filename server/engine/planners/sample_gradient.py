"""Sample gradient: predictive sampling plus steps along a sampled gradient (MJPC's planner).

The iteration is :class:`~recede.server.engine.planners.base.SamplingBasedPlanner`'s, over
``N = samples`` candidates of which the last ``G = trajectories`` (at most ``N - 1``) are
gradient candidates:

* candidate 0 is the nominal ``theta``; candidates ``1 .. N-G-1`` add Gaussian noise of std
  ``sigma = exploration`` to every node and actuator (action units, as MJPC), clamped;
* the ``G`` gradient candidates were built by the previous iteration and are resampled onto this
  iteration's nodes (before the first, and after a reset, they are noisy candidates too);
* the best candidate wins, as in predictive sampling.

Then the next iteration's gradient candidates are built from the ``n = N - G`` noisy candidates
(the nominal included) with NES fitness shaping (Wierstra et al., 2014): with ranks ``k = 1..n``
by return (best first), utilities ``u_k = max(0, log(n/2 + 1) - log k) / sum - 1/n`` and
perturbations ``delta_i = theta_i - theta``, the search direction is
``d = sum_i u_k(i) delta_i / n``, filtered as ``gf d + (1 - gf) d_prev`` with
``gf = filter``, and the candidates are ``clamp(theta + (s_j / sigma) (gf d + (1 - gf) d_prev))``
for step sizes ``s_j`` log-spaced from 2 down to 1e-3. (bug, not copied) MJPC ranks by the
candidates' indices instead of their ranks and steps against ``d``, away from the better samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners.base import (
    IterationStats,
    PlanningProblem,
    SamplingBasedPlanner,
)
from recede.server.engine.planners.robust import RobustSettings
from recede.server.engine.settings import setting
from recede.server.engine.spline import interpolation_matrix
from recede.server.engine.state import State

# Step sizes along the gradient, log-spaced from the first to the second (MJPC's).
_MAX_STEP, _MIN_STEP = 2.0, 1e-3


@dataclass(frozen=True)
class SampleGradientSettings:
    """The ``sample_gradient_*`` settings.

    MJPC reads ``N`` from ``sampling_trajectories`` and ``sigma`` from ``sampling_exploration``;
    here they are ``sample_gradient_samples`` and ``sample_gradient_exploration``.
    ``sample_gradient_trajectories`` and ``sample_gradient_filter`` are MJPC's names.
    """

    samples: int = setting(
        10, kind=int, lower=1, upper=4096, doc="candidate rollouts per iteration (N)")
    trajectories: int = setting(
        2, kind=int, lower=0, upper=4095,
        doc="gradient candidates among them (G, at most N - 1; MJPC's default is 0)")
    filter: float = setting(
        1.0, lower=0.0, upper=1.0, doc="weight of the new gradient against the previous one")
    exploration: float = setting(0.1, lower=0.0, doc="noise std sigma (action units)")
    spline_points: int = setting(
        10, kind=int, lower=1, upper=512, doc="spline nodes of the plan (S)")
    representation: int = setting(
        2, kind=int, choices={0: "zero", 1: "linear", 2: "cubic"}, doc="spline interpolation")


def nes_utilities(n: int) -> np.ndarray:
    """``(n,)`` NES fitness-shaping utilities by rank (best first); they sum to 0."""
    raw = np.maximum(0.0, np.log(0.5 * n + 1.0) - np.log(np.arange(1, n + 1)))
    return raw / raw.sum() - 1.0 / n


class SampleGradientPlanner(SamplingBasedPlanner):
    """Predictive sampling with candidates along a sampled (NES) gradient."""

    name = "sample_gradient"
    index = 6
    prefix = "sample_gradient"
    settings_type = SampleGradientSettings

    def __init__(self, problem: PlanningProblem, settings: SampleGradientSettings,
                 rng: np.random.Generator):
        G = min(settings.trajectories, settings.samples - 1)
        self._G, self._noisy = G, settings.samples - G
        self._steps = np.logspace(np.log10(_MAX_STEP), np.log10(_MIN_STEP), G)
        self._utilities = nes_utilities(self._noisy)
        self._start = 0.0
        super().__init__(problem, settings, rng)

    @classmethod
    def candidates(cls, settings: Any, robust: RobustSettings | None = None) -> int:
        """``samples``: the gradient candidates are among them (each on the ``K`` copies)."""
        robust = cls.robustness(settings, robust)
        return int(settings.samples) * (robust.repetitions if robust.enabled else 1)

    def reset(self, initial_action: np.ndarray | None = None) -> None:
        """Forgets the plan, the gradient and the gradient candidates."""
        super().reset(initial_action)
        self._gradient_values: np.ndarray | None = None  # (G, S, nu) at _gradient_nodes
        self._gradient_nodes: np.ndarray | None = None
        self._direction: np.ndarray | None = None  # (S, nu) the last (unfiltered) direction

    def optimize(self, start: State, config: CostConfig) -> IterationStats:
        """The template's iteration (it needs the start time to resample its candidates)."""
        self._start = start.time
        return super().optimize(start, config)

    def draw_candidates(self, rng: np.random.Generator, nominal: np.ndarray) -> np.ndarray:
        """``N`` candidates: noisy copies, then last iteration's gradient candidates resampled."""
        s = self.settings
        noise = rng.standard_normal((s.samples,) + nominal.shape)
        values = nominal + s.exploration * noise
        if self._gradient_values is not None and self._G > 0:
            nodes = self._start + self._knots.node_offsets
            W = interpolation_matrix(self._gradient_nodes, nodes, self._knots.kind)  # (S, S)
            values[self._noisy:] = np.einsum("ts,gsu->gtu", W, self._gradient_values)
        return values

    def update_nominal(self, candidates: np.ndarray, returns: np.ndarray) -> tuple[np.ndarray, int]:
        """The best candidate wins; the next gradient candidates are built around the nominal.

        Args:
            candidates: ``(N, S, nu)`` node values; row 0 is the nominal.
            returns: ``(N,)`` total returns; ``inf`` for failed rollouts.

        Returns:
            ``(S, nu)`` the best candidate and its index.
        """
        s, G, n = self.settings, self._G, self._noisy
        if G > 0 and s.exploration > 0.0:
            theta = candidates[0]
            delta = candidates[:n] - theta  # (n, S, nu)
            ranks = np.empty(n, dtype=int)
            ranks[np.argsort(returns[:n], kind="stable")] = np.arange(n)
            d = np.tensordot(self._utilities[ranks], delta, axes=1) / n  # (S, nu)
            previous = d if self._direction is None else self._direction
            self._direction = d
            filtered = s.filter * d + (1.0 - s.filter) * previous
            steps = (self._steps / s.exploration)[:, None, None]
            self._gradient_values = np.clip(theta + steps * filtered, self.problem.ctrl_lower,
                                            self.problem.ctrl_upper)
            self._gradient_nodes = self._start + self._knots.node_offsets
        return super().update_nominal(candidates, returns)
