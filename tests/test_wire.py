"""Engine objects to ``recede.v1`` messages and back: every conversion, both directions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import make_task, point_xml, policy_message

from recede.protocol import messages
from recede.server.engine.agent import Agent
from recede.server.engine.errors import InvalidArgumentError
from recede.server.engine.planners import IterationStats, StampedPolicy
from recede.server.engine.state import State
from recede.server.engine.task import Task
from recede.server.rpc import convert
from recede.server.streaming import payloads
from recede.v1 import agent_pb2 as pb
from recede.v1 import stream_pb2 as spb

PARAMS = """
<numeric name="residual_Goal" data="0.5 -1 1"/>
<numeric name="residual_select_Gait" data="1"/>
<text name="residual_list_Gait" data="Walk|Trot|Gallop"/>
<text name="task_transition" data="Stand|Walk|Run"/>
"""

# Shapes whose byte lengths need one-, two- and three-byte varints (127 and 16383 are the edges).
SHAPES = [(0,), (1,), (3,), (2, 3), (16,), (17,), (2048,), (3, 0, 2), (2, 5, 1, 3)]



@pytest.mark.parametrize("shape", SHAPES)
def test_tensor_round_trip(shape):
    a = np.arange(int(np.prod(shape)), dtype=float).reshape(shape) * 0.5 - 3.0
    t = messages.tensor(a)
    assert list(t.shape) == list(shape)
    back = messages.array(t)
    assert back.shape == a.shape and back.dtype == np.float64
    np.testing.assert_array_equal(back, a)
    # The fast encoder writes exactly the bytes protobuf writes for the same message.
    assert messages.tensor_bytes(a) == t.SerializeToString()
    assert pb.Tensor.FromString(messages.tensor_bytes(a)) == t


def test_tensor_without_shape_is_a_vector():
    t = pb.Tensor(data=[1.0, 2.0, 3.0])
    np.testing.assert_array_equal(messages.array(t), [1.0, 2.0, 3.0])
    assert messages.tensor_bytes(np.float64(2.5)) == pb.Tensor(data=[2.5]).SerializeToString()
    assert messages.tensor(np.array([[1, 2]], dtype=np.int32)).data == [1.0, 2.0]  # float64 always
    for a in (np.array([[1, 2], [3, 4]]), np.arange(6.0).reshape(2, 3).T, np.array([True])):
        assert messages.tensor_bytes(a) == messages.tensor(a).SerializeToString()


@pytest.mark.parametrize("n", [0, 1, 127, 128, 300, 16383, 16384, 2**21, 2**35])
def test_varint_is_protobufs(n):
    # uint64 field 1 of PlannerStats encodes as tag 0x08 then the varint of n.
    expected = pb.PlannerStats(iterations=n).SerializeToString()
    assert (b"\x08" + messages._varint(n) == expected) if n else expected == b""


def test_state_round_trip():
    state = State(time=1.25, qpos=np.array([0.1, -0.2]), qvel=np.array([3.0, 4.0]),
                  act=np.array([0.5]), mocap_pos=np.array([[0.1, 0.2, 0.3], [1.0, 2.0, 3.0]]),
                  mocap_quat=np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]]),
                  userdata=np.array([7.0, 8.0]))
    message = messages.state_message(state)
    assert message.time == 1.25
    assert list(message.mocap_pos) == [0.1, 0.2, 0.3, 1.0, 2.0, 3.0]
    assert list(message.mocap_quat) == [1.0, 0, 0, 0, 0, 1.0, 0, 0]
    fields = messages.state_fields(pb.State.FromString(message.SerializeToString()))
    assert set(fields) == {"time", "qpos", "qvel", "act", "mocap_pos", "mocap_quat", "userdata"}
    assert fields["time"] == 1.25
    for name in ("qpos", "qvel", "act", "userdata"):
        np.testing.assert_array_equal(fields[name], getattr(state, name))
    np.testing.assert_array_equal(fields["mocap_pos"], state.mocap_pos.ravel())


def test_state_fields_omit_what_is_unset():
    assert messages.state_fields(pb.State()) == {}
    # time = 0 is set explicitly (proto3 optional): it must come through, not be dropped.
    assert messages.state_fields(pb.State(time=0.0)) == {"time": 0.0}
    only = messages.state_fields(pb.State(qvel=[1.0, 2.0]))
    assert list(only) == ["qvel"] and only["qvel"].dtype == np.float64


def test_settings_both_ways():
    message = messages.settings_message({"agent_horizon": (1.5,),
                                         "sampling_exploration": (0.1, 0.2)})
    assert list(message["sampling_exploration"].values) == [0.1, 0.2]
    assert convert.settings_dict(message) == {"agent_horizon": [1.5],
                                           "sampling_exploration": [0.1, 0.2]}
    with pytest.raises(InvalidArgumentError,
                       match=r"settings\['agent_horizon'\]: expected at least one value"):
        convert.settings_dict({"agent_horizon": pb.Values()})


def test_parameters_both_ways():
    assert convert.parameter_value("Goal", messages.parameter_message(0.25)) == 0.25
    assert convert.parameter_value("Goal", messages.parameter_message(3)) == 3.0
    assert messages.parameter_message(3).WhichOneof("value") == "numeric"
    assert convert.parameter_value("Gait", messages.parameter_message("Trot")) == "Trot"
    # A zero is a value, not a missing one.
    assert convert.parameter_value("Goal", pb.TaskParameterValue(numeric=0.0)) == 0.0
    with pytest.raises(InvalidArgumentError, match=r"parameters\['Goal'\]: missing value"):
        convert.parameter_value("Goal", pb.TaskParameterValue())


def _stats(best=1.5, nominal=2.0):
    return IterationStats(iteration=4, best_return=best, nominal_return=nominal,
                          improvement=0.5, winner=2, failed=3, rollouts=10, rollout_seconds=0.01,
                          total_seconds=0.02, phases={"rollout": 0.01}, state_age=0.004)


def test_stats_message():
    assert messages.stats_message(None, 12.0) == pb.PlannerStats(iterations_per_second=12.0)
    assert messages.stats_message(None).iterations_per_second == 0.0
    assert messages.stats_message(_stats()).iterations_per_second == 0.0
    m = messages.stats_message(_stats(), 7.0)
    assert (m.iterations, m.best_return, m.nominal_return, m.improvement, m.failed) == (
        4, 1.5, 2.0, 0.5, 3)
    assert m.iteration_seconds == 0.02 and dict(m.phases) == {"rollout": 0.01}
    assert m.iterations_per_second == 7.0
    assert m.state_age_seconds == 0.004
    assert messages.stats_from_message(m).state_age_seconds == 0.004
    # Non-finite returns (every rollout failed) travel as +inf, never NaN.
    bad = messages.stats_message(_stats(best=math.nan, nominal=-math.inf))
    assert bad.best_return == math.inf and bad.nominal_return == math.inf


@pytest.fixture(scope="module")
def agent():
    with Agent(make_task(point_xml(custom=PARAMS)), nthread=0, seed=0) as a:
        a.planner_step()
        yield a


def test_trajectory_message(agent):
    assert convert.trajectory_message(None) == pb.GetBestTrajectoryResponse(steps=0)
    traj = agent.best_trajectory()
    m = convert.trajectory_message(traj)
    assert m.steps == len(traj.times) and m.total_return == traj.total_return
    for name in ("times", "states", "actions", "costs", "traces"):
        np.testing.assert_array_equal(messages.array(getattr(m, name)), getattr(traj, name),
                                      err_msg=name)


def test_stream_payloads_decode_to_their_values(agent):
    traj = agent.best_trajectory()
    plan = spb.Plan.FromString(payloads.plan_payload(traj, 3))
    assert plan.iteration == 3 and plan.steps == len(traj.times)
    assert plan.total_return == traj.total_return
    np.testing.assert_array_equal(messages.array(plan.states), traj.states)
    np.testing.assert_array_equal(messages.array(plan.actions), traj.actions)
    np.testing.assert_array_equal(messages.array(plan.times), traj.times)
    action = spb.ActionSample.FromString(payloads.action_payload(0.5, np.array([0.1, -0.2]), 9, 3))
    assert (action.time, list(action.action), action.sequence, action.iteration) == (
        0.5, [0.1, -0.2], 9, 3)
    candidates = np.random.default_rng(0).normal(size=(4,) + traj.traces.shape)
    traces = spb.Traces.FromString(payloads.traces_payload(["trace0"], traj.traces, candidates, 3))
    assert list(traces.names) == ["trace0"] and traces.iteration == 3
    np.testing.assert_array_equal(messages.array(traces.best), traj.traces)
    np.testing.assert_array_equal(messages.array(traces.candidates), candidates)
    weights = np.array([2.0, 0.5])
    costs = spb.Costs.FromString(payloads.costs_payload(["Position", "Control"], weights, traj, 3))
    assert list(costs.terms) == ["Position", "Control"] and list(costs.weights) == [2.0, 0.5]
    assert costs.iteration == 3
    assert costs.total == pytest.approx(weights @ traj.term_values[0], rel=1e-15)
    assert costs.total_return == traj.total_return
    np.testing.assert_array_equal(messages.array(costs.term_values), traj.term_values)
    np.testing.assert_array_equal(messages.array(costs.stage_costs), traj.costs)


def test_describe_agent(agent):
    m = convert.describe_agent("a1", agent, "recede/s/a1")
    assert (m.agent_id, m.task_id, m.planner, m.stream_key) == (
        "a1", agent.task.name, "sampling", "recede/s/a1")
    info = m.model
    model = agent.model
    assert (info.nq, info.nv, info.na, info.nu, info.nmocap, info.nuserdata) == (
        model.nq, model.nv, model.na, model.nu, model.nmocap, model.nuserdata)
    assert info.nsensordata == model.nsensordata and info.timestep == model.opt.timestep
    assert info.planning_timestep == agent.settings.timestep
    assert info.horizon_steps == agent.settings.horizon_steps
    assert list(info.actuators) == ["ux", "uy"] and list(info.mocap_bodies) == ["goal"]
    np.testing.assert_array_equal(messages.array(info.ctrl_range), [[-1, 1], [-2, 2]])
    terms = {t.name: t for t in m.cost_terms}
    assert list(terms) == ["Position", "Control"]
    assert (terms["Position"].dim, terms["Position"].weight, terms["Position"].weight_upper) == (
        2, 10.0, 100.0)
    assert terms["Control"].weight_lower == 0.0 and terms["Control"].norm == 0
    params = {p.name: p for p in m.parameters}
    assert (params["Goal"].value, params["Goal"].lower, params["Goal"].upper) == (0.5, -1, 1)
    assert list(params["Gait"].options) == ["Walk", "Trot", "Gallop"]
    assert params["Gait"].option_index == 1
    assert list(m.modes) == ["Stand", "Walk", "Run"]


def _canonical(message) -> bytes:
    return message.SerializeToString(deterministic=True)


def test_stream_payloads_are_exactly_the_messages(agent):
    # Decoding alone would accept stray bytes (protobuf keeps unknown fields): re-serialised,
    # each payload must be the ordinary message's bytes, field for field.
    traj = agent.best_trajectory()
    expected = spb.Plan(iteration=3, steps=len(traj.times), total_return=traj.total_return,
                        times=messages.tensor(traj.times), states=messages.tensor(traj.states),
                        actions=messages.tensor(traj.actions))
    assert _canonical(spb.Plan.FromString(payloads.plan_payload(traj, 3))) == _canonical(expected)
    candidates = np.zeros((2,) + traj.traces.shape)
    expected = spb.Traces(iteration=3, names=["trace0"], best=messages.tensor(traj.traces),
                          candidates=messages.tensor(candidates))
    got = spb.Traces.FromString(payloads.traces_payload(["trace0"], traj.traces, candidates, 3))
    assert _canonical(got) == _canonical(expected)


# A model whose describe_agent fields all differ from their proto defaults: activations, an
# unnamed actuator, a non-quadratic norm and a non-zero lower weight bound.
DESCRIBED_XML = """
<mujoco>
  <worldbody>
    <body><joint name="x" type="slide" axis="1 0 0"/><geom size="0.1" mass="1"/></body>
  </worldbody>
  <actuator>
    <general joint="x" dyntype="filter" dynprm="0.1" ctrlrange="-1 1"/>
    <motor name="push" joint="x" ctrlrange="-1 1"/>
  </actuator>
  <custom><numeric name="agent_horizon" data="0.2"/></custom>
  <sensor>
    <user name="Reach" dim="1" user="2 3.0 0.5 10 0.1"/>
    <jointpos name="pos" joint="x"/>
  </sensor>
</mujoco>
"""


class _Reach(Task):
    name = "described"

    def residual(self, rollout, params):
        return rollout.qpos[..., :1]


def test_describe_agent_fields_that_differ_from_defaults():
    with Agent(make_task(DESCRIBED_XML, _Reach), nthread=0) as agent:
        m = convert.describe_agent("a2", agent)
        assert m.stream_key == ""
        assert m.model.na == 1 and m.model.nu == 2
        assert list(m.model.actuators) == ["", "push"]
        term = m.cost_terms[0]
        assert (term.norm, term.weight, term.weight_lower, term.weight_upper) == (2, 3.0, 0.5, 10)
        assert list(term.params) == [0.1]
        state = messages.state_message(agent.state)
        assert list(state.act) == [0.0]


def test_policy_payload_and_response_are_exactly_the_message():
    # The stream's payload and GetPolicy's response carry the same Policy, field for field, and
    # decode (client.stream.decode) to a policy that acts as the engine's.
    from recede.client.stream import decode

    with Agent(make_task(point_xml()), planner="ilqg", nthread=0) as agent:
        agent.planner_step(2)
        policy = agent.planner.policy
        stamped = StampedPolicy(policy, 2, 1.5)
        payload = payloads.policy_payload(stamped)
        response = pb.GetPolicyResponse.FromString(convert.policy_response(stamped))
        assert _canonical(pb.Policy.FromString(payload)) == _canonical(response.policy)
        assert _canonical(response.policy) == _canonical(policy_message(policy, 2, 1.5))
        assert response.policy.kind == pb.Policy.FEEDBACK and response.policy.iteration == 2
        decoded = decode("policy", payload)
        assert (decoded.iteration, decoded.published) == (2, 1.5)
        state = agent.set_state(qpos=[0.1, -0.05], qvel=[0.3, 0.2])
        for t in (state.time - 1.0, state.time, state.time + 0.2, state.time + 9.0):
            np.testing.assert_array_equal(decoded.action(t, state), agent.get_action(time=t))
    with pytest.raises(NotImplementedError, match="has no recede.v1.Policy message"):
        convert.policy_response(StampedPolicy(object(), 0, 0.0))


def test_a_partial_state_message_sets_only_its_fields():
    message = messages.state_fields_message(1.5, qpos=[1.0, 2.0], mocap_pos=[[1.0, 2.0, 3.0]],
                                            qvel=None)
    fields = messages.state_fields(message)
    assert sorted(fields) == ["mocap_pos", "qpos", "time"]  # qvel None: left unset
    assert fields["time"] == 1.5
    np.testing.assert_array_equal(fields["mocap_pos"], [1.0, 2.0, 3.0])  # flattened
    assert not messages.state_fields_message().HasField("time")
