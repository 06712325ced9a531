"""Conversions between arrays and ``recede.v1`` messages that clients and the server share.

numpy arrays travel as float64 ``repeated double`` (vectors) or :class:`Tensor` (with a shape).
Nothing here imports the planning engine: a function that takes an engine object (a state, a
planner's statistics) reads only its attributes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from recede.protocol.policy import (
    FeedbackPolicy,
    Interpolation,
    JointLayout,
    PublishedPolicy,
    SplinePolicy,
)
from recede.protocol.state import State
from recede.v1 import agent_pb2 as pb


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


def state_fields_message(time: float | None = None, **fields) -> pb.State:
    """A State message of some fields (``qpos``, ``qvel``, ``act``, ``mocap_pos``, ...).

    The converse of :func:`state_fields`: fields left out (or None) stay unset, so a SetState
    of it changes only the fields given.

    Args:
        time: s (unset if None).
        **fields: arrays by State field name, of any shape (flattened, as float64).
    """
    message = pb.State(**{k: np.asarray(v, dtype=float).ravel().tolist()
                          for k, v in fields.items() if v is not None})
    if time is not None:
        message.time = float(time)
    return message


def state_from_message(message: pb.State) -> State:
    """The State of a State message (a client's view: unset arrays are empty)."""
    def values(field, shape: tuple[int, ...] | None = None) -> np.ndarray:
        out = np.asarray(field, dtype=float)
        return out.reshape(shape) if shape else out

    return State(
        time=message.time, qpos=values(message.qpos), qvel=values(message.qvel),
        act=values(message.act), mocap_pos=values(message.mocap_pos, (-1, 3)),
        mocap_quat=values(message.mocap_quat, (-1, 4)), userdata=values(message.userdata),
    )


@dataclass(frozen=True)
class PlannerStats:
    """Statistics of the last planning iteration (see ``recede.v1.PlannerStats``)."""

    iterations: int
    best_return: float
    nominal_return: float
    improvement: float
    failed: int
    iteration_seconds: float
    phases: dict
    iterations_per_second: float
    state_age_seconds: float = 0.0
    predicted_seconds: float = 0.0


def stats_from_message(message: pb.PlannerStats) -> PlannerStats:
    """The PlannerStats of a PlannerStats message."""
    return PlannerStats(message.iterations, message.best_return, message.nominal_return,
                        message.improvement, message.failed, message.iteration_seconds,
                        dict(message.phases), message.iterations_per_second,
                        message.state_age_seconds, message.predicted_seconds)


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


def settings_message(settings: Mapping[str, tuple[float, ...]]) -> dict[str, pb.Values]:
    """A ``map<string, Values>`` of settings."""
    return {name: pb.Values(values=list(v)) for name, v in settings.items()}


def parameter_message(value: float | str) -> pb.TaskParameterValue:
    """A TaskParameterValue of a Python value."""
    if isinstance(value, str):
        return pb.TaskParameterValue(selection=value)
    return pb.TaskParameterValue(numeric=float(value))


def stats_message(stats: object | None, rate: float = 0.0,
                  planning_error: str = "") -> pb.PlannerStats:
    """A PlannerStats message (all zeros before the first iteration).

    Args:
        stats: a planner iteration's statistics (``IterationStats``), or None.
        rate: planner iterations per second.
        planning_error: why background planning stopped ("" if it did not fail).
    """
    if stats is None:
        return pb.PlannerStats(iterations_per_second=rate, planning_error=planning_error)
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
        planning_error=planning_error,
        state_age_seconds=stats.state_age,
        predicted_seconds=stats.predicted,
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


def field_bytes(message_type, name: str, body: bytes) -> bytes:
    """A message field holding an already serialised message, as its parent's bytes.

    Args:
        message_type: the parent message class (e.g. ``GetPolicyResponse``).
        name: the field (a message field).
        body: the field's message, serialised.
    """
    number = message_type.DESCRIPTOR.fields_by_name[name].number
    return _varint(number << 3 | 2) + _varint(len(body)) + body


def serialize(message, **tensors: np.ndarray) -> bytes:
    """``message`` serialised, with Tensor fields set from arrays by name, fast."""
    fields = message.DESCRIPTOR.fields_by_name
    parts = [message.SerializeToString()]
    for name, a in tensors.items():
        body = tensor_bytes(a)
        parts.append(_varint(fields[name].number << 3 | 2) + _varint(len(body)) + body)
    return b"".join(parts)


# -- policies (agent.proto's Policy, also the ``policy`` stream) ----------------------------------


def policy_bytes(policy: SplinePolicy | FeedbackPolicy, iteration: int = 0,
                 published: float = 0.0) -> bytes:
    """The serialised :class:`Policy` message of a policy, fast (arrays as packed bytes).

    Args:
        policy: a published policy (the engine's planners publish these two kinds).
        iteration: the planner iteration that published it (0: none).
        published: server wall-clock time of the publication (s, Unix time; 0: none).

    Raises:
        NotImplementedError: a policy of another kind (a plugin planner's own), which has no
            message.
    """
    if isinstance(policy, FeedbackPolicy):
        nominal, layout = policy.nominal, policy.layout
        head = pb.Policy(
            kind=pb.Policy.FEEDBACK, interpolation=int(nominal.kind),
            layout=pb.JointLayout(nq=layout.nq, nv=layout.nv,
                                  quaternion_qpos=layout.quaternions.tolist(),
                                  quaternion_dof=layout.quaternion_dofs.tolist()),
            feedback_scale=policy.feedback_scale, iteration=iteration, published=published)
        return serialize(head, node_times=nominal.times, node_values=nominal.values,
                         ctrl_lower=policy.lower, ctrl_upper=policy.upper,
                         knot_times=policy.times, qpos=policy.qpos, qvel=policy.qvel,
                         act=policy.act, gains=policy.gains)
    if isinstance(policy, SplinePolicy):
        head = pb.Policy(kind=pb.Policy.SPLINE, interpolation=int(policy.kind),
                         iteration=iteration, published=published)
        return serialize(head, node_times=policy.times, node_values=policy.values,
                         ctrl_lower=policy.lower, ctrl_upper=policy.upper)
    raise NotImplementedError(
        f"a {type(policy).__name__} has no recede.v1.Policy message (only spline and feedback "
        "policies do)")


def _field(message: pb.Policy, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A Tensor field of a Policy as an array of ``shape`` (default: its own), checked."""
    t = getattr(message, name)
    data = np.asarray(t.data, dtype=float)
    declared = tuple(t.shape) or (data.size,)
    expected = declared if shape is None else shape
    if data.size != math.prod(expected) or (len(declared) > 1 and declared != expected):
        raise ValueError(f"Policy.{name}: expected shape {expected}, got {data.size} values "
                         f"of shape {declared}")
    return data.reshape(expected)


def policy_from_message(message: pb.Policy) -> PublishedPolicy:
    """The evaluable policy of a :class:`Policy` message, with its iteration and publication time.

    Raises:
        ValueError: naming the field, for an unknown kind or interpolation or inconsistent
            shapes.
    """
    lower = _field(message, "ctrl_lower", (len(message.ctrl_lower.data),))
    nu = len(lower)
    upper = _field(message, "ctrl_upper", (nu,))
    try:
        kind = Interpolation(message.interpolation)
    except ValueError:
        raise ValueError(f"Policy.interpolation: unknown value {message.interpolation}") from None
    nodes = _field(message, "node_times", (len(message.node_times.data),))
    values = _field(message, "node_values", (len(nodes), nu))
    if message.kind == pb.Policy.SPLINE:
        policy = SplinePolicy(nodes, values, kind, lower, upper)
    elif message.kind == pb.Policy.FEEDBACK:
        m = message.layout
        layout = JointLayout(m.nq, m.nv, list(m.quaternion_qpos), list(m.quaternion_dof))
        times = _field(message, "knot_times", (len(message.knot_times.data),))
        T = len(times)
        if T < 2 or not np.array_equal(nodes, times[:-1]):
            raise ValueError(f"Policy.knot_times: expected T >= 2 knots whose first T - 1 are "
                             f"node_times, got {T} knots and {len(nodes)} nodes")
        qpos = _field(message, "qpos", (T, layout.nq))
        qvel = _field(message, "qvel", (T, layout.nv))
        act = _field(message, "act", (T, len(message.act.data) // T))
        gains = _field(message, "gains", (T - 1, nu, 2 * layout.nv + act.shape[1]))
        policy = FeedbackPolicy(layout, times, qpos, qvel, act, values, gains, kind, lower,
                                upper, message.feedback_scale)
    else:
        raise ValueError(f"Policy.kind: unknown value {message.kind}")
    return PublishedPolicy(policy, message.iteration, message.published)
