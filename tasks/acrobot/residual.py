"""Acrobot swing-up: bring the tip of the two-link pendulum to the target above the shoulder.

Terms: Distance (tip - target in x and z), Velocity (qvel), Control (ctrl). Success: the tip
comes within 0.3 m of the target at some time during the run.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task

# Success radius around the target (m): the tip is then above 3.7 m of a 4 m reach.
_REACHED_M = 0.3


class Acrobot(Task):
    """Swing-up of an underactuated double pendulum."""

    name = "acrobot"
    demo_duration = 10.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._tip = self.sensor("tip")
        self._target = self.sensor("target")

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        r = np.empty((B, T, 5))
        delta = rollout.sensor(self._tip) - rollout.sensor(self._target)
        r[..., 0] = delta[..., 0]
        r[..., 1] = delta[..., 2]
        r[..., 2:4] = rollout.qvel
        r[..., 4] = rollout.ctrl[..., 0]
        return r

    def success(self, log: ClosedLoopLog) -> Success:
        distance = np.sqrt(log.term_values[:, 0] * 2.0)  # Distance is quadratic: 0.5 |r|^2
        best = float(distance.min())
        return Success(
            best < _REACHED_M, f"closest tip-target distance {best:.3f} m (< {_REACHED_M})"
        )
