"""Humanoid walk: a 21-joint humanoid walks at ``Speed`` m/s along ``Heading`` (rad).

Terms (after MJPC's Humanoid Walk, with its term slices in the declared order): Height (torso
height above the mean foot height minus ``Torso``), Balance (capture point minus the point
between the feet, horizontally), Upright (torso and pelvis z axes tilted off vertical, x and y),
Heading (torso x axis in the plane minus the heading direction), Posture (joint angles from the
home posture), Velocity (centre-of-mass velocity minus ``Speed`` along the heading), Move Feet
(centre-of-mass velocity minus the mean foot velocity: feet that keep up step), Control.
Success: over the last 2 s the torso stays above 1.0 m and the mean velocity along the heading is
within 0.3 m/s of ``Speed``.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task
from recede.tasks.humanoid_stand.residual import balance_error

_MIN_TORSO_M = 1.0
_SPEED_TOLERANCE = 0.3
_HOLD_S = 2.0


class HumanoidWalk(Task):
    """A humanoid walking at a commanded speed and heading."""

    name = "humanoid_walk"
    demo_duration = 8.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._torso = self.sensor("torso_position")
        self._torso_z, self._torso_x = self.sensor("torso_zaxis"), self.sensor("torso_xaxis")
        self._pelvis_z = self.sensor("pelvis_zaxis")
        self._left, self._right = self.sensor("left_foot_position"), self.sensor(
            "right_foot_position")
        self._com, self._com_vel = self.sensor("torso_subtreecom"), self.sensor(
            "torso_subtreelinvel")
        self._joints = slice(self.joint_qpos("abdomen_z"), model.nq)
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
        self._posture = model.key_qpos[key, self._joints].copy()
        self._root = self.joint_qpos("root")
        self._left_vel = self.sensor("left_foot_velocity")
        self._right_vel = self.sensor("right_foot_velocity")

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        left, right = rollout.sensor(self._left), rollout.sensor(self._right)
        heading = params["Heading"]
        direction = np.array([np.cos(heading), np.sin(heading)])
        com_vel = rollout.sensor(self._com_vel)
        r = np.empty((B, T, 55))
        feet_z = 0.5 * (left[..., 2] + right[..., 2])
        r[..., 0] = rollout.sensor(self._torso)[..., 2] - feet_z - params["Torso"]
        r[..., 1:3] = balance_error(rollout.sensor(self._com), com_vel, left, right)
        r[..., 3:5] = rollout.sensor(self._torso_z)[..., :2]
        r[..., 5:7] = rollout.sensor(self._pelvis_z)[..., :2]
        r[..., 7:9] = rollout.sensor(self._torso_x)[..., :2] - direction
        r[..., 9:30] = rollout.qpos[..., self._joints] - self._posture
        r[..., 30:32] = com_vel[..., :2] - params["Speed"] * direction
        feet_vel = 0.5 * (rollout.sensor(self._left_vel) + rollout.sensor(self._right_vel))
        r[..., 32:34] = com_vel[..., :2] - feet_vel[..., :2]
        r[..., 34:55] = rollout.ctrl
        return r

    def success(self, log: ClosedLoopLog) -> Success:
        hold = log.time >= log.time[-1] - _HOLD_S
        z = log.qpos[hold, self._root + 2]
        xy = log.qpos[hold, self._root:self._root + 2]
        heading = float(log.parameters["Heading"])
        direction = np.array([np.cos(heading), np.sin(heading)])
        times = log.time[hold]
        speed = float((xy[-1] - xy[0]) @ direction / (times[-1] - times[0]))
        goal = float(log.parameters["Speed"])
        ok = z.min() > _MIN_TORSO_M and abs(speed - goal) < _SPEED_TOLERANCE
        return Success(ok, f"last {_HOLD_S:g} s: lowest torso {z.min():.2f} m (> {_MIN_TORSO_M}), "
                       f"speed along the heading {speed:.2f} m/s (goal {goal:g} +- "
                       f"{_SPEED_TOLERANCE})")
