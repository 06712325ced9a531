"""Conversions between arrays and ``recede.v1`` messages that clients and the server share.

numpy arrays travel as float64 ``repeated double`` (vectors) or :class:`Tensor` (with a shape).
Nothing here imports the planning engine: a function that takes an engine object (a state, a
planner's statistics) reads only its attributes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from recede.v1 import agent_pb2 as pb

if TYPE_CHECKING:
    from recede.protocol.state import State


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


def settings_message(settings: Mapping[str, tuple[float, ...]]) -> dict[str, pb.Values]:
    """A ``map<string, Values>`` of settings."""
    return {name: pb.Values(values=list(v)) for name, v in settings.items()}


def parameter_message(value: float | str) -> pb.TaskParameterValue:
    """A TaskParameterValue of a Python value."""
    if isinstance(value, str):
        return pb.TaskParameterValue(selection=value)
    return pb.TaskParameterValue(numeric=float(value))


def stats_message(stats: object | None, rate: float = 0.0) -> pb.PlannerStats:
    """A PlannerStats message (all zeros before the first iteration).

    Args:
        stats: a planner iteration's statistics (``IterationStats``), or None.
        rate: planner iterations per second.
    """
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

