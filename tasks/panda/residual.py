"""Panda: a 7-DoF arm with a parallel gripper picks up a box and brings it to a goal pose.

Terms (after MJPC's PickAndPlace): Reach (grasp point between the fingers minus the box),
Bring (box minus goal position), Orientation (rotation vector from the goal orientation to the
box's), Grasp (finger opening minus the opening wanted at this distance: open far from the box,
closing between 3 and 1 cm, so that it grips the box near its centre: closed from 3 cm on, the
box hung off-centre in the grip and swung), Point Down (the gripper's axis minus straight down),
Posture (arm joint angles from home), Joint Vel. (the arm's joint velocities). Success: at the
end the box is within 3 cm of the goal position and 30 degrees of its orientation, off the table.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task, quat

_POSITION_TOLERANCE_M = 0.03
_ANGLE_TOLERANCE_RAD = np.deg2rad(30.0)
_OPEN_M = 0.04  # finger travel, fully open
_CLOSE_FROM_M, _CLOSED_AT_M = 0.03, 0.01  # reach distances where the fingers start/finish closing


class Panda(Task):
    """A 7-DoF arm bringing a box to a goal pose."""

    name = "panda"
    demo_duration = 8.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._grasp, self._box = self.sensor("grasp_position"), self.sensor("box_position")
        self._box_quat = self.sensor("box_orientation")
        self._goal = self.mocap("goal")
        self._arm = slice(self.joint_qvel("joint1"), self.joint_qvel("joint7") + 1)
        self._box_qpos = self.joint_qpos("box")
        self._finger = self.joint_qpos("left_finger")
        self._zaxis = self.sensor("grasp_zaxis")
        self._arm_qpos = slice(self.joint_qpos("joint1"), self.joint_qpos("joint7") + 1)
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
        self._home = model.key_qpos[key, self._arm_qpos].copy()

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        box = rollout.sensor(self._box)
        r = np.empty((B, T, 27))
        reach = rollout.sensor(self._grasp) - box
        r[..., 0:3] = reach
        r[..., 3:6] = box - rollout.mocap_pos[..., self._goal, :]
        r[..., 6:9] = quat.sub(
            rollout.sensor(self._box_quat), rollout.mocap_quat[..., self._goal, :]
        )
        closing = (np.linalg.norm(reach, axis=-1) - _CLOSED_AT_M) / (_CLOSE_FROM_M - _CLOSED_AT_M)
        r[..., 9] = rollout.qpos[..., self._finger] - _OPEN_M * np.clip(closing, 0.0, 1.0)
        r[..., 10:13] = rollout.sensor(self._zaxis) - (0.0, 0.0, -1.0)
        r[..., 13:20] = rollout.qpos[..., self._arm_qpos] - self._home
        r[..., 20:27] = rollout.qvel[..., self._arm]
        return r

    def success(self, log: ClosedLoopLog) -> Success:
        box = log.qpos[-1, self._box_qpos:self._box_qpos + 7]
        goal_pos, goal_quat = log.mocap_pos[-1, self._goal], log.mocap_quat[-1, self._goal]
        distance = float(np.linalg.norm(box[:3] - goal_pos))
        angle = float(quat.angle(box[3:], goal_quat))
        ok = distance < _POSITION_TOLERANCE_M and angle < _ANGLE_TOLERANCE_RAD
        return Success(ok, f"box {100 * distance:.1f} cm from the goal (< "
                       f"{100 * _POSITION_TOLERANCE_M:g}), {np.rad2deg(angle):.0f} deg off (< 30)")
