"""The ``Control`` call: a plant's states in and the agent's policies out, on one gRPC stream.

A server in this process on loopback (``create_server``, 4 RPC workers: at most 2 Control
calls), its agents reached through ``recede.client.RemoteAgent``; every wait has a deadline
and waits for a condition.
"""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from conftest import wait_until

from recede.client import AgentError, RemoteAgent
from recede.server.engine.registry import load_task
from recede.server.tools.demo import run_closed_loop
from recede.server.tools.plants.control_plant import ControlPlant
from recede.server.tools.serve import create_server
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

DEADLINE = 30.0  # s: a hang guard for a loaded 2-core machine, not a speed requirement
WORKERS = 4      # the server's RPC workers: it allows half as many Control calls


@pytest.fixture(scope="module")
def address():
    server = create_server("127.0.0.1", 0, workers=WORKERS, max_agents=4)
    yield f"127.0.0.1:{server.port}"
    server.stop(grace=None)


@pytest.fixture
def particle(address):
    with RemoteAgent("particle", server_address=address, seed=0) as agent:
        yield agent


def _failure(stream) -> AgentError:
    """The error a Control call ended with (it must end with one, within the deadline)."""
    def failed():
        try:
            stream.newest()
        except AgentError as e:
            return e
        return None

    wait_until(failed, DEADLINE, "the call to fail")
    return failed()


def test_states_go_in_and_each_new_policy_comes_out(particle):
    particle.start_planning()
    with particle.control() as stream:
        first, _ = stream.wait(DEADLINE)  # the current policy, at once
        for k in range(1, 51):
            stream.send(time=0.01 * k, qpos=[0.1, -0.05], qvel=[0.0, 0.0])
        # Each state is set as SetState sets it: the agent's state is the last one sent.
        wait_until(lambda: particle.get_state().time == pytest.approx(0.5), DEADLINE,
                   "the last state set")
        np.testing.assert_allclose(particle.get_state().qpos, [0.1, -0.05])
        # New policies arrive without being asked for, newer each time, each with the agent's
        # state when it was sent: soon one planned after the last state came.
        wait_until(lambda: stream.newest()[0].iteration > first.iteration + 2
                   and stream.newest()[1].time == pytest.approx(0.5), DEADLINE,
                   "a newer policy sent after the last state")
        policy, state = stream.newest()
        assert policy.published > 0 and state.time == pytest.approx(0.5)
        assert np.shape(policy.action(state.time)) == (2,)
        assert stream.sent == 50 and stream.received >= 2
    particle.stop_planning()


def test_the_first_request_names_the_agent_and_later_ones_keep_to_it(address, particle):
    channel = grpc.insecure_channel(address)
    stub = agent_pb2_grpc.AgentStub(channel)
    try:
        with pytest.raises(grpc.RpcError) as unknown:
            list(stub.Control(iter([pb.ControlRequest(agent_id="nobody")]), timeout=DEADLINE))
        assert unknown.value.code() == grpc.StatusCode.NOT_FOUND
        assert "agent 'nobody' not found" in unknown.value.details()
        requests = [pb.ControlRequest(agent_id=particle.agent_id),
                    pb.ControlRequest(agent_id="another")]
        with pytest.raises(grpc.RpcError) as switched:
            list(stub.Control(iter(requests), timeout=DEADLINE))
        assert switched.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert f"stays with its first agent '{particle.agent_id}'" in switched.value.details()
        # A client that closes its side at once gets the current policy and an OK end.
        (response,) = stub.Control(iter([pb.ControlRequest(agent_id=particle.agent_id)]),
                                   timeout=DEADLINE)
        assert response.policy.ctrl_upper and response.state.HasField("time")
    finally:
        channel.close()


def test_a_bad_state_ends_the_call_naming_the_field_and_changes_nothing(particle):
    before = particle.get_state()
    with particle.control() as stream:
        stream.wait(DEADLINE)
        stream.send(time=1.0, qpos=[1.0, 2.0, 3.0])
        error = _failure(stream)
    assert error.code == grpc.StatusCode.INVALID_ARGUMENT and "qpos" in str(error), error
    after = particle.get_state()  # the server kept the agent and its state
    assert after.time == before.time and np.array_equal(after.qpos, before.qpos)


def test_closing_the_agent_ends_its_calls_with_not_found(address):
    agent = RemoteAgent("particle", server_address=address)
    other = RemoteAgent(agent_id=agent.agent_id, server_address=address)  # attached: a plant
    stream = other.control()
    stream.wait(DEADLINE)
    agent.close()  # it created the agent: closes it on the server (and its own channel)
    error = _failure(stream)
    assert error.code == grpc.StatusCode.NOT_FOUND and agent.agent_id in str(error)
    stream.close()
    other.close()


def test_calls_are_bounded_to_half_the_workers_and_come_back_when_closed(particle):
    for _ in range(2):  # twice: every call that ended gave its place back
        streams = [particle.control() for _ in range(WORKERS // 2)]
        for stream in streams:
            stream.wait(DEADLINE)
        extra = particle.control()
        error = _failure(extra)
        assert error.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert f"({WORKERS // 2}: half its RPC workers)" in str(error), error
        extra.close()
        for stream in streams:
            stream.close()
    particle.get_state()  # other calls are served throughout


def test_a_control_plant_sends_every_physics_step_and_waits_for_nothing(particle):
    task = load_task("particle")
    plant = ControlPlant(particle, task, realtime=True)
    try:
        result = run_closed_loop(plant, 2.5)
    finally:
        plant.close()
    steps = len(result.log.time) - 1
    traffic = plant.traffic()
    # One SetState at the start (the plant's first state), then only the stream: a state after
    # every physics step (one per control step here), no call waited on.
    assert traffic["round_trips"] == 1 and traffic["states_sent"] == 1 + steps, traffic
    assert plant._control.sent == steps and plant._control.received > 1
    assert result.success is not None and result.success.success, result.success
    age = plant.plan_age()[0]
    assert age is not None and 0 <= age < DEADLINE
