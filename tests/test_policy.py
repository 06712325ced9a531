"""Policies evaluated where the plant runs: the same code and numbers as the server's GetAction.

The server publishes its policy (``GetPolicy``, the Zenoh ``policy`` stream); the client turns the
message back into the shared :mod:`recede.protocol.policy` classes and evaluates it. For every
planner, on a task with a quaternion joint and on the particle, the client's action must equal
GetAction's for times before, inside and after the plan and for states away from the nominal.
"""

from __future__ import annotations

import time

import grpc
import mujoco
import numpy as np
import pytest
from conftest import make_task, point_xml, policy_message
from test_derivatives import ARM_XML, ArmTask
from test_stream import DEADLINE, _wait

from recede.client import AgentError, PublishedPolicy, RemoteAgent
from recede.client.stream import Streams
from recede.protocol import messages, quat
from recede.protocol import policy as shared
from recede.protocol.state import State
from recede.protocol.zenoh_config import free_loopback_port, loopback_config
from recede.server.engine.agent import Agent
from recede.server.engine.planners import PLANNERS
from recede.server.engine.registry import load_task
from recede.server.engine.tangent import DofPerturbation
from recede.server.tools.serve import create_server
from recede.v1 import agent_pb2 as pb

# Client and server run the same code on the same float64 numbers: the actions agree to the
# last bit here; the bar is 1e-12 so that another BLAS on the client would still pass.
ACTION_TOL = 1e-12
# mj_differentiatePos against the vectorised difference: the same formula, other rounding.
DIFFERENCE_TOL = 1e-12

# Small planning problems: a few iterations take milliseconds.
_SMALL = {"agent_horizon": 0.2, "sampling_trajectories": 8, "gradient_trajectories": 8,
          "ilqg_num_rollouts": 4}



def small(planner: str) -> dict:
    """Small settings for ``planner``: the agent's and its own (another's are refused)."""
    cls = PLANNERS[planner]
    prefixes = tuple(p + "_" for p in (cls.prefix, *cls.shared_prefixes))
    return {k: v for k, v in _SMALL.items() if k.startswith(("agent_", *prefixes))}
# A second joint layout with both kinds of quaternion: a free body carrying a ball joint.
FREE_BALL_XML = """
<mujoco>
  <worldbody>
    <body name="torso"><freejoint/><geom size="0.1" mass="1"/>
      <body name="limb" pos="0.2 0 0"><joint name="hinge" axis="0 0 1"/>
        <geom size="0.05" mass="0.2"/>
        <body pos="0.1 0 0"><joint name="ball" type="ball"/><geom size="0.03" mass="0.1"/></body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _models() -> dict[str, mujoco.MjModel]:
    return {"arm (ball, hinge, slide)": make_task(ARM_XML, ArmTask).model,
            "quadrotor (free)": load_task("quadrotor").model,
            "free + hinge + ball": mujoco.MjModel.from_xml_string(FREE_BALL_XML),
            "point (slides)": make_task(point_xml()).model}


def _random_positions(model, rng, n: int, spread: float) -> np.ndarray:
    out = np.tile(model.qpos0, (n, 1))
    for q in out:
        mujoco.mj_integratePos(model, q, rng.normal(size=model.nv) * spread, 1.0)
    return out


# -- the shared code --------------------------------------------------------------------------




@pytest.mark.parametrize("name", list(_models()))
def test_the_joint_layout_differences_positions_as_mujoco(name):
    model = _models()[name]
    layout = DofPerturbation(model)  # the engine's, a JointLayout
    assert isinstance(layout, shared.JointLayout)
    rng = np.random.default_rng(1)
    ref, qpos = _random_positions(model, rng, 20, 0.7), _random_positions(model, rng, 20, 2.0)
    got = layout.difference(ref, qpos)
    for r, q, d in zip(ref, qpos, got):
        expected = np.empty(model.nv)
        mujoco.mj_differentiatePos(model, expected, 1.0, r, q)
        np.testing.assert_allclose(d, expected, atol=DIFFERENCE_TOL)
    # The layout as a client rebuilds it from a message differences bit for bit alike.
    rebuilt = shared.JointLayout(layout.nq, layout.nv, layout.quaternions.tolist(),
                                 layout.quaternion_dofs.tolist())
    assert rebuilt.difference(ref, qpos).tobytes() == got.tobytes()
    assert rebuilt.difference(ref[3], qpos).tobytes() == layout.difference(ref[3], qpos).tobytes()


def test_the_free_and_ball_layout_by_hand():
    layout = DofPerturbation(mujoco.MjModel.from_xml_string(FREE_BALL_XML))
    # qpos: free (3 + 4), hinge (1), ball (4); dofs: free (3 + 3), hinge (1), ball (3).
    assert (layout.nq, layout.nv) == (12, 10)
    assert layout.quaternions.tolist() == [3, 8] and layout.quaternion_dofs.tolist() == [3, 7]


@pytest.mark.parametrize("args,text", [
    ((7, 6, [3], [3, 0]), "1 quaternions but 2 dof blocks"),
    ((7, 6, [4], [3]), "qpos block at 4"),
    ((8, 6, [0, 3], [0, 3]), "qpos block at 3 overlaps"),
    ((7, 6, [3], [4]), "dof block at 4"),
    ((8, 6, [3], [3]), "4 non-quaternion positions but 3 other dofs"),
])
def test_a_joint_layout_that_cannot_be_is_refused(args, text):
    with pytest.raises(ValueError, match=text):
        shared.JointLayout(*args)


def _arm_feedback_policy(scale: float = 1.0, kind=shared.Interpolation.CUBIC):
    model = make_task(ARM_XML, ArmTask).model
    rng = np.random.default_rng(2)
    T, nx = 6, 2 * model.nv + model.na
    times = 0.3 + 0.02 * np.arange(T)
    qpos = _random_positions(model, rng, T, 0.5)
    lo, hi = model.actuator_ctrlrange.T
    policy = shared.FeedbackPolicy(
        DofPerturbation(model), times, qpos, rng.normal(size=(T, model.nv)),
        rng.normal(size=(T, model.na)), rng.uniform(-0.9, 0.9, (T - 1, model.nu)),
        rng.normal(size=(T - 1, model.nu, nx)), kind, lo, hi, feedback_scale=scale)
    return model, policy


def _states(model, rng, n: int, spread: float) -> list[State]:
    out = []
    for q in _random_positions(model, rng, n, spread):
        out.append(State(0.0, q, rng.normal(size=model.nv), rng.normal(size=model.na),
                         np.zeros((model.nmocap, 3)), np.tile([1.0, 0, 0, 0], (model.nmocap, 1)),
                         np.zeros(model.nuserdata)))
    return out


def test_feedback_scale_is_part_of_the_policy():
    model, full = _arm_feedback_policy(1.0)
    _, half = _arm_feedback_policy(0.5)
    state = _states(model, np.random.default_rng(3), 1, 0.4)[0]
    t = 0.33
    nominal = full.action(t)
    # clip(u + s K dx): half the scale, half the feedback term (where nothing clamps).
    unclipped = shared.FeedbackPolicy(full.layout, full.times, full.qpos, full.qvel, full.act,
                                      full.nominal.values, full.gains, full.nominal.kind,
                                      -np.inf * np.ones(3), np.inf * np.ones(3), 0.5)
    u, ref_q, ref_v, ref_a, gain = (a[0] for a in full.schedule(np.array([t])))
    dx = np.concatenate([full.layout.difference(ref_q, state.qpos), state.qvel - ref_v,
                         state.act - ref_a])
    np.testing.assert_allclose(unclipped.action(t, state), u + 0.5 * gain @ dx,
                               atol=ACTION_TOL)
    assert not np.array_equal(half.action(t, state), full.action(t, state))
    np.testing.assert_array_equal(half.action(t), nominal)  # no state: no feedback at any scale
    # The scale travels with the policy.
    back = messages.policy_from_message(policy_message(half, 4, 12.5))
    assert back.policy.feedback_scale == 0.5
    assert back.action(t, state).tobytes() == half.action(t, state).tobytes()


@pytest.mark.parametrize("kind", list(shared.Interpolation))
def test_the_one_time_path_is_the_schedule_bit_for_bit(kind):
    # action() (GetAction's path, and the plant's) takes the policy's terms at one time with
    # scalar weights; the planners take them for many times at once. Same numbers, every bit.
    model, policy = _arm_feedback_policy(1.0, kind)
    rng = np.random.default_rng(9)
    states = _states(model, rng, 4, 1.0)
    times = np.concatenate([rng.uniform(0.25, 0.45, 100), policy.times, [-1.0, 0.0, 9.0]])
    for k, t in enumerate(times):
        terms = [a[0] for a in policy.schedule(np.array([t]))]
        for many, one in zip(terms, policy._at(float(t))):
            assert one.tobytes() == many.tobytes(), t
        state = states[k % 4]
        expected = shared.feedback(policy.layout, *terms, state.qpos[None], state.qvel[None],
                                   state.act[None], 1.0, policy.lower, policy.upper)[0]
        assert policy.action(t, state).tobytes() == expected.tobytes()


@pytest.mark.parametrize("kind", list(shared.Interpolation))
def test_a_feedback_policy_survives_its_message_bit_for_bit(kind):
    model, policy = _arm_feedback_policy(1.0, kind)
    message = pb.Policy.FromString(policy_message(policy, 7, 123.25).SerializeToString())
    assert message.kind == pb.Policy.FEEDBACK and message.interpolation == int(kind)
    assert (message.iteration, message.published, message.feedback_scale) == (7, 123.25, 1.0)
    assert list(message.layout.quaternion_qpos) == [0] and message.layout.nv == model.nv
    assert list(message.gains.shape) == [5, model.nu, 2 * model.nv + model.na]
    back = messages.policy_from_message(message)
    assert isinstance(back, PublishedPolicy) and back.kind == "feedback" and back.uses_state
    assert (back.iteration, back.published, back.nu) == (7, 123.25, model.nu)
    rng = np.random.default_rng(4)
    times = [0.0, 0.3, 0.305, 0.33, 0.38, 0.39, 0.4, 5.0]  # before, on and between knots, after
    for state in _states(model, rng, 5, 1.0):
        for t in times:
            assert back.action(t, state).tobytes() == policy.action(t, state).tobytes()
            assert back.action(t).tobytes() == policy.action(t).tobytes()
    np.testing.assert_array_equal(back.actions(np.array(times)), policy.actions(np.array(times)))


@pytest.mark.parametrize("kind", list(shared.Interpolation))
@pytest.mark.parametrize("nodes", [0, 1, 2, 5])
def test_a_spline_policy_survives_its_message_bit_for_bit(kind, nodes):
    rng = np.random.default_rng(nodes)
    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    policy = shared.SplinePolicy(0.1 * np.arange(nodes), rng.uniform(-3, 3, (nodes, 2)), kind,
                                 lo, hi)
    back = messages.policy_from_message(policy_message(policy))
    assert back.kind == "spline" and not back.uses_state and (back.iteration, back.published) == (
        0, 0.0)
    for t in (-1.0, 0.0, 0.05, 0.1, 0.27, 0.4, 9.0):
        assert back.action(t).tobytes() == policy.action(t).tobytes()
        assert back.action(t, np.zeros(4)).tobytes() == policy.action(t).tobytes()  # ignored


def test_the_fast_policy_bytes_are_the_plain_message():
    _, policy = _arm_feedback_policy()
    plain = pb.Policy(
        kind=pb.Policy.FEEDBACK, interpolation=pb.Policy.CUBIC,
        node_times=messages.tensor(policy.nominal.times),
        node_values=messages.tensor(policy.nominal.values),
        ctrl_lower=messages.tensor(policy.lower), ctrl_upper=messages.tensor(policy.upper),
        knot_times=messages.tensor(policy.times), qpos=messages.tensor(policy.qpos),
        qvel=messages.tensor(policy.qvel), act=messages.tensor(policy.act),
        gains=messages.tensor(policy.gains),
        layout=pb.JointLayout(nq=6, nv=5, quaternion_qpos=[0], quaternion_dof=[0]),
        feedback_scale=1.0, iteration=3, published=2.5)
    assert pb.Policy.FromString(messages.policy_bytes(policy, 3, 2.5)) == plain


def test_a_state_in_any_form_gives_the_same_action():
    model, policy = _arm_feedback_policy()
    published = shared.PublishedPolicy(policy, 1, 1.0)
    state = _states(model, np.random.default_rng(5), 1, 0.5)[0]
    data = mujoco.MjData(model)
    state.to_data(data)
    expected = policy.action(0.35, state)
    forms = [state, data, {"qpos": state.qpos, "qvel": state.qvel, "act": state.act},
             np.concatenate([state.qpos, state.qvel, state.act]),
             {"qpos": list(state.qpos), "qvel": list(state.qvel), "act": list(state.act)}]
    for form in forms:
        assert published.action(0.35, form).tobytes() == expected.tobytes()
    with pytest.raises(ValueError, match=r"state: expected 12 values \(qpos, qvel, act\), got 11"):
        published.action(0.35, np.zeros(11))
    with pytest.raises(ValueError, match=r"state\.qvel: expected 5 values, got 4"):
        published.action(0.35, {"qpos": state.qpos, "qvel": np.zeros(4), "act": state.act})
    assert published.age(now=3.5) == 2.5


@pytest.mark.parametrize("change,text", [
    (lambda m: setattr(m, "kind", 7), "Policy.kind: unknown value 7"),
    (lambda m: setattr(m, "interpolation", 5), "Policy.interpolation: unknown value 5"),
    (lambda m: m.ctrl_upper.data.append(1.0),
     r"Policy.ctrl_upper: expected shape \(3,\), got 4 values"),
    (lambda m: m.node_values.data.append(1.0), r"Policy.node_values: expected shape \(5, 3\)"),
    (lambda m: m.knot_times.data.append(9.0), "Policy.knot_times: expected T >= 2 knots"),
    (lambda m: m.gains.shape.__setitem__(0, 4), r"Policy.gains: expected shape \(5, 3, 11\)"),
    (lambda m: m.qvel.data.pop(), r"Policy.qvel: expected shape \(6, 5\)"),
    (lambda m: m.layout.quaternion_qpos.append(2), "joint layout: 2 quaternions but 1"),
])
def test_a_message_that_does_not_describe_a_policy_is_refused(change, text):
    _, policy = _arm_feedback_policy()
    message = policy_message(policy)
    change(message)
    with pytest.raises(ValueError, match=text):
        messages.policy_from_message(message)


def test_a_policy_without_a_message_says_so():
    with pytest.raises(NotImplementedError, match="a object has no recede.v1.Policy message"):
        messages.policy_bytes(object())


@pytest.mark.parametrize("planner", list(PLANNERS))
def test_every_planners_policy_in_process_on_the_arm(planner):
    # The arm has a ball joint and an activation: the message carries both, the client's action
    # is the engine's GetAction bit for bit.
    agent = Agent(make_task(ARM_XML, ArmTask), planner=planner, settings=small(planner), nthread=0)
    try:
        agent.planner_step(3)
        policy = messages.policy_from_message(policy_message(agent.planner.policy))
        assert policy.kind == ("feedback" if planner == "ilqg" else "spline")
        rng = np.random.default_rng(6)
        for state in _states(agent.model, rng, 4, 0.6):
            state = agent.set_state(qpos=state.qpos, qvel=state.qvel, act=state.act)
            for t in state.time + np.array([-0.5, 0.0, 0.013, 0.1, 0.5]):
                assert policy.action(t, state).tobytes() == agent.get_action(time=t).tobytes()
    finally:
        agent.close()


# -- over gRPC and Zenoh --------------------------------------------------------------------


@pytest.fixture(scope="module")
def served():
    """An in-process server on loopback gRPC, streaming over Zenoh on a free loopback port."""
    port = free_loopback_port()
    server = create_server(zenoh_config=loopback_config(listen=[f"tcp/127.0.0.1:{port}"]),
                           server_id="policy", nthread=1)
    streams = Streams(f"tcp/127.0.0.1:{port}", server="policy")
    yield server, streams
    streams.close()
    server.stop(grace=None)


TASKS = {
    # A free joint: the feedback difference goes through the quaternion.
    "quadrotor": {},
    "particle": {},
}


def _away(agent: RemoteAgent, task: str, rng) -> list[dict]:
    """States away from the nominal: positions (rotations too), velocities."""
    state = agent.get_state()
    out = []
    for k in range(3):
        qpos = state.qpos.copy()
        if task == "quadrotor":
            qpos[:3] += rng.normal(size=3) * 0.2
            qpos[3:7] = quat.mul(qpos[3:7], quat.from_axis_angle(
                np.array([0.6, 0.0, 0.8]), 0.4 * (k + 1)))
        else:
            qpos += rng.normal(size=qpos.shape) * 0.05
        out.append({"time": state.time + 0.01 * k, "qpos": qpos,
                    "qvel": rng.normal(size=state.qvel.shape)})
    return out


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, atol=ACTION_TOL, rtol=0)


def _check_against_get_action(agent: RemoteAgent, policy: PublishedPolicy,
                              previous: PublishedPolicy,
                              states: list[dict]) -> None:
    nodes = policy.policy.times  # spline nodes, or feedback knots
    for fields in states:
        state = agent.set_state(**fields)
        times = [nodes[0] - 0.5, nodes[0], 0.5 * (nodes[0] + nodes[1]), nodes[-1] - 1e-3,
                 nodes[-1], nodes[-1] + 2.0]
        for t in times:
            _same(policy.action(t, state), agent.get_action(time=t))
            _same(policy.action(t), agent.get_action(time=t, nominal_action=True))
            _same(previous.action(t, state), agent.get_action(time=t, use_previous_policy=True))
            _same(previous.action(t), agent.get_action(time=t, nominal_action=True,
                                                       use_previous_policy=True))
        _same(policy.action(state.time, state), agent.get_action())  # the state's time


@pytest.mark.parametrize("task", list(TASKS))
@pytest.mark.parametrize("planner", list(PLANNERS))
def test_the_clients_policy_is_the_servers_get_action(served, task, planner):
    server, streams = served
    with RemoteAgent(task, server_address=f"127.0.0.1:{server.port}", planner=planner,
                     settings={**small(planner), **TASKS[task]}) as agent:
        # Before any iteration: the initial plan, never published by an iteration.
        initial = agent.get_policy()
        assert (initial.iteration, initial.published) == (0, 0.0)
        _same(initial.action(agent.get_state().time, agent.get_state()), agent.get_action())
        publisher = server.streams.streams(agent.agent_id)._pub["policy"]
        subscription = streams.subscribe(agent.agent_id, "policy")
        _wait(lambda: publisher.matching_status.matching, "the policy subscriber")
        states = _away(agent, task, np.random.default_rng(7))
        agent.set_state(**states[1])  # from a state off the task's rest, plans vary in time
        before = time.time()
        stats = agent.planner_step(3)
        policy, previous = agent.get_policy(), agent.get_policy(use_previous_policy=True)
        assert policy.kind == ("feedback" if planner == "ilqg" else "spline")
        nodes = policy.policy.times
        assert np.ptp(policy.actions(np.linspace(nodes[0], nodes[-1], 9)), axis=0).max() > 0.01
        assert policy.iteration == stats.iterations == 3  # each of these iterations published
        assert previous.iteration == 2
        assert before <= previous.published <= policy.published <= time.time()
        streamed = subscription.get(timeout=DEADLINE)
        while streamed.iteration < policy.iteration:  # latest value: earlier ones may arrive
            streamed = subscription.get(timeout=DEADLINE)
        assert streamed.iteration == policy.iteration and streamed.kind == policy.kind
        assert abs(streamed.published - policy.published) < 1.0  # each adapter stamps its own
        _check_against_get_action(agent, policy, previous, states)
        # The streamed policy is the same policy: the same actions.
        for fields in states:
            state = agent.set_state(**fields)
            for t in (state.time - 1.0, state.time, state.time + 0.07, state.time + 3.0):
                _same(streamed.action(t, state), agent.get_action(time=t))
        subscription.close()


@pytest.mark.parametrize("planner", list(PLANNERS))
def test_set_state_returns_get_actions_action_in_one_round_trip(served, planner):
    server, _ = served
    with RemoteAgent("quadrotor", server_address=f"127.0.0.1:{server.port}", planner=planner,
                     settings=small(planner)) as agent:
        away = _away(agent, "quadrotor", np.random.default_rng(8))
        for iterations in (0, 2):  # the initial plan, then a planned one
            if iterations:
                agent.set_state(**away[0])
                agent.planner_step(iterations)
            for fields in away:
                state, action = agent.set_state(**fields, return_action=True)
                assert isinstance(state, State) and action.shape == (4,)
                _same(action, agent.get_action())
                if iterations:  # a plan that changed: an action from another would differ
                    assert np.abs(action - agent.get_action(use_previous_policy=True)).max() > 1e-6
                    assert np.abs(action - agent.get_action(time=state.time + 0.05)).max() > 1e-6
                np.testing.assert_array_equal(state.qpos, agent.get_state().qpos)
        assert isinstance(agent.set_state(time=1.0), State)  # without the option: the state


def test_get_policy_of_an_unknown_agent(served):
    server, _ = served
    with RemoteAgent("particle", server_address=f"127.0.0.1:{server.port}") as agent:
        with pytest.raises(AgentError) as error:
            agent._call("GetPolicy", pb.GetPolicyRequest(agent_id="nope-1"))
    assert error.value.code == grpc.StatusCode.NOT_FOUND and agent.agent_id in error.value.details


def test_get_policy_while_planning_in_the_background(served):
    # Policies fetched while iterations publish: never older than one fetched before, never
    # ahead of the planner, each stamped when it was published, and fetched promptly.
    server, _ = served
    with RemoteAgent("cartpole", server_address=f"127.0.0.1:{server.port}", planner="ilqg",
                     settings={"agent_horizon": 0.3}) as agent:
        agent.start_planning()
        try:
            fetched, slowest = [], 0.0
            while len(fetched) < 40 or fetched[-1].iteration < 5:
                t0 = time.perf_counter()
                fetched.append(agent.get_policy())
                slowest = max(slowest, time.perf_counter() - t0)
                assert len(fetched) < 5000, "no iterations"
            stats = agent.planner_stats()
        finally:
            agent.stop_planning()
    iterations = [p.iteration for p in fetched]
    assert iterations == sorted(iterations) and iterations[-1] <= stats.iterations
    published = [p.published for p in fetched if p.iteration]
    assert published == sorted(published) and published[-1] <= time.time()
    assert slowest < 0.5  # GetPolicy waits for nothing


def test_the_planner_stamps_each_policy_as_it_publishes_it():
    # One immutable record: a reader gets a policy and its provenance together, with no wait
    # and no matching of policies to iterations afterwards.
    with Agent(make_task(point_xml()), nthread=0) as agent:
        initial = agent.stamped_policy()
        assert (initial.iteration, initial.published) == (0, 0.0)  # no iteration made it
        before = time.time()
        stats = agent.planner_step()
        stamped = agent.stamped_policy()
        assert stamped.policy is agent.planner.policy
        assert stamped.iteration == stats.iteration == 1
        assert before <= stamped.published <= time.time()
        assert agent.stamped_policy(previous=True) is initial
        agent.planner_step()
        assert agent.stamped_policy(previous=True) is stamped
        assert agent.stamped_policy().iteration == 2
        agent.reset()  # the plan starts over: its policy is unpublished again
        assert (agent.stamped_policy().iteration, agent.stamped_policy().published) == (0, 0.0)


def test_recede_watch_summarises_the_policy_stream():
    # `recede watch` shows a policy sample's iteration, kind, size and age.
    from recede.client.watch import summary

    with Agent(make_task(point_xml()), nthread=0) as agent:
        agent.planner_step(2)
        published = shared.PublishedPolicy(agent.planner.policy, iteration=2,
                                           published=time.time() - 0.25)
        text = summary("policy", published)
        assert text.startswith("iter 2  spline, 2 action(s)  ") and text.endswith(" ms old")
        assert 240.0 <= float(text.split()[-3]) < 10_000.0
        unplanned = summary("policy", shared.PublishedPolicy(agent.planner.policy))
        assert unplanned == "iter 0  spline, 2 action(s)"


def test_get_policy_sends_the_engine_serialisation_as_it_is(served):
    # One serialisation from the planner's arrays to the wire: the bytes a client receives are
    # the adapter's (no parse and re-serialisation by gRPC's generated serializer).
    from recede.server.rpc import convert

    server, _ = served
    with RemoteAgent("particle", server_address=f"127.0.0.1:{server.port}") as agent:
        agent.planner_step(2)
        raw = agent._channel.unary_unary("/recede.v1.Agent/GetPolicy")(
            pb.GetPolicyRequest(agent_id=agent.agent_id).SerializeToString(), timeout=30)
        stamped = server.service.agent(agent.agent_id).stamped_policy()
        assert raw == convert.policy_response(stamped)
        assert pb.GetPolicyResponse.FromString(raw).policy.iteration == 2
