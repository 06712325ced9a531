"""Conversions between engine objects and ``recede.v1`` messages (one place, both directions).

numpy arrays travel as float64 ``repeated double`` (vectors) or :class:`Tensor` (with a shape).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from recede.server.errors import InvalidArgumentError
from recede.server.planners import IterationStats, Trajectory
from recede.server.spec import SelectionParameter
from recede.server.state import State
from recede.v1 import agent_pb2 as pb
from recede.v1 import stream_pb2 as spb


def tensor(a: np.ndarray) -> pb.Tensor:
    """A Tensor message of an array."""
    a = np.asarray(a, dtype=float)
    return pb.Tensor(data=a.ravel().tolist(), shape=list(a.shape))


def array(t: pb.Tensor) -> np.ndarray:
    """The array of a Tensor message."""
    data = np.asarray(t.data, dtype=float)
    return data.reshape(tuple(t.shape)) if len(t.shape) else data


def state_message(state: State) -> pb.State:
    """A State message of an engine state."""
    return pb.State(
        time=state.time, qpos=state.qpos.tolist(), qvel=state.qvel.tolist(),
        act=state.act.tolist(), mocap_pos=state.mocap_pos.ravel().tolist(),
        mocap_quat=state.mocap_quat.ravel().tolist(), userdata=state.userdata.tolist(),
    )


def state_fields(message: pb.State) -> dict:
    """``Agent.set_state`` keyword arguments of a State message (unset fields are omitted)."""
    out: dict = {}
    if message.HasField("time"):
        out["time"] = message.time
    for name in ("qpos", "qvel", "act", "mocap_pos", "mocap_quat", "userdata"):
        values = getattr(message, name)
        if len(values):
            out[name] = np.asarray(values, dtype=float)
    return out


def settings_dict(settings: Mapping[str, pb.Values]) -> dict[str, list[float]]:
    """Settings overrides of a ``map<string, Values>``."""
    out = {}
    for name, values in settings.items():
        if not len(values.values):
            raise InvalidArgumentError(f"settings['{name}']: expected at least one value")
        out[name] = list(values.values)
    return out


def settings_message(settings: Mapping[str, tuple[float, ...]]) -> dict[str, pb.Values]:
    """A ``map<string, Values>`` of settings."""
    return {name: pb.Values(values=list(v)) for name, v in settings.items()}


def parameter_value(name: str, value: pb.TaskParameterValue) -> float | str:
    """The Python value of a TaskParameterValue."""
    which = value.WhichOneof("value")
    if which is None:
        raise InvalidArgumentError(f"parameters['{name}']: missing value (numeric or selection)")
    return value.numeric if which == "numeric" else value.selection


def parameter_message(value: float | str) -> pb.TaskParameterValue:
    """A TaskParameterValue of a Python value."""
    if isinstance(value, str):
        return pb.TaskParameterValue(selection=value)
    return pb.TaskParameterValue(numeric=float(value))


def stats_message(stats: IterationStats | None, rate: float = 0.0) -> pb.PlannerStats:
    """A PlannerStats message (all zeros before the first iteration)."""
    if stats is None:
        return pb.PlannerStats(iterations_per_second=rate)
    finite = math.isfinite
    return pb.PlannerStats(
        iterations=stats.iteration,
        best_return=stats.best_return if finite(stats.best_return) else math.inf,
        nominal_return=stats.nominal_return if finite(stats.nominal_return) else math.inf,
        improvement=stats.improvement,
        failed=stats.failed,
        iteration_seconds=stats.total_seconds,
        phases=dict(stats.phases),
        iterations_per_second=rate,
    )


def trajectory_message(traj: Trajectory | None) -> pb.GetBestTrajectoryResponse:
    """A GetBestTrajectoryResponse (empty with steps = 0 before the first plan)."""
    if traj is None:
        return pb.GetBestTrajectoryResponse()  # every field at its default: steps = 0
    return pb.GetBestTrajectoryResponse(
        steps=len(traj.times), times=tensor(traj.times), states=tensor(traj.states),
        actions=tensor(traj.actions), costs=tensor(traj.costs), traces=tensor(traj.traces),
        total_return=traj.total_return,
    )


# -- streamed messages (stream.proto) -----------------------------------------------------------
#
# Streams are serialised straight to bytes: a Tensor's packed ``repeated double`` is, on the wire,
# its little-endian float64 bytes, so arrays are appended as encoded fields without building
# Python lists (~25x faster for a few thousand numbers). Protobuf parsers accept fields in any
# order, so the result decodes as the ordinary message (tests compare the two).


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def tensor_bytes(a: np.ndarray) -> bytes:
    """The serialised :class:`Tensor` of an array (as ``tensor(a).SerializeToString()``)."""
    a = np.asarray(a, dtype="<f8")  # 0-d stays 0-d, as in tensor(); tobytes() is C order
    raw = a.tobytes()
    out = b"\x0a" + _varint(len(raw)) + raw if a.size else b""
    if a.ndim:
        shape = b"".join(_varint(int(d)) for d in a.shape)
        out += b"\x12" + _varint(len(shape)) + shape
    return out


def serialize(message, **tensors: np.ndarray) -> bytes:
    """``message`` serialised, with Tensor fields set from arrays by name, fast."""
    fields = message.DESCRIPTOR.fields_by_name
    parts = [message.SerializeToString()]
    for name, a in tensors.items():
        body = tensor_bytes(a)
        parts.append(_varint(fields[name].number << 3 | 2) + _varint(len(body)) + body)
    return b"".join(parts)


def action_payload(time: float, action: np.ndarray, sequence: int, iteration: int) -> bytes:
    """A serialised ActionSample: the action for the state at ``time``."""
    return spb.ActionSample(time=time, action=action.tolist(), sequence=sequence,
                            iteration=iteration).SerializeToString()


def plan_payload(traj: Trajectory, iteration: int) -> bytes:
    """A serialised Plan of the published trajectory."""
    return serialize(spb.Plan(iteration=iteration, steps=len(traj.times),
                              total_return=traj.total_return),
                     times=traj.times, states=traj.states, actions=traj.actions)


def traces_payload(names: list[str], best: np.ndarray, candidates: np.ndarray,
                   iteration: int) -> bytes:
    """A serialised Traces: ``best`` ``(T, ntrace, 3)``, ``candidates`` ``(K, T, ntrace, 3)``."""
    return serialize(spb.Traces(iteration=iteration, names=names), best=best,
                     candidates=candidates)


def costs_payload(terms: list[str], weights: np.ndarray, traj: Trajectory,
                  iteration: int) -> bytes:
    """A serialised Costs of the published trajectory under the current weights."""
    return serialize(spb.Costs(iteration=iteration, terms=terms, weights=weights.tolist(),
                               total_return=traj.total_return,
                               total=float(np.dot(weights, traj.term_values[0]))),
                     term_values=traj.term_values, stage_costs=traj.costs)


def describe_agent(agent_id: str, agent, stream_key: str = "") -> pb.CreateAgentResponse:
    """What CreateAgent returns: dimensions, cost terms, parameters and modes."""
    import mujoco

    m, spec = agent.model, agent.task.spec
    name = lambda obj, i: mujoco.mj_id2name(m, obj, i) or ""  # noqa: E731
    mocap_bodies = [name(mujoco.mjtObj.mjOBJ_BODY, b) for b in range(m.nbody)
                    if m.body_mocapid[b] >= 0]
    parameters = []
    for p in spec.parameters:
        if isinstance(p, SelectionParameter):
            parameters.append(pb.ParameterInfo(name=p.name, options=list(p.options),
                                               option_index=p.index))
        else:
            parameters.append(pb.ParameterInfo(name=p.name, value=p.value, lower=p.lower,
                                               upper=p.upper))
    return pb.CreateAgentResponse(
        agent_id=agent_id,
        task_id=agent.task.name,
        planner=agent.planner.name,
        model=pb.ModelInfo(
            nq=m.nq, nv=m.nv, na=m.na, nu=m.nu, nmocap=m.nmocap, nuserdata=m.nuserdata,
            nsensordata=m.nsensordata, timestep=m.opt.timestep,
            planning_timestep=agent.settings.timestep,
            horizon_steps=agent.settings.horizon_steps,
            actuators=[name(mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)],
            ctrl_range=tensor(m.actuator_ctrlrange), mocap_bodies=mocap_bodies,
        ),
        cost_terms=[
            pb.CostTermInfo(name=t.name, dim=t.dim, norm=int(t.norm), weight=t.weight,
                            weight_lower=t.weight_range[0], weight_upper=t.weight_range[1],
                            params=list(t.params))
            for t in spec.terms
        ],
        parameters=parameters,
        modes=list(spec.modes),
        stream_key=stream_key,
    )
