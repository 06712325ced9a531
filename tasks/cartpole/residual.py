"""Cart-pole swing-up: raise the pole from hanging and balance it with the cart at the goal.

Terms: Vertical (cos(angle) - 1, zero when upright), Centered (cart position - Goal), Velocity
(pole angular velocity), Control (ctrl). Success: over the last second the pole stays within
0.2 rad of upright and the cart within 0.3 m of the goal.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task

# Success thresholds: "upright" and "centred" as a person watching would judge them.
_UPRIGHT_RAD = 0.2
_CENTRED_M = 0.3
_HOLD_S = 1.0


class Cartpole(Task):
    """Swing-up and balance of a pole on a cart."""

    name = "cartpole"
    demo_duration = 6.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._slider = self.joint_qpos("slider")
        self._hinge = self.joint_qpos("hinge")
        self._hinge_dof = self.joint_qvel("hinge")

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        r = np.empty((B, T, 4))
        r[..., 0] = np.cos(rollout.qpos[..., self._hinge]) - 1.0
        r[..., 1] = rollout.qpos[..., self._slider] - params["Goal"]
        r[..., 2] = rollout.qvel[..., self._hinge_dof]
        r[..., 3] = rollout.ctrl[..., 0]
        return r

    def success(self, log: ClosedLoopLog) -> Success:
        hold = log.time >= log.time[-1] - _HOLD_S
        angle = np.angle(np.exp(1j * log.qpos[hold, self._hinge]))  # wrapped to (-pi, pi]
        worst_angle = float(np.max(np.abs(angle)))
        goal = log.parameters["Goal"]
        worst_offset = float(np.max(np.abs(log.qpos[hold, self._slider] - goal)))
        ok = worst_angle < _UPRIGHT_RAD and worst_offset < _CENTRED_M
        return Success(
            ok,
            f"last {_HOLD_S:g} s: max |angle| {worst_angle:.3f} rad (< {_UPRIGHT_RAD}), "
            f"max |cart - goal| {worst_offset:.3f} m (< {_CENTRED_M})",
        )
