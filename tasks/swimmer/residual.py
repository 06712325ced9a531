"""Swimmer: swim the nose to the target; the transition moves the target once it is reached.

Terms: Control (ctrl), Distance (nose - target, xy). Success: the nose reaches at least one
target (within the target radius).
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task

# New targets are drawn in this square around the origin (m), as MJPC's swimmer.
_TARGET_RANGE = 0.8


class Swimmer(Task):
    """A planar multi-link swimmer reaching for a mocap target."""

    name = "swimmer"
    demo_duration = 6.0

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        self._nose = self.sensor("nose")
        self._target_sensor = self.sensor("target")
        self._target = self.mocap("target")

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        B, T = rollout.shape
        r = np.empty((B, T, 7))
        r[..., 0:5] = rollout.ctrl
        r[..., 5:7] = (rollout.sensor(self._nose)[..., :2]
                       - rollout.sensor(self._target_sensor)[..., :2])
        return r

    def transition(self, model, data, params, rng):
        nose = data.sensordata[self._nose][:2]
        target = data.mocap_pos[self._target, :2]
        if np.linalg.norm(nose - target) < params["Target radius"]:
            data.mocap_pos[self._target, :2] = rng.uniform(-_TARGET_RANGE, _TARGET_RANGE, 2)
        return params.mode_index

    def success(self, log: ClosedLoopLog) -> Success:
        moved = np.any(np.abs(np.diff(log.mocap_pos[:, self._target, :2], axis=0)) > 0, axis=1)
        reached = int(moved.sum())
        return Success(reached >= 1, f"reached {reached} target(s) (success: at least 1)")
