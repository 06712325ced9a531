"""The engine's side of the agent's state: the record and where its parts lie in MuJoCo's vector.

:class:`State` itself is shared with clients (:mod:`recede.protocol.state`).
"""

from __future__ import annotations

import mujoco

from recede.protocol.state import State

__all__ = ["FULLPHYSICS", "State", "state_offsets"]

# The full-physics state vector that mujoco.rollout starts from.
FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS


def state_offsets(model: mujoco.MjModel, spec: int) -> dict[int, slice]:
    """Where each component of a state vector lies.

    MuJoCo lays a state vector out in the order of the ``mjtState`` bits, so a component's offset
    is the size of the components with lower bits.

    Args:
        model: the model.
        spec: an ``mjtState`` bit set.

    Returns:
        For every single bit in ``spec``: its slice in the vector.
    """
    out = {}
    for bit in range(16):
        flag = 1 << bit
        if spec & flag:
            start = mujoco.mj_stateSize(model, spec & (flag - 1))
            out[flag] = slice(start, start + mujoco.mj_stateSize(model, flag))
    return out
