"""Humanoid stand: keep a 21-joint humanoid standing, head high, balanced over its feet.

Terms (after MJPC's Humanoid Stand): Height (head height above the mean foot height, minus
``Height Goal``), Balance (horizontal distance of the capture point, the centre of mass moved
0.2 s along its velocity, from the point between the feet), CoM Vel. (horizontal centre-of-mass
velocity), Joint Vel. (the 21 joint velocities), Control. Success: the head never drops below
1.2 m, and ends within 0.15 m of the goal height above the feet.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task

# Capture-point look-ahead (s), as MJPC.
CAPTURE_TIME = 0.2
_MIN_HEAD_M = 1.2
_HEIGHT_TOLERANCE = 0.15


def balance_error(com: np.ndarray, com_vel: np.ndarray, left: np.ndarray,
                  right: np.ndarray) -> np.ndarray:
    """``(..., 2)`` capture point minus the point between the feet, horizontally."""
    return (com[..., :2] + CAPTURE_TIME * com_vel[..., :2]) - 0.5 * (left[..., :2] + right[..., :2])


def site_heights(model: mujoco.MjModel, qpos: np.ndarray, sites: list[int]) -> np.ndarray:
    """``(N, len(sites))`` the sites' heights at each logged configuration (forward kinematics)."""
    data = mujoco.MjData(model)
    out = np.empty((len(qpos), len(sites)))
    for k, q in enumerate(qpos):  # judging a finished run, not planning: a loop is fine
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        out[k] = data.site_xpos[sites, 2]
    return out


class HumanoidStand(Task):
    """A humanoid that holds standing."""

    name = "humanoid_stand"
    demo_duration = 5.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._head = self.sensor("head_position")
        self._left, self._right = self.sensor("left_foot_position"), self.sensor(
            "right_foot_position")
        self._com, self._com_vel = self.sensor("torso_subtreecom"), self.sensor(
            "torso_subtreelinvel")
        self._joints = slice(self.joint_qvel("abdomen_z"), model.nv)  # the 21 hinges
        self._head_site = self.site("head")
        self._foot_sites = [self.site("left_foot"), self.site("right_foot")]

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        left, right = rollout.sensor(self._left), rollout.sensor(self._right)
        feet_z = 0.5 * (left[..., 2] + right[..., 2])
        com_vel = rollout.sensor(self._com_vel)
        r = np.empty((B, T, 46))
        r[..., 0] = rollout.sensor(self._head)[..., 2] - feet_z - params["Height Goal"]
        r[..., 1] = np.linalg.norm(
            balance_error(rollout.sensor(self._com), com_vel, left, right), axis=-1)
        r[..., 2:4] = com_vel[..., :2]
        r[..., 4:25] = rollout.qvel[..., self._joints]
        r[..., 25:46] = rollout.ctrl
        return r

    def success(self, log: ClosedLoopLog) -> Success:
        heights = site_heights(self.model, log.qpos, [self._head_site, *self._foot_sites])
        head = heights[:, 0]
        above = head[-1] - heights[-1, 1:].mean()  # the Height term's quantity, at the end
        goal = float(log.parameters["Height Goal"])
        ok = head.min() > _MIN_HEAD_M and abs(above - goal) < _HEIGHT_TOLERANCE
        return Success(ok, f"lowest head {head.min():.2f} m (> {_MIN_HEAD_M}); final head "
                       f"{above:.2f} m above the feet (goal {goal:g} +- {_HEIGHT_TOLERANCE})")
