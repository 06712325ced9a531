"""Planning over randomised models: the ``robust_*`` settings, the copies, the risk aggregates.

Every planner on :class:`~recede.server.engine.planners.base.SamplingBasedPlanner` can score each
candidate on ``K`` randomised copies of the planning model instead of the model itself. A task
declares what is uncertain as ``robust_*`` numerics (MJPC's names where MJPC has them, as its
robust sampling planner's ``robust_repetitions``, ``robust_xfrc`` and ``robust_xfrc_rate``):

* ``robust_mass = "lo hi"``: every body's mass and inertia scaled by a factor drawn uniformly in
  ``[lo, hi]`` (one factor per body and copy);
* ``robust_friction = "lo hi"``: every geom's friction (all three coefficients) scaled likewise;
* ``robust_gain = "lo hi"``: every actuator's gain (``gainprm[0]``) scaled likewise;
* ``robust_xfrc = std``: a random wrench on every body (force N, torque N m per component), an
  Ornstein-Uhlenbeck process in time, MJPC's: ``w_0 = 0``,
  ``w_t = rho w_(t-1) + sigma e_t`` with ``rho = exp(-dt / robust_xfrc_rate)``,
  ``sigma = std sqrt(1 - rho^2)``, ``e_t`` standard normal (applied through ``xfrc_applied``).

Robust mode is on when anything is perturbed (a range other than ``1 1`` or ``robust_xfrc > 0``);
then each candidate is rolled out on the ``K = robust_repetitions`` copies in the same batch
(``B K`` rollouts, one model per rollout), and its score is a risk aggregate of its ``K`` returns
(:func:`risk_scores`). A failed copy scores ``inf``, so its candidate's score is ``inf`` under
every aggregate and it never wins. All candidates see the same ``K`` copies and wrench sequences
(common random numbers: candidates differ only by their plans). The copies are drawn from the
planner's seeded generator at the first iteration after a reset and again every ``robust_redraw``
iterations (0: never; Hydrax also draws its randomised models once).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import mujoco
import numpy as np

from recede.server.engine.settings import setting

#: ``robust_risk`` values.
MEAN, WORST, CVAR = 0, 1, 2


# A range setting: two positive scale factors 'lo hi', (1, 1) changing nothing.
_RANGE = dict(kind=tuple, lower=0.0, lower_open=True, count=(2, 2))


# The numeric prefix of robust planning's settings (robust_repetitions, robust_mass, ...).
ROBUST_PREFIX = "robust"


@dataclass(frozen=True)
class RobustSettings:
    """The ``robust_*`` settings that every sampling-based planner reads (default: off)."""

    repetitions: int = setting(
        1, kind=int, lower=1, upper=64,
        doc="randomised copies K each candidate is rolled out on (robust mode only)")
    xfrc: float = setting(
        0.0, lower=0.0,
        doc="std of the random wrench on every body per component (N, N m); 0 = none")
    xfrc_rate: float = setting(
        0.1, lower=0.0, lower_open=True,
        doc="time constant of the wrench's Ornstein-Uhlenbeck process (s)")
    mass: tuple = setting(
        (1.0, 1.0), **_RANGE, doc="body mass and inertia scale factors 'lo hi' (uniform per body)")
    friction: tuple = setting(
        (1.0, 1.0), **_RANGE, doc="geom friction scale factors 'lo hi' (uniform per geom)")
    gain: tuple = setting(
        (1.0, 1.0), **_RANGE,
        doc="actuator gain (gainprm[0]) scale factors 'lo hi' (uniform per actuator)")
    risk: int = setting(
        MEAN, kind=int, choices={MEAN: "mean", WORST: "worst case", CVAR: "CVaR"},
        doc="how a candidate's K returns make its score")
    alpha: float = setting(
        0.25, lower=0.0, lower_open=True, upper=1.0,
        doc="CVaR level: the mean of the worst ceil(alpha K) returns (robust_risk 2)")
    redraw: int = setting(
        0, kind=int, lower=0, upper=1_000_000,
        doc="iterations between redraws of the copies (0: drawn once after each reset)")

    @property
    def enabled(self) -> bool:
        """Whether anything is perturbed (otherwise candidates are scored on the model itself)."""
        return self.xfrc > 0.0 or any(r != (1.0, 1.0) for r in (self.mass, self.friction,
                                                                 self.gain))


def risk_scores(returns: np.ndarray, risk: int, alpha: float) -> np.ndarray:
    """Each candidate's score from its returns on the copies.

    Args:
        returns: ``(B, K)`` returns (lower is better; ``inf`` for a failed copy).
        risk: :data:`MEAN`, :data:`WORST` (the largest return) or :data:`CVAR` (the mean of the
            ``ceil(alpha K)`` largest).
        alpha: the CVaR level in ``(0, 1]``.

    Returns:
        ``(B,)`` scores; ``inf`` wherever a copy failed.
    """
    if risk == MEAN:
        return returns.mean(axis=1)
    if risk == WORST:
        return returns.max(axis=1)
    K = returns.shape[1]
    tail = max(int(np.ceil(alpha * K - 1e-9)), 1)
    return np.sort(returns, axis=1)[:, K - tail:].mean(axis=1)


def ou_wrenches(rng: np.random.Generator, K: int, T: int, nbody: int, std: float, rate: float,
                dt: float) -> np.ndarray:
    """``K`` Ornstein-Uhlenbeck wrench sequences on every body but the world (MJPC's process).

    The recursion ``w_t = rho w_(t-1) + sigma e_t`` (``w_0 = 0``) is the product with the lower
    triangular matrix ``L[t, s] = sigma rho^(t-s)``, so no loop over time.

    Args:
        rng: the generator to draw from.
        K: sequences (copies).
        T: steps.
        nbody: bodies of the model (the world's row stays zero).
        std: stationary std per component (N, N m).
        rate: time constant (s).
        dt: timestep (s).

    Returns:
        ``(K, T, nbody, 6)`` wrenches (force then torque, as ``xfrc_applied``).
    """
    rho = np.exp(-dt / rate)
    sigma = std * np.sqrt(1.0 - rho**2)
    e = rng.standard_normal((K, T - 1, nbody - 1, 6))
    lag = np.arange(T - 1)[:, None] - np.arange(T - 1)[None, :]
    L = np.where(lag >= 0, sigma * rho ** np.maximum(lag, 0), 0.0)  # (T-1, T-1)
    out = np.zeros((K, T, nbody, 6))
    out[:, 1:, 1:] = np.einsum("ts,ksbj->ktbj", L, e)
    return out


class RandomisedModels:
    """``K`` randomised copies of a planning model, redrawn in place.

    Args:
        model: the planning model (never changed).
        settings: the ranges and ``K``.
    """

    def __init__(self, model: mujoco.MjModel, settings: RobustSettings):
        self.model = model
        self.settings = settings
        self.copies = [copy.deepcopy(model) for _ in range(settings.repetitions)]
        self.xfrc: np.ndarray | None = None  # (K, T, nbody, 6) after a draw with pushes
        self.draws = 0

    def draw(self, rng: np.random.Generator, T: int) -> None:
        """Draws new parameters for every copy (and new wrench sequences of ``T`` steps)."""
        m, s, K = self.model, self.settings, len(self.copies)
        mass = rng.uniform(*s.mass, size=(K, m.nbody))
        friction = rng.uniform(*s.friction, size=(K, m.ngeom))
        gain = rng.uniform(*s.gain, size=(K, m.nu))
        for k, c in enumerate(self.copies):
            c.body_mass[:] = m.body_mass * mass[k]
            c.body_inertia[:] = m.body_inertia * mass[k][:, None]
            c.geom_friction[:] = m.geom_friction * friction[k][:, None]
            c.actuator_gainprm[:, 0] = m.actuator_gainprm[:, 0] * gain[k]
        self.xfrc = (ou_wrenches(rng, K, T, m.nbody, s.xfrc, s.xfrc_rate, m.opt.timestep)
                     if s.xfrc > 0.0 else None)
        self.draws += 1

    def batch(self, B: int) -> tuple[list[mujoco.MjModel], np.ndarray | None]:
        """Models and wrenches for ``B`` candidates on every copy, candidate-major.

        Returns:
            ``B K`` models (rollout ``b K + k`` is candidate ``b`` on copy ``k``) and
            ``(B K, T, nbody, 6)`` wrenches, or None without pushes.
        """
        xfrc = None
        if self.xfrc is not None:
            xfrc = np.broadcast_to(self.xfrc[None], (B,) + self.xfrc.shape).reshape(
                (-1,) + self.xfrc.shape[1:])
        return self.copies * B, xfrc
