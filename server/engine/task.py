"""The task seam: a model with cost terms plus a vectorised residual.

A task lives in one folder, ``tasks/<name>/``, holding ``task.xml`` (cost terms and settings,
including the physics from a separate model file) and ``residual.py`` (one :class:`Task`
subclass). Subclasses implement

* ``__init__(model, spec)``: call ``super().__init__`` then resolve every name the residual uses
  with :meth:`Task.sensor`, :meth:`Task.body`, :meth:`Task.mocap`, ... (a missing name fails here,
  with a message naming it);
* ``residual(rollout, params) -> (B, T, nr)``: the stacked term residuals for a whole batch of
  rollouts, as pure numpy over the arrays of :class:`Rollout` (no ``MjData``, no loop over steps);

and optionally ``transition(model, data, params, rng) -> mode`` (move goals on the real state when
they are reached) and ``success(log)`` (the task's own success criterion for ``recede demo``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

import mujoco
import numpy as np

from recede.server.engine.errors import NotFoundError
from recede.server.engine.spec import TaskSpec


class Rollout:
    """Named read-only views of a batch of rollouts at their knots.

    Knot ``t`` pairs the state ``x_t`` (``x_0`` is the start state) with the action ``u_t`` applied
    from it, and sensor values evaluated at ``(x_t, u_t)`` before the step. Shapes use ``B``
    rollouts of ``T`` knots.

    Attributes:
        time: ``(B, T)`` time of each knot (s).
        qpos: ``(B, T, nq)``.
        qvel: ``(B, T, nv)``.
        act: ``(B, T, na)``.
        ctrl: ``(B, T, nu)`` the action at each knot.
        sensordata: ``(B, T, nsensordata)`` all sensors (cost-term user sensors read 0).
        mocap_pos: ``(B, T, nmocap, 3)``.
        mocap_quat: ``(B, T, nmocap, 4)``.
        userdata: ``(B, T, nuserdata)``.

    Mocap poses and userdata are constant over a planning rollout; they may be given without the
    leading ``(B, T)`` axes and are then broadcast (as read-only views) when read.
    """

    def __init__(
        self,
        *,
        time: np.ndarray,
        qpos: np.ndarray,
        qvel: np.ndarray,
        act: np.ndarray,
        ctrl: np.ndarray,
        sensordata: np.ndarray,
        mocap_pos: np.ndarray,
        mocap_quat: np.ndarray,
        userdata: np.ndarray,
        sensor_slices: Mapping[str, slice],
    ):
        self.time, self.qpos, self.qvel, self.act = time, qpos, qvel, act
        self.ctrl, self.sensordata = ctrl, sensordata
        self._mocap_pos, self._mocap_quat, self._userdata = mocap_pos, mocap_quat, userdata
        self._sensor_slices = sensor_slices

    def _per_knot(self, a: np.ndarray, tail: int) -> np.ndarray:
        return a if a.ndim == tail + 2 else np.broadcast_to(a, self.time.shape + a.shape)

    @property
    def mocap_pos(self) -> np.ndarray:
        """``(B, T, nmocap, 3)`` mocap positions (m)."""
        return self._per_knot(self._mocap_pos, 2)

    @property
    def mocap_quat(self) -> np.ndarray:
        """``(B, T, nmocap, 4)`` mocap orientations."""
        return self._per_knot(self._mocap_quat, 2)

    @property
    def userdata(self) -> np.ndarray:
        """``(B, T, nuserdata)`` user data."""
        return self._per_knot(self._userdata, 1)

    @property
    def shape(self) -> tuple[int, int]:
        """``(B, T)``."""
        return self.time.shape

    def sensor(self, which: slice | str) -> np.ndarray:
        """``(B, T, dim)`` values of one sensor, by a slice from :meth:`Task.sensor` or by name."""
        if isinstance(which, str):
            if which not in self._sensor_slices:
                raise NotFoundError("sensor", which, self._sensor_slices)
            which = self._sensor_slices[which]
        return self.sensordata[..., which]

    def row(self, b: int) -> Rollout:
        """Rollout ``b`` as a ``(1, T)`` rollout with its own arrays (detached from buffers)."""
        pick = slice(b, b + 1)
        return Rollout(
            time=self.time[pick].copy(), qpos=self.qpos[pick].copy(), qvel=self.qvel[pick].copy(),
            act=self.act[pick].copy(), ctrl=self.ctrl[pick].copy(),
            sensordata=self.sensordata[pick].copy(), mocap_pos=self.mocap_pos[0, 0].copy(),
            mocap_quat=self.mocap_quat[0, 0].copy(), userdata=self.userdata[0, 0].copy(),
            sensor_slices=self._sensor_slices,
        )

    @classmethod
    def from_data(cls, model: mujoco.MjModel, data: mujoco.MjData) -> Rollout:
        """A ``(1, 1)`` rollout holding one forwarded ``MjData``: residuals at the current state."""

        def one(a: np.ndarray) -> np.ndarray:
            return np.array(a, dtype=float)[None, None]

        return cls(
            time=np.full((1, 1), data.time),
            qpos=one(data.qpos),
            qvel=one(data.qvel),
            act=one(data.act),
            ctrl=one(data.ctrl),
            sensordata=one(data.sensordata),
            mocap_pos=one(data.mocap_pos),
            mocap_quat=one(data.mocap_quat),
            userdata=one(data.userdata),
            sensor_slices=sensor_slices(model),
        )


def sensor_slices(model: mujoco.MjModel) -> dict[str, slice]:
    """Every named sensor's slice of ``sensordata``."""
    out = {}
    for i in range(model.nsensor):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i)
        if name:
            adr = int(model.sensor_adr[i])
            out[name] = slice(adr, adr + int(model.sensor_dim[i]))
    return out


@dataclass(frozen=True)
class ClosedLoopLog:
    """What a closed-loop run recorded, one row per control step; judged by :meth:`Task.success`.

    Attributes:
        time: ``(N,)`` (s).
        qpos: ``(N, nq)``.
        qvel: ``(N, nv)``.
        ctrl: ``(N, nu)``.
        mocap_pos: ``(N, nmocap, 3)``.
        mocap_quat: ``(N, nmocap, 4)``.
        userdata: ``(N, nuserdata)``.
        term_values: ``(N, M)`` unweighted cost-term values.
        cost: ``(N,)`` weighted stage cost (no risk transform).
        mode: ``(N,)`` mode index.
        parameters: the task parameters at the end of the run.
    """

    time: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    userdata: np.ndarray
    term_values: np.ndarray
    cost: np.ndarray
    mode: np.ndarray
    parameters: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Success:
    """A task's verdict on a closed-loop run: whether it succeeded and why, in words."""

    success: bool
    reason: str

    def __post_init__(self):
        # Criteria are usually numpy comparisons: keep the verdict a plain bool for callers
        # (JSON output, ``is True``).
        object.__setattr__(self, "success", bool(self.success))


class Task:
    """Base class of tasks. See the module docstring for what a subclass provides.

    Attributes:
        name: the task's registry name (its folder's name).
        model: the task's compiled model (the plant; planning copies it).
        spec: the parsed task specification.
    """

    name: ClassVar[str] = ""
    #: Simulated seconds ``recede demo`` runs by default.
    demo_duration: ClassVar[float] = 5.0

    def __init__(self, model: mujoco.MjModel, spec: TaskSpec):
        self.model = model
        self.spec = spec
        self._sensor_slices = sensor_slices(model)

    # -- name resolution, once, at construction -------------------------------------------------

    def _id(self, obj: mujoco.mjtObj, kind: str, name: str, count: int) -> int:
        i = mujoco.mj_name2id(self.model, obj, name)
        if i < 0:
            names = [mujoco.mj_id2name(self.model, obj, k) for k in range(count)]
            raise NotFoundError(
                f"{kind} used by task '{self.name}' residual", name, [n for n in names if n]
            )
        return i

    def sensor(self, name: str) -> slice:
        """The ``sensordata`` slice of a named sensor."""
        if name not in self._sensor_slices:
            raise NotFoundError(
                f"sensor used by task '{self.name}' residual", name, self._sensor_slices
            )
        return self._sensor_slices[name]

    def body(self, name: str) -> int:
        """A body's id."""
        return self._id(mujoco.mjtObj.mjOBJ_BODY, "body", name, self.model.nbody)

    def site(self, name: str) -> int:
        """A site's id."""
        return self._id(mujoco.mjtObj.mjOBJ_SITE, "site", name, self.model.nsite)

    def actuator(self, name: str) -> int:
        """An actuator's id (its column of ``ctrl``)."""
        return self._id(mujoco.mjtObj.mjOBJ_ACTUATOR, "actuator", name, self.model.nu)

    def mocap(self, name: str) -> int:
        """The mocap index of a mocap body (its row of ``mocap_pos``)."""
        body = self.body(name)
        index = int(self.model.body_mocapid[body])
        if index < 0:
            raise NotFoundError(
                f"mocap body used by task '{self.name}' residual",
                name,
                [
                    mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, b)
                    for b in range(self.model.nbody)
                    if self.model.body_mocapid[b] >= 0
                ],
            )
        return index

    def joint_qpos(self, name: str) -> int:
        """A joint's first index into ``qpos``."""
        j = self._id(mujoco.mjtObj.mjOBJ_JOINT, "joint", name, self.model.njnt)
        return int(self.model.jnt_qposadr[j])

    def joint_qvel(self, name: str) -> int:
        """A joint's first index into ``qvel``."""
        j = self._id(mujoco.mjtObj.mjOBJ_JOINT, "joint", name, self.model.njnt)
        return int(self.model.jnt_dofadr[j])

    # -- what subclasses implement --------------------------------------------------------------

    def residual(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        """The stacked residuals of every cost term, in term order.

        Args:
            rollout: ``B`` rollouts of ``T`` knots.
            params: the task parameters (a ``ResidualParams``; its ``mode`` is the mode name).

        Returns:
            ``(B, T, nr)`` residuals.
        """
        raise NotImplementedError(f"task '{self.name}' does not implement residual()")

    def transition(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        params: Mapping[str, float],
        rng: np.random.Generator,
    ) -> int:
        """Adapts the task to the agent's progress on the real state (called every plant step).

        It may mutate ``data.mocap_pos``, ``data.mocap_quat`` and ``data.userdata`` (goals live
        there, because they are copied into every rollout) and return a new mode. It may also
        reset the physical state (``qpos``, ``qvel``, ``act``; then call ``mj_forward``), e.g.
        to put a dropped object back: the agent's state and remote plants adopt it.

        Args:
            model: the plant model.
            data: the plant data, forwarded at the current state.
            params: the live task parameters; ``params.mode_index`` is the current mode.
            rng: the agent's task random generator.

        Returns:
            The mode index after the transition.
        """
        return params.mode_index

    def success(self, log: ClosedLoopLog) -> Success | None:
        """The task's success criterion on a closed-loop run, or None if it has none."""
        return None

    # -- what the framework calls ---------------------------------------------------------------

    def residuals(self, rollout: Rollout, params: Mapping[str, float]) -> np.ndarray:
        """:meth:`residual`, with its shape checked.

        Raises:
            ValueError: the residual has the wrong shape (naming the task and both shapes).
        """
        r = self.residual(rollout, params)
        expected = rollout.shape + (self.spec.nresidual,)
        if getattr(r, "shape", None) != expected:
            got = getattr(r, "shape", type(r).__name__)
            raise ValueError(
                f"task '{self.name}' residual returned shape {got}, expected {expected} "
                f"(B, T, nr) with nr = {self.spec.nresidual} from terms "
                + ", ".join(f"{t.name}[{t.dim}]" for t in self.spec.terms)
            )
        return r
