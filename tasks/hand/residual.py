"""Hand: in-hand manipulation; a four-finger hand turns a cube to a goal orientation (mocap).

Terms (after MJPC's Allegro task): Cube Position (cube minus the point above the palm's
centre), Cube Orientation (rotation vector from the goal orientation to the cube's), Cube
Velocity, Actuation (joint-angle targets minus joint angles: the position actuators' effort),
Grasp (joint angles from the home grasp), Joint Vel. The transition draws a new goal, a quarter
turn about a random axis from the last goal, once the cube is within ``goal_tolerance`` of it
(userdata[0] counts goals reached), and puts the cube back in the palm when it falls below
``drop_height`` (userdata[1] counts drops). Success: at least 3 goals reached.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task, quat

_GOALS_FOR_SUCCESS = 3
_AXES = np.eye(3)


class Hand(Task):
    """A four-finger hand turning a cube."""

    name = "hand"
    demo_duration = 10.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._cube, self._cube_quat = self.sensor("cube_position"), self.sensor("cube_orientation")
        self._cube_vel, self._palm = self.sensor("cube_velocity"), self.sensor("palm_position")
        self._goal = self.mocap("goal")
        self._fingers = slice(0, self.joint_qpos("cube"))
        self._cube_qpos, self._cube_qvel = self.joint_qpos("cube"), self.joint_qvel("cube")
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
        self._home = model.key_qpos[key].copy()
        self._grasp = self._home[self._fingers].copy()
        self.tolerance = float(spec.numerics.get("goal_tolerance", (0.3,))[0])
        self.drop_height = float(spec.numerics.get("drop_height", (0.15,))[0])

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        fingers = rollout.qpos[..., self._fingers]
        r = np.empty((B, T, 45))
        r[..., 0:3] = rollout.sensor(self._cube) - rollout.sensor(self._palm)
        r[..., 3:6] = quat.sub(rollout.sensor(self._cube_quat),
                               rollout.mocap_quat[..., self._goal, :])
        r[..., 6:9] = rollout.sensor(self._cube_vel)
        r[..., 9:21] = rollout.ctrl - fingers
        r[..., 21:33] = fingers - self._grasp
        r[..., 33:45] = rollout.qvel[..., self._fingers]
        return r

    def transition(self, model, data, params, rng) -> int:
        cube = data.qpos[self._cube_qpos:self._cube_qpos + 7]
        if cube[2] < self.drop_height:  # dropped: back into the palm, at rest
            data.qpos[self._cube_qpos:self._cube_qpos + 7] = self._home[
                self._cube_qpos:self._cube_qpos + 7]
            data.qvel[self._cube_qvel:self._cube_qvel + 6] = 0.0
            data.userdata[1] += 1
            mujoco.mj_forward(model, data)
        elif quat.angle(cube[3:], data.mocap_quat[self._goal]) < self.tolerance:
            turn = quat.from_axis_angle(_AXES[rng.integers(3)], rng.choice([-1, 1]) * np.pi / 2)
            goal = quat.mul(data.mocap_quat[self._goal], turn)
            data.mocap_quat[self._goal] = goal / np.linalg.norm(goal)
            data.userdata[0] += 1
        return params.mode_index

    def success(self, log: ClosedLoopLog) -> Success:
        reached, drops = int(log.userdata[-1, 0]), int(log.userdata[-1, 1])
        ok = reached >= _GOALS_FOR_SUCCESS
        return Success(ok, f"reached {reached} goal orientation(s) (success: at least "
                       f"{_GOALS_FOR_SUCCESS}); {drops} drop(s) recovered")
