"""What the quadruped tasks share: names, feet, posture and the waypoint transition."""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task

LEGS = ("front_left", "front_right", "rear_left", "rear_right")
_GOALS_FOR_SUCCESS = 2
_MIN_TRUNK_M = 0.12


class Quadruped(Task):
    """Shared by the quadruped tasks: names, feet, posture and the waypoint transition."""

    #: Task numeric holding the waypoints, and their dimension (2: x y, 3: x y z).
    waypoint_numeric, waypoint_dim = "loop", 2

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._trunk = self.sensor("trunk_position")
        self._zaxis, self._xaxis = self.sensor("trunk_zaxis"), self.sensor("trunk_xaxis")
        self._feet = [self.sensor(f"{leg}_foot_position") for leg in LEGS]
        self._goal = self.mocap("goal")
        self._legs = slice(self.joint_qpos(f"{LEGS[0]}_abduction"), model.nq)
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
        self._posture = model.key_qpos[key, self._legs].copy()
        self._z = self.joint_qpos("root") + 2
        self._trunk_body = self.body("trunk")
        points = np.asarray(spec.numerics.get(self.waypoint_numeric, ()), dtype=float)
        if points.size == 0 or points.size % self.waypoint_dim:
            raise ValueError(f"{self.name}: numeric '{self.waypoint_numeric}' needs "
                             f"{self.waypoint_dim}-number waypoints")
        self.waypoints = points.reshape(-1, self.waypoint_dim)
        self.goal_height = float(spec.numerics.get("goal_height", (0.27,))[0])
        self.tolerance = float(spec.numerics.get("goal_tolerance", (0.25,))[0])

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        trunk = rollout.sensor(self._trunk)
        to_goal = rollout.mocap_pos[..., self._goal, :2] - trunk[..., :2]
        direction = to_goal / np.maximum(np.linalg.norm(to_goal, axis=-1, keepdims=True), 1e-6)
        legs = rollout.qpos[..., self._legs]
        r = np.empty((B, T, 31))
        r[..., 0:2] = rollout.sensor(self._zaxis)[..., :2]
        r[..., 2] = trunk[..., 2] - self.feet_height(rollout) - params["Height Goal"]
        r[..., 3:5] = -to_goal
        r[..., 5:7] = rollout.sensor(self._xaxis)[..., :2] - direction
        r[..., 7:19] = legs - self._posture
        r[..., 19:31] = rollout.ctrl - legs
        return r

    def feet_height(self, rollout: Rollout) -> np.ndarray:
        """``(B, T)`` mean foot height."""
        return sum(rollout.sensor(f)[..., 2] for f in self._feet) / len(self._feet)

    def goal_point(self, index: int) -> np.ndarray:
        point = self.waypoints[index]
        return point if point.size == 3 else np.append(point, self.goal_height)

    def reached(self, data: mujoco.MjData) -> bool:
        """Whether the trunk is close enough to the goal to move it on."""
        d = data.xpos[self._trunk_body][:2] - data.mocap_pos[self._goal][:2]
        return bool(np.linalg.norm(d) <= self.tolerance)

    def transition(self, model, data, params, rng) -> int:
        if params.mode_index == 0 and self.reached(data):  # mode 0 walks the waypoints
            index = (int(data.userdata[0]) + 1) % len(self.waypoints)
            data.userdata[0] = index
            data.userdata[1] += 1
            data.mocap_pos[self._goal] = self.goal_point(index)
        return params.mode_index

    def success(self, log: ClosedLoopLog) -> Success:
        reached = int(log.userdata[-1, 1])
        lowest = float(log.qpos[:, self._z].min())
        ok = reached >= _GOALS_FOR_SUCCESS and lowest > _MIN_TRUNK_M
        return Success(ok, f"reached {reached} goal(s) (success: at least {_GOALS_FOR_SUCCESS}); "
                       f"lowest trunk {lowest:.2f} m (> {_MIN_TRUNK_M})")
