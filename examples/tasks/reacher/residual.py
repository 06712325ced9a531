"""Reacher: a two-link arm touches targets that move on once reached (an example user task).

Terms: Distance (fingertip minus target, in the plane), Velocity (joint velocities), Control.
The transition moves the target to a random reachable point once the fingertip is within
``Reach radius``; userdata[0] counts targets reached. Success: at least 2.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.server import ClosedLoopLog, Rollout, Success, Task


class Reacher(Task):
    """A planar arm reaching for targets."""

    name = "reacher"            # must be the folder's name
    demo_duration = 5.0         # seconds `recede demo reacher` runs

    def __init__(self, model: mujoco.MjModel, spec):
        super().__init__(model, spec)
        # Names resolve once, here; a missing one fails now, naming it.
        self._tip = self.sensor("fingertip_position")
        self._target = self.mocap("target")

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        """``(B, T, 6)``: every term's residual for B rollouts of T knots, in term order."""
        B, T = rollout.shape
        r = np.empty((B, T, 6))
        r[..., 0:2] = (rollout.sensor(self._tip)[..., :2]
                       - rollout.mocap_pos[..., self._target, :2])
        r[..., 2:4] = rollout.qvel
        r[..., 4:6] = rollout.ctrl
        return r

    def transition(self, model, data, params, rng) -> int:
        tip = data.site_xpos[model.site("fingertip").id]
        target = data.mocap_pos[self._target]
        if np.linalg.norm(tip[:2] - target[:2]) < params["Reach radius"]:
            radius, angle = rng.uniform(0.15, 0.35), rng.uniform(-np.pi, np.pi)
            target[:2] = radius * np.cos(angle), radius * np.sin(angle)
            data.userdata[0] += 1
        return params.mode_index

    def success(self, log: ClosedLoopLog) -> Success:
        reached = int(log.userdata[-1, 0])
        return Success(reached >= 2, f"reached {reached} target(s) (success: at least 2)")
