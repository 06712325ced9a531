"""The ``home`` keyframe: where every agent and plant starts, and what a reset returns to.

A task without one starts from the model's default state (``qpos0``, zero velocities).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import mujoco

#: The keyframe's name.
HOME_KEYFRAME = "home"


def home_key(model: mujoco.MjModel) -> int:
    """The id of the model's ``home`` keyframe, or -1 without one."""
    import mujoco  # only callers that hold a model need MuJoCo

    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEYFRAME)


def reset_to_home(model: mujoco.MjModel, data: mujoco.MjData) -> bool:
    """Resets ``data`` to the ``home`` keyframe (or the default state) and runs ``mj_forward``.

    Returns:
        Whether the model has a ``home`` keyframe (then ``data.ctrl`` holds its controls).
    """
    import mujoco

    key = home_key(model)
    if key >= 0:
        mujoco.mj_resetDataKeyframe(model, data, key)
    else:
        mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    return key >= 0
