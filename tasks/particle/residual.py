"""Particle: reach the goal, then the transition moves it somewhere new.

Terms: Position (particle - goal, xy), Velocity (qvel), Control (ctrl). Success: the particle
reaches at least one goal (within the goal tolerance, slower than the goal speed).
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task

# Goals are drawn inside this square (m), away from the walls at +-0.29.
_GOAL_RANGE = 0.25


class Particle(Task):
    """A point mass moving to a mocap goal."""

    name = "particle"
    demo_duration = 4.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._position = self.sensor("position")
        self._goal = self.mocap("goal")
        self._x, self._y = self.joint_qvel("root_x"), self.joint_qvel("root_y")

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        r = np.empty((B, T, 6))
        r[..., 0:2] = (
            rollout.sensor(self._position)[..., :2] - rollout.mocap_pos[..., self._goal, :2]
        )
        r[..., 2] = rollout.qvel[..., self._x]
        r[..., 3] = rollout.qvel[..., self._y]
        r[..., 4:6] = rollout.ctrl
        return r

    def _reached(
        self, position: np.ndarray, velocity: np.ndarray, goal: np.ndarray, params
    ) -> bool:
        return bool(
            np.linalg.norm(position - goal) < params["Goal tolerance"]
            and np.linalg.norm(velocity) < params["Goal speed"]
        )

    def transition(self, model, data, params, rng):
        position = data.sensordata[self._position][:2]
        goal = data.mocap_pos[self._goal, :2]
        if self._reached(position, data.qvel[[self._x, self._y]], goal, params):
            data.mocap_pos[self._goal, :2] = rng.uniform(-_GOAL_RANGE, _GOAL_RANGE, size=2)
        return params.mode_index

    def success(self, log: ClosedLoopLog) -> Success:
        moved = np.any(np.abs(np.diff(log.mocap_pos[:, self._goal, :2], axis=0)) > 0, axis=1)
        goals = int(moved.sum())
        return Success(goals >= 1, f"reached {goals} goal(s) (success: at least 1)")
