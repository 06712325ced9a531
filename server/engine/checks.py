"""Checks of a task's own code, run before anything plans with it.

A residual of the wrong shape otherwise fails in the middle of a planner iteration, far from its
cause. :func:`check_residual` evaluates the residual once, on a small batch of copies of the
task's ``home`` state, and compares what it returns with the cost terms' dims, so that
``recede tasks --check`` reports it as one failed check and ``CreateAgent`` refuses the task
with INVALID_ARGUMENT. Messages name the task, the term and the expected and returned shapes.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from recede.protocol.home import reset_to_home
from recede.server.engine.errors import InvalidArgumentError
from recede.server.engine.parameters import CostConfig
from recede.server.engine.task import Rollout, Task, sensor_slices

# The batch the residual is evaluated on: B rollouts of T knots. Two different sizes, so a
# residual that drops or swaps the batch axes shows.
BATCH = (2, 3)


class ResidualError(InvalidArgumentError):
    """A task's residual has the wrong shape, or fails, at the task's home state."""


def home_rollout(task: Task, shape: tuple[int, int] = BATCH) -> Rollout:
    """A ``shape`` batch of rollouts whose every knot is the task's ``home`` state, forwarded.

    Without a ``home`` keyframe the model's default state is used.
    """
    model = task.model
    data = mujoco.MjData(model)
    reset_to_home(model, data)

    def tiled(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=float)
        return np.broadcast_to(a, shape + a.shape).copy()

    return Rollout(
        time=np.full(shape, data.time), qpos=tiled(data.qpos), qvel=tiled(data.qvel),
        act=tiled(data.act), ctrl=tiled(data.ctrl), sensordata=tiled(data.sensordata),
        mocap_pos=tiled(data.mocap_pos), mocap_quat=tiled(data.mocap_quat),
        userdata=tiled(data.userdata), sensor_slices=sensor_slices(model),
    )


def check_residual(task: Task, params: Mapping[str, float] | None = None) -> np.ndarray:
    """Evaluates ``task.residual`` on copies of the home state and checks its shape.

    Args:
        task: the loaded task.
        params: task parameters (default: the task's defaults and first mode).

    Returns:
        The ``(B, T, nr)`` residuals (B, T = :data:`BATCH`).

    Raises:
        ResidualError: the residual raised, or its shape is not ``(B, T, nr)`` with ``nr`` the
            sum of the terms' dims; the message names the task, the term and both shapes.
        NotImplementedError: the task has no residual yet (nothing to check), unchanged.
    """
    spec = task.spec
    if params is None:
        params = CostConfig.defaults(spec).params
    B, T = BATCH
    rollout = home_rollout(task)
    name = task.name or type(task).__name__
    terms = ", ".join(f"{t.name}[{t.dim}]" for t in spec.terms)
    try:
        r = task.residual(rollout, params)
    except NotImplementedError:
        raise
    except Exception as e:  # the task's own code: report it, naming the task
        raise ResidualError(f"task '{name}': residual() failed at the home state: "
                            f"{type(e).__name__}: {e}") from e
    expected = (B, T, spec.nresidual)
    shape = getattr(r, "shape", None)
    if shape is not None:
        shape = tuple(int(n) for n in shape)
    if shape == expected:
        return r
    if shape is None:
        raise ResidualError(
            f"task '{name}': residual() returned a {type(r).__name__}, expected an array of "
            f"shape (B, T, nr) = {expected} (terms {terms})")
    if len(shape) != 3 or shape[:2] != (B, T):
        raise ResidualError(
            f"task '{name}': residual() returned shape {shape} for B={B} rollouts of T={T} "
            f"knots, expected (B, T, nr) = {expected} (terms {terms})")
    got = shape[2]
    short = next((t for t in spec.terms if t.adr + t.dim > got), None)
    if short is not None:
        have = max(0, got - short.adr)
        raise ResidualError(
            f"task '{name}': term '{short.name}' expects shape ({short.dim},) at residual "
            f"columns {short.adr}:{short.adr + short.dim}, got ({have},): residual() returned "
            f"shape {shape}, expected {expected} (terms {terms})")
    last = f", after the last term '{spec.terms[-1].name}'" if spec.terms else ""
    raise ResidualError(
        f"task '{name}': residual() returned {got - spec.nresidual} more column(s) than the "
        f"terms declare{last}: shape {shape}, expected {expected} (terms {terms})")
