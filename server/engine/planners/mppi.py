"""MPPI: the temperature-weighted average of the candidates (beyond MJPC).

Model predictive path integral control, as Judo's and Hydrax's ``MPPI``.

The iteration is :class:`~recede.server.engine.planners.base.SamplingBasedPlanner`'s. Candidates
``1 .. N-1`` add Gaussian noise of std ``exploration * (hi - lo) / 2`` to every node and actuator
of the nominal (as predictive sampling). The new plan averages all ``N`` candidates' node values
(the nominal included) with weights

    w_i ∝ exp(-(J_i - J_min) / (temperature * σ_J)),

where ``J_i`` are the total returns, ``J_min`` the smallest and ``σ_J`` the standard deviation of
the returns of the candidates that did not fail. Normalising by the spread makes the temperature
dimensionless and the same for every task and cost scale: at ``temperature = 1`` a candidate one
standard deviation worse than the best weighs ``1/e`` of it; small temperatures approach
predictive sampling (the best wins), large ones the plain mean. Failed candidates weigh 0; when
all finite returns are equal the weights are uniform. (Hydrax and Judo divide the raw cost by the
temperature, which must then be tuned to each task's cost scale.)

The average is none of the candidates, so the template rolls it out and publishes it unless it
is worse than the nominal (then the best candidate is published).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recede.server.engine.planners.base import PlanningProblem, SamplingBasedPlanner
from recede.server.engine.settings import setting


@dataclass(frozen=True)
class MPPISettings:
    """The ``mppi_*`` settings."""

    trajectories: int = setting(
        10, kind=int, lower=1, upper=4096, doc="candidate rollouts per iteration (N)")
    spline_points: int = setting(
        10, kind=int, lower=1, upper=512, doc="spline nodes of the plan (S)")
    exploration: float = setting(
        0.3, lower=0.0, doc="noise std relative to half the control range")
    temperature: float = setting(
        0.5, lower=0.0, lower_open=True, upper=1e6,
        doc="temperature, in standard deviations of the candidates' returns (dimensionless)")
    representation: int = setting(
        2, kind=int, choices={0: "zero", 1: "linear", 2: "cubic"}, doc="spline interpolation")


def mppi_weights(returns: np.ndarray, temperature: float) -> np.ndarray:
    """Normalised MPPI weights of returns (see the module docstring).

    Args:
        returns: ``(K,)`` total returns; ``inf`` (or NaN) for failed rollouts.
        temperature: in standard deviations of the finite returns.

    Returns:
        ``(K,)`` non-negative weights summing to 1; all zero when no return is finite.
    """
    finite = np.isfinite(returns)
    weights = np.zeros(len(returns))
    if not finite.any():
        return weights
    J = returns[finite]
    spread = J.std()
    excess = J - J.min()  # >= 0, and 0 for the best: the exponent never overflows
    scaled = excess / (temperature * spread) if spread > 0 else np.zeros_like(J)
    w = np.exp(-scaled)
    weights[finite] = w / w.sum()
    return weights


class MPPIPlanner(SamplingBasedPlanner):
    """MPPI over a spline of actions."""

    name = "mppi"
    index = 7
    prefix = "mppi"
    settings_type = MPPISettings
    averages = True

    def __init__(self, problem: PlanningProblem, settings: MPPISettings,
                 rng: np.random.Generator):
        self._scale = settings.exploration * 0.5 * (problem.ctrl_upper - problem.ctrl_lower)
        super().__init__(problem, settings, rng)

    def draw_candidates(self, rng: np.random.Generator, nominal: np.ndarray) -> np.ndarray:
        """``N`` noisy copies of the nominal (the base puts the nominal itself in row 0)."""
        noise = rng.standard_normal((self.settings.trajectories,) + nominal.shape)
        return nominal + noise * self._scale

    def update_nominal(
        self, candidates: np.ndarray, returns: np.ndarray
    ) -> tuple[np.ndarray, int | None]:
        """The weighted average of the candidates, a new plan.

        Args:
            candidates: ``(K, S, nu)`` node values; row 0 is the nominal.
            returns: ``(K,)`` total returns; ``inf`` for failed rollouts.

        Returns:
            ``(S, nu)`` the weighted average and ``None``; the nominal and 0 when every
            candidate failed.
        """
        weights = mppi_weights(returns, self.settings.temperature)
        if not weights.any():
            return candidates[0], 0
        return np.tensordot(weights, candidates, axes=1), None
