"""Bounded work (issue 13): limits, deadlines, cancellation, closing, shutdown, planning failure.

Each trigger is a request a careless or hostile client can send. The answer must be a precise
status in bounded time, and afterwards the server must not still be working on it.
"""

from __future__ import annotations

import signal
import threading
import time

import grpc
import pytest
from conftest import wait_until

from recede.client import start_server
from recede.server.engine.limits import (
    MAX_ITERATIONS_PER_CALL,
    MAX_ROLLOUT_STEPS,
    MAX_STEPS_PER_CALL,
)
from recede.server.tools.serve import create_server
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

TIMEOUT = 30.0  # a hang guard per call
# How long after its deadline, or after CloseAgent, a request may still run: one iteration of a
# small task is milliseconds, so a second is generous and still proves the work stopped.
STOP_S = 1.0
SHUTDOWN_S = 5.0  # SIGTERM to exit, whatever runs (the bound)


@pytest.fixture(scope="module")
def server():
    srv = create_server("127.0.0.1", 0, workers=8, max_agents=8, nthread=1)
    yield srv
    srv.stop(grace=None)


@pytest.fixture(scope="module")
def stub(server):
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    grpc.channel_ready_future(channel).result(timeout=TIMEOUT)
    yield agent_pb2_grpc.AgentStub(channel)
    channel.close()


@pytest.fixture
def agent_id(stub):
    agent_id = stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole"),
                                timeout=TIMEOUT).agent_id
    yield agent_id
    try:
        stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)
    except grpc.RpcError as e:  # the test closed it
        assert e.code() == grpc.StatusCode.NOT_FOUND


def _error(call, request, timeout=TIMEOUT) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        call(request, timeout=timeout)
    return e.value


def _iterations(stub, agent_id) -> int:
    return stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent_id),
                                timeout=TIMEOUT).stats.iterations


def _still(read, settle: float = 0.3) -> bool:
    """Whether ``read()`` stops changing within STOP_S (two equal reads ``settle`` apart)."""
    deadline = time.monotonic() + STOP_S + settle
    before = read()
    while time.monotonic() < deadline:
        time.sleep(settle)
        now = read()
        if now == before:
            return True
        before = now
    return False


# -- per-request bounds ---------------------------------------------------------------------------

@pytest.mark.parametrize("call,request_of,field,bound", [
    ("PlannerStep", lambda a: pb.PlannerStepRequest(agent_id=a, iterations=4294967295),
     "iterations", MAX_ITERATIONS_PER_CALL),
    ("Step", lambda a: pb.StepRequest(agent_id=a, steps=4294967295), "steps",
     MAX_STEPS_PER_CALL),
])
def test_huge_counts_are_out_of_range(stub, agent_id, call, request_of, field, bound):
    t0 = time.monotonic()
    e = _error(getattr(stub, call), request_of(agent_id))
    assert e.code() == grpc.StatusCode.OUT_OF_RANGE
    assert f"{field}: at most {bound} in one call, got 4294967295" in e.details()
    assert time.monotonic() - t0 < STOP_S
    assert _iterations(stub, agent_id) == 0  # nothing ran


@pytest.mark.parametrize("request_of,code,texts", [
    (lambda a: pb.SetStateRequest(agent_id=a, state=pb.State(time=1e17)),
     grpc.StatusCode.OUT_OF_RANGE, ("time: must lie within +-1e+09 s", "1e+17")),
    (lambda a: pb.SetStateRequest(agent_id=a, state=pb.State(time=-1e300)),
     grpc.StatusCode.OUT_OF_RANGE, ("time: must lie within",)),
    (lambda a: pb.GetActionRequest(agent_id=a, averaging_duration=1.7976931348623157e308),
     grpc.StatusCode.OUT_OF_RANGE, ("averaging_duration: at most",)),
    (lambda a: pb.GetActionRequest(agent_id=a, time=1e17),
     grpc.StatusCode.OUT_OF_RANGE, ("time: must lie within",)),
    (lambda a: pb.SetCostWeightsRequest(agent_id=a, cost_weights={"Vertical": 1e308}),
     grpc.StatusCode.OUT_OF_RANGE, ("weight of cost term 'Vertical' must be <= 1e+12",)),
    (lambda a: pb.PlannerStepRequest(agent_id=a, deadline_seconds=1e9),
     grpc.StatusCode.OUT_OF_RANGE, ("deadline_seconds: at most 600 s",)),
])
def test_finite_but_absurd_values_are_refused(stub, agent_id, request_of, code, texts):
    request = request_of(agent_id)
    call = getattr(stub, type(request).__name__.removesuffix("Request"))
    before = stub.GetState(pb.GetStateRequest(agent_id=agent_id), timeout=TIMEOUT).state
    e = _error(call, request)
    assert e.code() == code, e.details()
    for text in texts:
        assert text in e.details(), e.details()
    after = stub.GetState(pb.GetStateRequest(agent_id=agent_id), timeout=TIMEOUT).state
    assert after == before  # a rejected call changes nothing
    stub.PlannerStep(pb.PlannerStepRequest(agent_id=agent_id), timeout=TIMEOUT)


def _settings(**values) -> dict:
    return {name: pb.Values(values=list(v) if isinstance(v, tuple) else [v])
            for name, v in values.items()}


@pytest.mark.parametrize("planner,settings,code,texts", [
    # 4096 x 512 knots: one iteration took 46 s before the bound.
    ("sampling", _settings(sampling_trajectories=4096, agent_horizon=5.11,
                           sampling_spline_points=512),
     grpc.StatusCode.OUT_OF_RANGE, ("4096 candidates x 512 knots", f"at most {MAX_ROLLOUT_STEPS}")),
    ("sampling", _settings(ilqg_num_rollouts=5), grpc.StatusCode.INVALID_ARGUMENT,
     ("'ilqg_num_rollouts' belongs to the 'ilqg_*' settings", "the planner is 'sampling'")),
    ("ilqg", _settings(ilqg_fd_epsilon=1e308), grpc.StatusCode.OUT_OF_RANGE,
     ("'ilqg_fd_epsilon' must be <= 1.0",)),
    ("ilqg", _settings(ilqg_derivative_skip=1e18), grpc.StatusCode.OUT_OF_RANGE,
     ("'ilqg_derivative_skip' must be <= 511",)),
    ("sampling", _settings(agent_timestep=1e300), grpc.StatusCode.OUT_OF_RANGE,
     ("'agent_timestep' must be <= 1.0",)),
])
def test_configurations_beyond_the_bounds_are_refused(stub, agent_id, planner, settings, code,
                                                      texts):
    e = _error(stub.SetPlanner, pb.SetPlannerRequest(agent_id=agent_id, planner=planner,
                                                     settings=settings))
    assert e.code() == code, e.details()
    for text in texts:
        assert text in e.details(), e.details()
    e = _error(stub.CreateAgent, pb.CreateAgentRequest(task_id="cartpole", planner=planner,
                                                       settings=settings))
    assert e.code() == code, e.details()
    # The agent kept its planner and plans as before.
    info = stub.GetPlannerSettings(pb.GetPlannerSettingsRequest(agent_id=agent_id),
                                   timeout=TIMEOUT)
    assert info.planner == "sampling"
    stub.PlannerStep(pb.PlannerStepRequest(agent_id=agent_id), timeout=TIMEOUT)


# -- deadlines, cancellation and closing ----------------------------------------------------------

def test_planning_stops_at_the_client_deadline(stub, agent_id):
    e = _error(stub.PlannerStep, pb.PlannerStepRequest(
        agent_id=agent_id, iterations=MAX_ITERATIONS_PER_CALL), timeout=0.5)
    assert e.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert _still(lambda: _iterations(stub, agent_id)), "still planning after the deadline"
    assert 0 < _iterations(stub, agent_id) < MAX_ITERATIONS_PER_CALL
    t0 = time.monotonic()  # the agent is free again at once
    stub.PlannerStep(pb.PlannerStepRequest(agent_id=agent_id), timeout=TIMEOUT)
    assert time.monotonic() - t0 < STOP_S


def test_stepping_stops_at_the_client_deadline(stub, agent_id):
    e = _error(stub.Step, pb.StepRequest(agent_id=agent_id, steps=MAX_STEPS_PER_CALL),
               timeout=0.5)
    assert e.code() == grpc.StatusCode.DEADLINE_EXCEEDED

    def sim_time():
        return stub.GetState(pb.GetStateRequest(agent_id=agent_id), timeout=TIMEOUT).state.time

    assert _still(sim_time), "still stepping after the deadline"
    assert sim_time() > 0.0


def test_planning_stops_when_the_client_cancels(stub, agent_id):
    future = stub.PlannerStep.future(pb.PlannerStepRequest(
        agent_id=agent_id, iterations=MAX_ITERATIONS_PER_CALL), timeout=TIMEOUT)
    wait_until(lambda: _iterations(stub, agent_id) > 0, TIMEOUT, "a first iteration")
    future.cancel()
    assert _still(lambda: _iterations(stub, agent_id)), "still planning after the cancel"


@pytest.mark.parametrize("request_of", [
    lambda a: pb.PlannerStepRequest(agent_id=a, deadline_seconds=3.0),
    lambda a: pb.PlannerStepRequest(agent_id=a, iterations=MAX_ITERATIONS_PER_CALL),
    lambda a: pb.StepRequest(agent_id=a, steps=MAX_STEPS_PER_CALL),
])
def test_close_agent_interrupts_running_work(stub, server, agent_id, request_of):
    request = request_of(agent_id)
    call = getattr(stub, type(request).__name__.removesuffix("Request"))
    future = call.future(request, timeout=TIMEOUT)
    agent = server.service.agent(agent_id)
    wait_until(lambda: agent.sequence > 1 or agent.stats is not None, TIMEOUT, "work started")
    t0 = time.monotonic()
    stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)
    assert time.monotonic() - t0 < STOP_S
    with pytest.raises(grpc.RpcError) as e:
        future.result(timeout=STOP_S)
    assert e.value.code() == grpc.StatusCode.CANCELLED
    assert "the agent was closed" in e.value.details()


def test_sigterm_ends_the_server_within_bounds_whatever_runs():
    process, address = start_server("--no-zenoh")
    channel = grpc.insecure_channel(address)
    try:
        stub = agent_pb2_grpc.AgentStub(channel)
        ids = [stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole"),
                                timeout=TIMEOUT).agent_id for _ in range(3)]
        calls = [
            stub.PlannerStep.future(pb.PlannerStepRequest(agent_id=ids[0], deadline_seconds=600),
                                    timeout=TIMEOUT),
            stub.Step.future(pb.StepRequest(agent_id=ids[1], steps=MAX_STEPS_PER_CALL),
                             timeout=TIMEOUT),
        ]
        stub.StartPlanning(pb.StartPlanningRequest(agent_id=ids[2]), timeout=TIMEOUT)
        time.sleep(0.5)
        t0 = time.monotonic()
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=SHUTDOWN_S + 5)
        took = time.monotonic() - t0
        assert took < SHUTDOWN_S, f"exit took {took:.1f} s"
        for call in calls:
            call.cancel()
    finally:
        channel.close()
        if process.poll() is None:
            process.kill()
            process.wait()


# -- background planning that fails ---------------------------------------------------------------

def test_a_failing_background_iteration_is_reported_and_planning_stops(stub, server, agent_id,
                                                                        monkeypatch, caplog):
    agent = server.service.agent(agent_id)
    failed = threading.Event()

    def broken(state, config):
        failed.set()
        raise RuntimeError("residual exploded")

    monkeypatch.setattr(agent.planner, "optimize", broken)
    assert stub.StartPlanning(pb.StartPlanningRequest(agent_id=agent_id),
                              timeout=TIMEOUT).previous_error == ""
    assert failed.wait(TIMEOUT)
    wait_until(lambda: not agent.planning, TIMEOUT, "planning to stop")
    stats = stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent_id),
                                 timeout=TIMEOUT).stats
    assert stats.planning_error == "RuntimeError: residual exploded"
    listed = {a.agent_id: a for a in stub.ListAgents(pb.ListAgentsRequest(),
                                                     timeout=TIMEOUT).agents}
    assert not listed[agent_id].planning
    assert caplog.text.count("background planning stopped: an iteration failed") == 1
    # Starting again says what stopped the last run, and clears it.
    monkeypatch.undo()
    again = stub.StartPlanning(pb.StartPlanningRequest(agent_id=agent_id), timeout=TIMEOUT)
    assert again.previous_error == "RuntimeError: residual exploded"
    wait_until(lambda: _iterations(stub, agent_id) > 0, TIMEOUT, "planning again")
    stats = stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent_id),
                                 timeout=TIMEOUT).stats
    assert stats.planning_error == ""
    stub.StopPlanning(pb.StopPlanningRequest(agent_id=agent_id), timeout=TIMEOUT)


# -- lifecycle races ------------------------------------------------------------------------------

def test_concurrent_creations_never_exceed_max_agents():
    srv = create_server("127.0.0.1", 0, workers=8, max_agents=2, nthread=1)
    channel = grpc.insecure_channel(f"127.0.0.1:{srv.port}")
    try:
        stub = agent_pb2_grpc.AgentStub(channel)
        start = threading.Barrier(8)
        outcomes: list[object] = []

        def create() -> None:
            start.wait()
            try:
                outcomes.append(stub.CreateAgent(pb.CreateAgentRequest(task_id="particle"),
                                                 timeout=TIMEOUT).agent_id)
            except grpc.RpcError as e:
                outcomes.append(e.code())

        threads = [threading.Thread(target=create) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(TIMEOUT)
        created = [o for o in outcomes if isinstance(o, str)]
        assert len(created) == 2, outcomes
        assert outcomes.count(grpc.StatusCode.RESOURCE_EXHAUSTED) == 6
        listed = {a.agent_id for a in stub.ListAgents(pb.ListAgentsRequest(),
                                                      timeout=TIMEOUT).agents}
        assert listed == set(created)
    finally:
        channel.close()
        srv.stop(grace=None)


def test_a_creation_whose_client_left_leaves_no_agent(server, stub):
    # Deadlines shorter than building an agent: each client gives up mid-creation; the server
    # must not keep an agent nobody holds.
    before = {a.agent_id for a in stub.ListAgents(pb.ListAgentsRequest(),
                                                  timeout=TIMEOUT).agents}
    got = []
    for timeout in (0.001, 0.005, 0.01, 0.02, 0.05):
        try:
            got.append(stub.CreateAgent(pb.CreateAgentRequest(task_id="humanoid_stand"),
                                        timeout=timeout).agent_id)
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert len(got) < 5, "every creation beat its deadline: the test proves nothing"

    def held():
        return {a.agent_id for a in stub.ListAgents(pb.ListAgentsRequest(),
                                                    timeout=TIMEOUT).agents} - before

    # Abandoned creations may still be building (one task import at a time): wait for them all
    # to finish, then no agent but the delivered ones may be left.
    wait_until(lambda: server.service._creating == 0 and held() == set(got), TIMEOUT,
               "the abandoned creations to finish and their agents to go")
    for agent_id in got:
        stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)
