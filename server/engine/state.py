"""The engine's side of the agent's state.

Where its parts lie in MuJoCo's vector, and the validation of every state a caller sends.

:class:`State` itself is shared with clients (:mod:`recede.protocol.state`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import mujoco
import numpy as np

from recede.protocol.state import State
from recede.server.engine.errors import InvalidArgumentError, NotFoundError, OutOfRangeError
from recede.server.engine.limits import MAX_TIME

__all__ = [
    "FULLPHYSICS", "State", "check_mocap_poses", "check_state_fields", "checked_array",
    "state_offsets",
]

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


def checked_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """Validates a state field: exactly ``prod(shape)`` finite numbers (flat or shaped)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidArgumentError(
            f"{name}: expected numbers, got {type(value).__name__}") from None
    size = int(np.prod(shape))
    if a.size != size or (a.ndim > 1 and a.shape != shape):
        raise InvalidArgumentError(
            f"{name}: expected {size} values (shape {shape}), got shape {a.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(a.ravel()))
    if bad.size:
        raise InvalidArgumentError(
            f"{name}: values must be finite, got {a.ravel()[bad[0]]} at index {bad[0]}"
        )
    return a.reshape(shape)


def check_state_fields(
    model: mujoco.MjModel,
    time: object = None,
    qpos: object = None,
    qvel: object = None,
    act: object = None,
    mocap_pos: object = None,
    mocap_quat: object = None,
    userdata: object = None,
) -> dict:
    """Validates state fields for ``model``; returns those given, shaped.

    Mocap quaternions are normalised.

    Raises:
        InvalidArgumentError: naming the field, the expected and the received size, or a
            non-finite value.
    """
    m = model
    checked: dict = {}
    for name, value, shape in (
        ("qpos", qpos, (m.nq,)),
        ("qvel", qvel, (m.nv,)),
        ("act", act, (m.na,)),
        ("mocap_pos", mocap_pos, (m.nmocap, 3)),
        ("mocap_quat", mocap_quat, (m.nmocap, 4)),
        ("userdata", userdata, (m.nuserdata,)),
    ):
        if value is not None:
            checked[name] = checked_array(name, value, shape)
    if "mocap_quat" in checked:
        q = checked["mocap_quat"]
        norms = np.linalg.norm(q, axis=1)
        if np.any(norms == 0.0):
            raise InvalidArgumentError("mocap_quat: quaternions must be non-zero")
        checked["mocap_quat"] = q / norms[:, None]
    if time is not None:
        time = float(time)
        if not math.isfinite(time):
            raise InvalidArgumentError(f"time: must be finite, got {time}")
        if abs(time) > MAX_TIME:
            raise OutOfRangeError(f"time: must lie within +-{MAX_TIME:g} s, got {time:g}")
        checked["time"] = time
    return checked


def check_mocap_poses(
    model: mujoco.MjModel, mocap: Mapping[str, tuple[object, object]] | None,
) -> list[tuple[int, np.ndarray | None, np.ndarray | None]]:
    """Validates mocap poses by body name.

    Args:
        model: the model.
        mocap: body name to ``(pos or None, quat or None)``; an empty array means unset.

    Returns:
        ``(mocap index, (3,) position or None, (4,) unit quaternion or None)`` per body.

    Raises:
        NotFoundError: an unknown mocap body (listing them).
        InvalidArgumentError: a wrong size, a non-finite value or a zero quaternion.
    """
    poses = []
    mocap_ids = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b): int(i)
        for b, i in enumerate(model.body_mocapid) if i >= 0
    }
    for body, (pos, quat) in (mocap or {}).items():
        if body not in mocap_ids:
            raise NotFoundError("mocap body", body, mocap_ids)
        index = mocap_ids[body]
        pos = None if pos is None or not len(pos) else checked_array(
            f"mocap['{body}'].pos", pos, (3,))
        quat = None if quat is None or not len(quat) else checked_array(
            f"mocap['{body}'].quat", quat, (4,))
        if quat is not None:
            if not np.linalg.norm(quat) > 0:
                raise InvalidArgumentError(f"mocap['{body}'].quat: must be non-zero")
            quat = quat / np.linalg.norm(quat)
        poses.append((index, pos, quat))
    return poses
