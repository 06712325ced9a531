"""The agent's state record, shared by the engine and clients (the specification's "State").

The simulation state is ``qpos``, ``qvel`` and ``act`` (``qacc`` follows from them by
``mj_forward``); the initialization state is ``mocap_pos``, ``mocap_quat``, ``userdata`` and
``time``. :class:`State` holds both as read-only arrays. It needs numpy only: clients build it from
messages, the engine from ``MjData``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import mujoco


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class State:
    """A snapshot of an agent's state. Arrays are read-only copies.

    Attributes:
        time: simulation time (s).
        qpos: ``(nq,)`` generalized positions.
        qvel: ``(nv,)`` generalized velocities.
        act: ``(na,)`` actuator activations.
        mocap_pos: ``(nmocap, 3)`` mocap body positions (m).
        mocap_quat: ``(nmocap, 4)`` mocap body orientations (w, x, y, z).
        userdata: ``(nuserdata,)`` user data.
    """

    time: float
    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    userdata: np.ndarray

    @classmethod
    def from_data(cls, data: mujoco.MjData) -> State:
        """Copies the state out of an ``MjData``."""
        return cls(
            time=float(data.time),
            qpos=_frozen(data.qpos),
            qvel=_frozen(data.qvel),
            act=_frozen(data.act),
            mocap_pos=_frozen(data.mocap_pos),
            mocap_quat=_frozen(data.mocap_quat),
            userdata=_frozen(data.userdata),
        )

    def to_data(self, data: mujoco.MjData) -> None:
        """Writes this state into an ``MjData`` (derived quantities need ``mj_forward``)."""
        data.time = self.time
        data.qpos[:] = self.qpos
        data.qvel[:] = self.qvel
        data.act[:] = self.act
        data.mocap_pos[:] = self.mocap_pos
        data.mocap_quat[:] = self.mocap_quat
        data.userdata[:] = self.userdata
