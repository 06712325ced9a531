"""Quadrotor: fly a 0.9 kg X-frame quadrotor through a loop of goal poses.

Terms: Position (body - goal position), Linear Velocity, Angular Velocity (body frame gyro),
Orientation (rotation vector from the goal orientation to the body's), Control (thrust minus the
hover thrust ``m g / 4``). Modes: Loop (the transition moves the goal to the next waypoint once
the body is within ``goal_tolerance`` of it; userdata[0] holds the waypoint index, userdata[1]
counts goals reached) and Hover (the goal stays). Success: at least 3 goals reached, never
touching the floor after the first second.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task, quat

_GOALS_FOR_SUCCESS = 3
_MIN_HEIGHT_M = 0.1  # below this the quadrotor is on the floor


class Quadrotor(Task):
    """A quadrotor flying to a sequence of goals."""

    name = "quadrotor"
    demo_duration = 10.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._pos, self._quat = self.sensor("position"), self.sensor("orientation")
        self._vel, self._gyro = self.sensor("linear_velocity"), self.sensor("gyro")
        self._goal = self.mocap("goal")
        self._z = self.joint_qpos("root") + 2
        body = self.body("quadrotor")
        mass = float(model.body_subtreemass[body])
        self._hover = mass * float(np.linalg.norm(model.opt.gravity)) / model.nu
        waypoints = np.asarray(spec.numerics.get("waypoints", ()), dtype=float)
        if waypoints.size == 0 or waypoints.size % 3:
            raise ValueError("quadrotor: numeric 'waypoints' needs x y z triples")
        self.waypoints = waypoints.reshape(-1, 3)
        self.tolerance = float(spec.numerics.get("goal_tolerance", (0.2,))[0])

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        r = np.empty((B, T, 16))
        r[..., 0:3] = rollout.sensor(self._pos) - rollout.mocap_pos[..., self._goal, :]
        r[..., 3:6] = rollout.sensor(self._vel)
        r[..., 6:9] = rollout.sensor(self._gyro)
        r[..., 9:12] = quat.sub(rollout.sensor(self._quat), rollout.mocap_quat[..., self._goal, :])
        r[..., 12:16] = rollout.ctrl - self._hover
        return r

    def transition(self, model, data, params, rng) -> int:
        if params.mode != "Loop":
            return params.mode_index
        position = data.xpos[self.body("quadrotor")]
        if np.linalg.norm(position - data.mocap_pos[self._goal]) <= self.tolerance:
            index = (int(data.userdata[0]) + 1) % len(self.waypoints)
            data.userdata[0] = index
            data.userdata[1] += 1
            data.mocap_pos[self._goal] = self.waypoints[index]
        return params.mode_index

    def success(self, log: ClosedLoopLog) -> Success:
        reached = int(log.userdata[-1, 1])
        flying = log.time >= 1.0
        lowest = float(log.qpos[flying, self._z].min()) if flying.any() else np.inf
        ok = reached >= _GOALS_FOR_SUCCESS and lowest > _MIN_HEIGHT_M
        return Success(ok, f"reached {reached} goal(s) (success: at least {_GOALS_FOR_SUCCESS}); "
                       f"lowest height after 1 s {lowest:.2f} m (> {_MIN_HEIGHT_M})")
