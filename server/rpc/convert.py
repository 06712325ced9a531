"""Conversions between engine objects and the gRPC adapter's ``recede.v1`` messages.

The array and state conversions that clients use too live in :mod:`recede.protocol.messages`;
this module holds what only the server converts: requests into engine arguments, and plans,
policies, statistics and agent descriptions into responses.
"""

from __future__ import annotations

from collections.abc import Mapping

from recede.protocol.messages import field_bytes, policy_bytes, state_message, tensor
from recede.server.engine.errors import InvalidArgumentError
from recede.server.engine.planners import Trajectory
from recede.server.engine.spec import SelectionParameter
from recede.v1 import agent_pb2 as pb


def settings_dict(settings: Mapping[str, pb.Values]) -> dict[str, list[float]]:
    """Settings overrides of a ``map<string, Values>``."""
    out = {}
    for name, values in settings.items():
        if not len(values.values):
            raise InvalidArgumentError(f"settings['{name}']: expected at least one value")
        out[name] = list(values.values)
    return out


def parameter_value(name: str, value: pb.TaskParameterValue) -> float | str:
    """The Python value of a TaskParameterValue."""
    which = value.WhichOneof("value")
    if which is None:
        raise InvalidArgumentError(f"parameters['{name}']: missing value (numeric or selection)")
    return value.numeric if which == "numeric" else value.selection


def trajectory_message(traj: Trajectory | None) -> pb.GetBestTrajectoryResponse:
    """A GetBestTrajectoryResponse (empty with steps = 0 before the first plan)."""
    if traj is None:
        return pb.GetBestTrajectoryResponse()  # every field at its default: steps = 0
    return pb.GetBestTrajectoryResponse(
        steps=len(traj.times), times=tensor(traj.times), states=tensor(traj.states),
        actions=tensor(traj.actions), costs=tensor(traj.costs), traces=tensor(traj.traces),
        total_return=traj.total_return,
    )


def policy_response(stamped) -> bytes:
    """The GetPolicyResponse of a stamped policy, serialised once (arrays as packed bytes).

    The server sends it as it is (:class:`~recede.server.rpc.service.SerializedResponses`).

    Raises:
        NotImplementedError: the policy has no message (UNIMPLEMENTED).
    """
    body = policy_bytes(stamped.policy, stamped.iteration, stamped.published)
    return field_bytes(pb.GetPolicyResponse, "policy", body)


def control_response(stamped, state) -> bytes:
    """A ControlResponse (the stamped policy and the agent's ``state``), serialised once."""
    body = policy_bytes(stamped.policy, stamped.iteration, stamped.published)
    return (field_bytes(pb.ControlResponse, "policy", body)
            + pb.ControlResponse(state=state_message(state)).SerializeToString())


def setting_info(d) -> pb.SettingInfo:
    """The SettingInfo of a setting's :class:`~recede.server.engine.settings.SettingDoc`."""
    info = pb.SettingInfo(
        name=d.name, default=list(d.default), doc=d.doc, kind=d.kind, lower_open=d.lower_open,
        choices=[pb.SettingChoice(value=v, name=n) for v, n in d.choices],
        min_values=d.count[0], max_values=d.count[1])
    if d.lower is not None:
        info.lower = d.lower
    if d.upper is not None:
        info.upper = d.upper
    return info


def model_bytes(model) -> bytes:
    """A compiled model's ``mj_saveModel`` bytes (GetModel's ``mjb``)."""
    import mujoco
    import numpy as np

    buffer = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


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
        planner=agent.planner_name,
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

