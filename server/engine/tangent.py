"""The state's tangent space.

``x = (dq, qvel, act)`` with ``dq`` of size ``nv``, as MuJoCo's ``mjd_transitionFD`` uses it. Free
and ball joints carry quaternions in ``qpos``, so a position perturbation is an integration
(``mj_integratePos``), vectorised here for batches of single-dof perturbations.
"""

from __future__ import annotations

import mujoco
import numpy as np

from recede.server.engine.quat import log as _quat_log
from recede.server.engine.quat import mul as _quat_mul

_FREE, _BALL = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)


class DofPerturbation:
    """Positions on the configuration manifold: single-dof integration and differences.

    ``apply`` perturbs ``qpos`` along one dof at a time, as ``mj_integratePos`` with a unit
    velocity; ``difference`` is ``mj_differentiatePos`` for batches.

    Args:
        model: the model (its joints are read once).
    """

    def __init__(self, model: mujoco.MjModel):
        self.nq, self.nv = model.nq, model.nv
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
        #: First qpos index of every quaternion (ball and free joints).
        self.quaternions = np.unique(self.quat[self.quat >= 0])
        self._linear_dofs = np.flatnonzero(self.linear >= 0)
        self._quat_dofs = [np.flatnonzero(self.quat == a) for a in self.quaternions]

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

    def difference(self, qpos_ref: np.ndarray, qpos: np.ndarray) -> np.ndarray:
        """``qpos - qpos_ref`` in the tangent space, as ``mj_differentiatePos`` with dt = 1.

        Args:
            qpos_ref: ``(..., nq)`` reference positions.
            qpos: ``(..., nq)`` positions (broadcast against ``qpos_ref``).

        Returns:
            ``(..., nv)`` differences; rotations as local-frame rotation vectors.
        """
        if not len(self.quaternions):  # hinges and slides only: a plain difference
            return qpos - qpos_ref
        shape = np.broadcast_shapes(qpos_ref.shape, qpos.shape)[:-1]
        out = np.empty(shape + (self.nv,))
        lin = self._linear_dofs
        out[..., lin] = (qpos - qpos_ref)[..., self.linear[lin]]
        for a, dofs in zip(self.quaternions, self._quat_dofs):
            ref = qpos_ref[..., a:a + 4] * np.array([1.0, -1.0, -1.0, -1.0])  # conjugate
            out[..., dofs] = _quat_log(_quat_mul(ref, qpos[..., a:a + 4]))
        return out
