"""The state's tangent space.

``x = (dq, qvel, act)`` with ``dq`` of size ``nv``, as MuJoCo's ``mjd_transitionFD`` uses it. Free
and ball joints carry quaternions in ``qpos``, so a position perturbation is an integration
(``mj_integratePos``), vectorised here for batches of single-dof perturbations.

The difference of two positions (``mj_differentiatePos``) is the shared
:class:`~recede.protocol.policy.JointLayout`'s, so the feedback policies that clients evaluate
take it with the very code the planners use.
"""

from __future__ import annotations

import mujoco
import numpy as np

from recede.protocol.policy import JointLayout
from recede.protocol.quat import mul as _quat_mul

_FREE, _BALL = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)


class DofPerturbation(JointLayout):
    """Positions on the configuration manifold: single-dof integration and differences.

    ``apply`` perturbs ``qpos`` along one dof at a time, as ``mj_integratePos`` with a unit
    velocity; ``difference`` (the :class:`JointLayout`'s) is ``mj_differentiatePos`` for
    batches. It is the model's joint layout, so a feedback policy takes it as its layout.

    Args:
        model: the model (its joints are read once).
    """

    def __init__(self, model: mujoco.MjModel):
        # For each dof: the qpos index it shifts (linear dofs) or the quaternion's first index and
        # the rotation axis (rotational dofs of ball and free joints; -1 otherwise).
        self.linear = np.full(model.nv, -1)
        self.quat = np.full(model.nv, -1)
        self.axis = np.full(model.nv, -1)
        for j in range(model.njnt):
            kind, qadr, vadr = model.jnt_type[j], model.jnt_qposadr[j], model.jnt_dofadr[j]
            if kind == _FREE:
                self.linear[vadr:vadr + 3] = qadr + np.arange(3)
                self.quat[vadr + 3:vadr + 6] = qadr + 3
                self.axis[vadr + 3:vadr + 6] = np.arange(3)
            elif kind == _BALL:
                self.quat[vadr:vadr + 3] = qadr
                self.axis[vadr:vadr + 3] = np.arange(3)
            else:
                self.linear[vadr] = qadr
        # The quaternions (ball and free joints) by first qpos index, with their first dofs.
        quaternions = np.unique(self.quat[self.quat >= 0])
        super().__init__(model.nq, model.nv, quaternions,
                         [np.flatnonzero(self.quat == a)[0] for a in quaternions])

    def apply(self, qpos: np.ndarray, step: float) -> np.ndarray:
        """Every single-dof perturbation of ``qpos`` by ``step``.

        Args:
            qpos: ``(..., nq)`` positions.
            step: the perturbation (rad or m, along each dof).

        Returns:
            ``(nv, ..., nq)``: entry ``k`` is ``qpos`` integrated by ``step`` along dof ``k``.
        """
        out = np.repeat(qpos[None], self.nv, axis=0)
        for k in range(self.nv):
            if self.linear[k] >= 0:
                out[k, ..., self.linear[k]] += step
            else:
                a = self.quat[k]
                rot = np.zeros(4)
                rot[0], rot[1 + self.axis[k]] = np.cos(0.5 * step), np.sin(0.5 * step)
                q = _quat_mul(out[k, ..., a:a + 4], rot)
                out[k, ..., a:a + 4] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return out
