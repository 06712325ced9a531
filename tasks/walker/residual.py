"""Walker: stand with the torso high and upright, moving at the commanded speed.

Terms: Control (ctrl), Height (torso height - Height Goal), Rotation (torso z-axis . z - 1),
Speed (centre-of-mass x velocity - Speed Goal). Success: over the last second the torso stays
above 1.0 m and upright within 30 degrees, and the mean speed is within 0.3 m/s of the goal.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task

_MIN_HEIGHT_M = 1.0  # standing: the torso centre stays this high
_MAX_TILT_RAD = np.deg2rad(30.0)
_SPEED_TOLERANCE = 0.3  # m/s
_HOLD_S = 1.0


class Walker(Task):
    """A planar biped."""

    name = "walker"
    demo_duration = 4.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._position = self.sensor("torso_position")
        self._zaxis = self.sensor("torso_zaxis")
        self._velocity = self.sensor("torso_subtreelinvel")
        self._z, self._x = self.joint_qpos("root_z"), self.joint_qpos("root_x")
        self._pitch = self.joint_qpos("root_y")

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        r = np.empty((B, T, 9))
        r[..., 0:6] = rollout.ctrl
        r[..., 6] = rollout.sensor(self._position)[..., 2] - params["Height Goal"]
        r[..., 7] = rollout.sensor(self._zaxis)[..., 2] - 1.0
        r[..., 8] = rollout.sensor(self._velocity)[..., 0] - params["Speed Goal"]
        return r

    def success(self, log: ClosedLoopLog) -> Success:
        hold = log.time >= log.time[-1] - _HOLD_S
        height = 1.3 + log.qpos[hold, self._z]  # the torso starts 1.3 m up
        tilt = np.abs(log.qpos[hold, self._pitch])
        times = log.time[hold]
        speed = (log.qpos[hold, self._x][-1] - log.qpos[hold, self._x][0]) / (times[-1] - times[0])
        goal = log.parameters["Speed Goal"]
        ok = (height.min() > _MIN_HEIGHT_M and tilt.max() < _MAX_TILT_RAD
              and abs(speed - goal) < _SPEED_TOLERANCE)
        return Success(ok, f"last {_HOLD_S:g} s: min height {height.min():.2f} m (> "
                       f"{_MIN_HEIGHT_M}), max tilt {np.rad2deg(tilt.max()):.0f} deg (< 30), "
                       f"speed {speed:.2f} m/s (goal {goal:g} +- {_SPEED_TOLERANCE})")
