"""The gRPC agent server on loopback: RPCs, error codes, health and many agents."""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Callable

import grpc
import numpy as np
import pytest
from conftest import wait_until
from grpc_health.v1 import health_pb2, health_pb2_grpc
from test_user_tasks import SLIDER_XML

from recede.protocol.messages import array
from recede.server.rpc.service import SerializedResponses
from recede.server.tools.serve import SERVICE_NAME, create_server
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

TIMEOUT = 30.0  # seconds per call: generous for a loaded CI machine, never infinite
WAIT_S = 60.0  # deadline of a wait on a condition: a hang guard, not a speed requirement
SOAK_LOOPS = 100  # loops every thread of the concurrency soak completes before it stops


@pytest.fixture(scope="module")
def server():
    srv = create_server("127.0.0.1", 0, workers=8, max_agents=4)
    yield srv
    srv.stop(grace=None)


@pytest.fixture(scope="module")
def stub(server):
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    grpc.channel_ready_future(channel).result(timeout=TIMEOUT)
    yield agent_pb2_grpc.AgentStub(channel)
    channel.close()


@pytest.fixture
def cartpole(stub):
    response = stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole", seed=1), timeout=TIMEOUT)
    yield response
    stub.CloseAgent(pb.CloseAgentRequest(agent_id=response.agent_id), timeout=TIMEOUT)


def _code(call, *args):
    with pytest.raises(grpc.RpcError) as e:
        call(*args, timeout=TIMEOUT)
    return e.value.code(), e.value.details()


def test_create_agent_describes_the_task(cartpole):
    assert cartpole.task_id == "cartpole" and cartpole.planner == "sampling"
    assert (cartpole.model.nq, cartpole.model.nv, cartpole.model.nu) == (2, 2, 1)
    assert [t.name for t in cartpole.cost_terms] == ["Vertical", "Centered", "Velocity", "Control"]
    assert cartpole.parameters[0].name == "Goal" and cartpole.parameters[0].upper == 1.5
    np.testing.assert_array_equal(array(cartpole.model.ctrl_range), [[-1.0, 1.0]])
    assert list(cartpole.modes) == ["default_mode"]


def test_state_plan_action_step(stub, cartpole):
    agent = cartpole.agent_id
    state = stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(
        qpos=[0.1, 3.0], qvel=[0.0, 0.0])), timeout=TIMEOUT).state
    assert list(state.qpos) == [0.1, 3.0] and state.time == 0.0
    stats = stub.PlannerStep(pb.PlannerStepRequest(agent_id=agent, iterations=3),
                             timeout=TIMEOUT).stats
    assert stats.iterations == 3 and np.isfinite(stats.best_return)
    action = stub.GetAction(pb.GetActionRequest(agent_id=agent), timeout=TIMEOUT).action
    assert len(action) == 1 and -1.0 <= action[0] <= 1.0
    stepped = stub.Step(pb.StepRequest(agent_id=agent, steps=3), timeout=TIMEOUT).state
    assert stepped.time == pytest.approx(3 * 0.002)
    traj = stub.GetBestTrajectory(pb.GetBestTrajectoryRequest(agent_id=agent), timeout=TIMEOUT)
    T = cartpole.model.horizon_steps
    assert traj.steps == T and array(traj.states).shape == (T, 4)
    assert array(traj.actions).shape == (T - 1, 1)
    reset = stub.Reset(pb.ResetRequest(agent_id=agent), timeout=TIMEOUT).state
    assert list(reset.qpos) == pytest.approx([0.0, np.pi])


def test_weights_parameters_modes_residuals(stub, cartpole):
    agent = cartpole.agent_id
    stub.SetTaskParameters(pb.SetTaskParametersRequest(agent_id=agent, parameters={
        "Goal": pb.TaskParameterValue(numeric=1.0)}), timeout=TIMEOUT)
    got = stub.GetTaskParameters(pb.GetTaskParametersRequest(agent_id=agent), timeout=TIMEOUT)
    assert got.parameters["Goal"].numeric == 1.0
    stub.SetCostWeights(pb.SetCostWeightsRequest(agent_id=agent, cost_weights={"control": 2.0}),
                        timeout=TIMEOUT)
    costs = stub.GetCostValuesAndWeights(pb.GetCostValuesAndWeightsRequest(agent_id=agent),
                                         timeout=TIMEOUT)
    assert costs.values_weights["Control"].weight == 2.0
    assert costs.total == pytest.approx(sum(
        v.value * v.weight for v in costs.values_weights.values()))
    residuals = stub.GetResiduals(pb.GetResidualsRequest(agent_id=agent), timeout=TIMEOUT).values
    assert list(residuals["Centered"].values) == pytest.approx([-1.0])  # cart at 0, goal at 1
    stub.SetMode(pb.SetModeRequest(agent_id=agent, mode="default_mode"), timeout=TIMEOUT)
    assert stub.GetMode(pb.GetModeRequest(agent_id=agent), timeout=TIMEOUT).mode == "default_mode"


def test_planner_control(stub, cartpole):
    agent = cartpole.agent_id
    stub.SetPlanner(pb.SetPlannerRequest(agent_id=agent, planner="ilqg", settings={
        "agent_integrator": pb.Values(values=[0]), "ilqg_num_rollouts": pb.Values(values=[4])}),
        timeout=TIMEOUT)
    settings = stub.GetPlannerSettings(pb.GetPlannerSettingsRequest(agent_id=agent),
                                       timeout=TIMEOUT)
    assert settings.planner == "ilqg" and list(settings.settings["ilqg_num_rollouts"].values) == [4]
    stub.StartPlanning(pb.StartPlanningRequest(agent_id=agent), timeout=TIMEOUT)
    try:
        code, details = _code(stub.PlannerStep, pb.PlannerStepRequest(agent_id=agent))
        assert code == grpc.StatusCode.FAILED_PRECONDITION and "StopPlanning" in details

        def planned_three_times():
            # Actions stay readable while the background planner iterates.
            stub.GetAction(pb.GetActionRequest(agent_id=agent), timeout=TIMEOUT)
            return stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent),
                                        timeout=TIMEOUT).stats.iterations >= 3

        wait_until(planned_three_times, WAIT_S, "3 background iterations")
    finally:
        stub.StopPlanning(pb.StopPlanningRequest(agent_id=agent), timeout=TIMEOUT)


@pytest.mark.parametrize("request_,code,text", [
    (pb.SetStateRequest(agent_id="{id}", state=pb.State(qpos=[1, 2, 3])),
     grpc.StatusCode.INVALID_ARGUMENT, "qpos: expected 2 values"),
    (pb.SetStateRequest(agent_id="{id}", state=pb.State(qvel=[float("nan"), 0])),
     grpc.StatusCode.INVALID_ARGUMENT, "qvel: values must be finite"),
    (pb.SetCostWeightsRequest(agent_id="{id}", cost_weights={"Vertically": 1.0}),
     grpc.StatusCode.NOT_FOUND, "Velocity"),
    (pb.SetTaskParametersRequest(agent_id="{id}", parameters={
        "Goal": pb.TaskParameterValue(numeric=9.0)}), grpc.StatusCode.OUT_OF_RANGE, "[-1.5, 1.5]"),
    (pb.SetModeRequest(agent_id="{id}", mode="Run"), grpc.StatusCode.NOT_FOUND, "default_mode"),
    (pb.SetPlannerRequest(agent_id="{id}", planner="dial_mpc"), grpc.StatusCode.NOT_FOUND, "mppi"),
    (pb.GetStateRequest(agent_id="nope"), grpc.StatusCode.NOT_FOUND, "agent 'nope' not found"),
])
def test_errors_have_status_codes_and_change_nothing(stub, cartpole, request_, code, text):
    agent = cartpole.agent_id
    if request_.agent_id == "{id}":
        request_.agent_id = agent
    before = stub.GetState(pb.GetStateRequest(agent_id=agent), timeout=TIMEOUT).state
    method = getattr(stub, type(request_).__name__.removesuffix("Request"))
    got_code, details = _code(method, request_)
    assert got_code == code and text in details
    after = stub.GetState(pb.GetStateRequest(agent_id=agent), timeout=TIMEOUT).state
    assert after == before


def test_create_errors(stub):
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(task_id="nosuch"))
    assert code == grpc.StatusCode.NOT_FOUND and "cartpole" in details
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(
        task_id="cartpole", settings={"sampling_trajectoris": pb.Values(values=[3])}))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "sampling_trajectoris" in details
    xml = '<mujoco><include file="/etc/passwd"/></mujoco>'
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(
        task_id="cartpole", model=pb.Model(xml=xml)))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "server's files" in details
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(
        task_id="cartpole", model=pb.Model(xml="<mujoco><worldbody></mujoco>")))
    assert code == grpc.StatusCode.INVALID_ARGUMENT


def test_client_model_lacking_what_the_residual_needs_is_rejected(stub):
    from recede.server.engine.registry import task_definition

    xml = open(task_definition("particle").xml_path.parent / "model.xml").read()
    xml = xml.replace('mocap="true"', "")  # the residual needs the mocap goal
    task_xml = open(task_definition("particle").xml_path).read().replace(
        '<include file="model.xml"/>', xml[xml.index("<option"):xml.rindex("</mujoco>")]).replace(
        ' mpos="0.2 0.15 0.01"', "")
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(
        task_id="particle", model=pb.Model(xml=task_xml)))
    assert code == grpc.StatusCode.INVALID_ARGUMENT, details
    assert "mocap body" in details and "'goal'" in details


def test_many_agents_without_cross_talk_and_a_limit(stub, server):
    held = len(stub.ListAgents(pb.ListAgentsRequest(), timeout=TIMEOUT).agents)
    ids = [stub.CreateAgent(pb.CreateAgentRequest(task_id="particle"), timeout=TIMEOUT).agent_id
           for _ in range(server.service.max_agents - held)]  # up to the limit (4 here)
    try:
        stub.SetState(pb.SetStateRequest(agent_id=ids[0], state=pb.State(qpos=[0.1, 0.1])),
                      timeout=TIMEOUT)
        others = [stub.GetState(pb.GetStateRequest(agent_id=i), timeout=TIMEOUT).state.qpos
                  for i in ids[1:]]
        assert all(list(q) == pytest.approx([-0.2, -0.15]) for q in others)
        listed = stub.ListAgents(pb.ListAgentsRequest(), timeout=TIMEOUT).agents
        assert {a.agent_id for a in listed} >= set(ids)
        code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(task_id="particle"))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "max-agents" in details
    finally:
        for i in ids:
            stub.CloseAgent(pb.CloseAgentRequest(agent_id=i), timeout=TIMEOUT)


def test_catalogues(stub):
    tasks = {t.task_id: t for t in stub.ListTasks(pb.ListTasksRequest(), timeout=TIMEOUT).tasks}
    assert tasks["swimmer"].planner == "ilqg"
    planners = stub.ListPlanners(pb.ListPlannersRequest(), timeout=TIMEOUT).planners
    from recede.server.engine.planners import PLANNERS
    assert [p.name for p in planners] == list(PLANNERS)
    sampling = {s.name: s for s in planners[0].settings}
    assert list(sampling["sampling_trajectories"].default) == [10.0]


def test_health_per_agent(server, stub, cartpole):
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    health = health_pb2_grpc.HealthStub(channel)
    serving = health_pb2.HealthCheckResponse.SERVING
    whole = health_pb2.HealthCheckRequest(service="")
    assert health.Check(whole, timeout=TIMEOUT).status == serving
    assert health.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME),
                        timeout=TIMEOUT).status == serving
    agent = health_pb2.HealthCheckRequest(service=f"{SERVICE_NAME}/{cartpole.agent_id}")
    assert health.Check(agent, timeout=TIMEOUT).status == serving
    channel.close()


def test_recede_serve_announces_and_stops_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "recede.server.tools.cli", "serve",
                             "--port", "0", "--zenoh-port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("recede zenoh: peer, listening on tcp/127.0.0.1:")
        line = proc.stdout.readline()
        assert line.startswith("recede listening on 127.0.0.1:")
        port = int(line.rsplit(":", 1)[1])
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        grpc.channel_ready_future(channel).result(timeout=TIMEOUT)
        stub = agent_pb2_grpc.AgentStub(channel)
        assert stub.ListAgents(pb.ListAgentsRequest(), timeout=TIMEOUT).agents == []
        channel.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0


def test_generated_code_matches_the_proto(tmp_path):
    # The installed recede.v1 modules are what protoc makes of proto/ now (never stale).
    from importlib import resources
    from pathlib import Path

    from grpc_tools import protoc

    import recede.v1

    root = Path(__file__).resolve().parents[1] / "proto"
    well_known = str(resources.files("grpc_tools") / "_proto")
    installed = Path(recede.v1.__file__).parent
    protos = sorted(p.stem for p in (root / "recede/v1").glob("*.proto"))
    assert protos == ["agent", "stream"]
    for stem in protos:
        assert protoc.main(["grpc_tools.protoc", f"-I{root}", f"-I{well_known}",
                            f"--python_out={tmp_path}", f"--grpc_python_out={tmp_path}",
                            f"recede/v1/{stem}.proto"]) == 0
        for name in (f"{stem}_pb2.py", f"{stem}_pb2_grpc.py"):
            assert (tmp_path / "recede/v1" / name).read_text() == (
                installed / name).read_text(), name


def test_concurrent_clients_see_no_torn_state(stub):
    # Writers set states whose entries are all equal and weights that are all equal; readers
    # must only ever see such states and weight sets, while a planner thread keeps iterating.
    import threading

    agent = stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole"), timeout=TIMEOUT).agent_id
    errors, stop = [], threading.Event()
    loops: list[int] = []  # loops completed, per thread

    def run(body):
        slot = len(loops)
        loops.append(0)

        def loop():
            i = 0
            try:
                while not stop.is_set():
                    body(i)
                    i += 1
                    loops[slot] = i
            except Exception as e:  # surfaced below
                errors.append(e)
        return threading.Thread(target=loop)

    def write_state(i):
        v = 0.001 * (i % 100)
        stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(
            qpos=[v, v], qvel=[v, v])), timeout=TIMEOUT)

    def write_weights(i):
        w = 1.0 + i % 7
        stub.SetCostWeights(pb.SetCostWeightsRequest(agent_id=agent, cost_weights={
            n: w for n in ("Vertical", "Centered", "Velocity", "Control")}), timeout=TIMEOUT)

    def plan(i):
        stub.PlannerStep(pb.PlannerStepRequest(agent_id=agent), timeout=TIMEOUT)

    def read(i):
        s = stub.GetState(pb.GetStateRequest(agent_id=agent), timeout=TIMEOUT).state
        assert len(set(s.qpos) | set(s.qvel)) == 1, s
        weights = stub.GetCostValuesAndWeights(
            pb.GetCostValuesAndWeightsRequest(agent_id=agent), timeout=TIMEOUT).values_weights
        assert len({v.weight for v in weights.values()}) == 1
        action = stub.GetAction(pb.GetActionRequest(agent_id=agent), timeout=TIMEOUT).action
        assert len(action) == 1 and np.isfinite(action[0])

    stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(qpos=[0, 0], qvel=[0, 0])),
                  timeout=TIMEOUT)
    threads = [run(write_state), run(write_weights), run(plan), run(read), run(read)]
    for t in threads:
        t.start()
    # Every thread loops until told to stop, and stop comes only once each has looped
    # SOAK_LOOPS times: so each reader kept reading while every writer and the planner did
    # that much work (a reader that died or never ran fails here, not silently).
    try:
        wait_until(lambda: errors or min(loops) >= SOAK_LOOPS, WAIT_S,
                   f"every client thread to loop {SOAK_LOOPS} times")
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=TIMEOUT)
        stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent), timeout=TIMEOUT)
    assert not errors, errors[:3]
    assert not any(t.is_alive() for t in threads)
    assert min(loops) >= SOAK_LOOPS, loops


def test_create_agent_from_a_compiled_model(stub):
    import mujoco

    from recede.server.engine.registry import task_definition

    model = mujoco.MjModel.from_xml_path(str(task_definition("cartpole").xml_path))
    model.actuator_gear[0, 0] = 12.0  # the client's own variant
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    created = stub.CreateAgent(pb.CreateAgentRequest(
        task_id="cartpole", model=pb.Model(mjb=buffer.tobytes())), timeout=TIMEOUT)
    try:
        assert [t.name for t in created.cost_terms] == ["Vertical", "Centered", "Velocity",
                                                        "Control"]
        assert [list(t.params) for t in created.cost_terms] == [[0.01], [0.1], [], []]
        assert created.parameters[0].name == "Goal"
        stub.PlannerStep(pb.PlannerStepRequest(agent_id=created.agent_id), timeout=TIMEOUT)
    finally:
        stub.CloseAgent(pb.CloseAgentRequest(agent_id=created.agent_id), timeout=TIMEOUT)
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(
        task_id="cartpole", model=pb.Model(mjb=b"not a model")))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "mjb does not load" in details


def test_node_client_example(server):
    # examples/node/cartpole.js with the standard Node gRPC packages (.ci/run installs them).
    import json
    import shutil
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "node"
    if shutil.which("node") is None or not (example / "node_modules").is_dir():
        pytest.skip("Node.js or examples/node/node_modules missing (npm ci in examples/node)")
    out = subprocess.run(["node", str(example / "cartpole.js"), f"127.0.0.1:{server.port}"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["iterations"] == 5 and len(result["action"]) == 1
    assert -1.0 <= result["action"][0] <= 1.0
    # The example evaluates GetPolicy's spline itself, and asks SetState for the action: both
    # are GetAction's action (the same state and plan).
    assert result["policy_iteration"] == 5
    assert result["policy_action"] == pytest.approx(result["action"], abs=1e-12, rel=0)
    assert result["policy_action_later"] == pytest.approx(result["action_later"], abs=1e-12,
                                                          rel=0)
    assert result["action_later"] != result["action"]  # the plan's interpolation is exercised
    assert result["set_state_action"] == pytest.approx(result["action"], abs=1e-12, rel=0)


def test_update_applies_everything_or_nothing(stub):
    created = stub.CreateAgent(pb.CreateAgentRequest(task_id="particle"), timeout=TIMEOUT)
    agent = created.agent_id
    try:
        state = stub.Update(pb.UpdateRequest(
            agent_id=agent, state=pb.State(qpos=[0.0, 0.1]), cost_weights={"Control": 0.5},
            parameters={"Goal tolerance": pb.TaskParameterValue(numeric=0.03)},
            mode="default_mode", mocap={"goal": pb.Pose(pos=[0.1, 0.1, 0.01])}),
            timeout=TIMEOUT).state
        assert list(state.qpos) == [0.0, 0.1] and list(state.mocap_pos) == [0.1, 0.1, 0.01]
        costs = stub.GetCostValuesAndWeights(pb.GetCostValuesAndWeightsRequest(agent_id=agent),
                                             timeout=TIMEOUT)
        assert costs.values_weights["Control"].weight == 0.5
        code, details = _code(stub.Update, pb.UpdateRequest(
            agent_id=agent, state=pb.State(qpos=[0.2, 0.2]), cost_weights={"Control": 9.0},
            mocap={"nobody": pb.Pose(pos=[0, 0, 0])}))
        assert code == grpc.StatusCode.NOT_FOUND and "goal" in details
        after = stub.GetState(pb.GetStateRequest(agent_id=agent), timeout=TIMEOUT).state
        assert list(after.qpos) == [0.0, 0.1]  # nothing applied
        modes = stub.GetAllModes(pb.GetAllModesRequest(agent_id=agent), timeout=TIMEOUT)
        assert list(modes.mode_names) == ["default_mode"]
    finally:
        stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent), timeout=TIMEOUT)


# -- every status code the adapter returns ------------------------------------------------------
#
# One row per exception class the adapter's _rpc maps, each triggered by a real request over
# loopback (a monkeypatched agent method only where no request reaches that class). A mapping
# added to _rpc without a row here fails test_every_mapping_of_the_adapter_has_a_row.

# A user task file with two broken tasks: one that never implemented its residual (the engine's
# NotImplementedError: UNIMPLEMENTED) and one whose residual has the wrong shape (CreateAgent
# evaluates the residual at the home state and refuses the task: INVALID_ARGUMENT).
BROKEN_TASKS = '''
"""Two broken user tasks on a slider: residual missing, and residual of the wrong shape."""

import numpy as np

from recede.server.engine.task import Task


class Unfinished(Task):
    """Declares its cost terms but never implemented residual()."""

    name = "status_unfinished"
    task_file = "status_slider.xml"


class Misshapen(Task):
    """Returns one residual column where its two terms need two."""

    name = "status_misshapen"
    task_file = "status_slider.xml"

    def residual(self, rollout, params):
        return np.zeros(rollout.shape + (1,))
'''

BROKEN_SLIDER_XML = SLIDER_XML.replace('model="slider"', 'model="status_slider"')

# The status server holds its two agents plus one filler: the RESOURCE_EXHAUSTED row fills it.
STATUS_MAX_AGENTS = 3


class StatusEnv:
    """A server of its own for the status table: a healthy agent and a broken-task agent.

    Attributes:
        server: the server (its ``service`` reaches the agents behind the RPCs).
        stub: a stub on a loopback channel to it.
        healthy: id of a cartpole agent.
        unfinished: id of an agent of the task without a residual.
    """

    def __init__(self, server, stub: agent_pb2_grpc.AgentStub, healthy: str, unfinished: str):
        self.server, self.stub = server, stub
        self.healthy, self.unfinished = healthy, unfinished

    def agent(self, agent_id: str):
        """The engine agent behind an id (to monkeypatch where no request reaches a branch)."""
        return self.server.service.agent(agent_id)


@pytest.fixture(scope="module")
def status_env(tmp_path_factory):
    from recede.server.engine import registry

    folder = tmp_path_factory.mktemp("status_tasks")
    (folder / "status_slider.xml").write_text(BROKEN_SLIDER_XML)
    (folder / "status_broken_tasks.py").write_text(BROKEN_TASKS)
    names = registry.add_tasks(folder / "status_broken_tasks.py")
    srv = create_server("127.0.0.1", 0, workers=4, max_agents=STATUS_MAX_AGENTS, nthread=1)
    channel = grpc.insecure_channel(f"127.0.0.1:{srv.port}")
    try:
        grpc.channel_ready_future(channel).result(timeout=TIMEOUT)
        stub = agent_pb2_grpc.AgentStub(channel)
        ids = [stub.CreateAgent(pb.CreateAgentRequest(task_id=t), timeout=TIMEOUT).agent_id
               for t in ("cartpole", "status_unfinished")]
        yield StatusEnv(srv, stub, *ids)
    finally:
        channel.close()
        srv.stop(grace=None)
        with registry._user_lock:  # user tasks are process-wide: take back only ours
            for name in names:
                registry._user.pop(name, None)


def _rejected(call, request) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        call(request, timeout=TIMEOUT)
    return e.value


def _unknown_agent(env, monkeypatch):
    return _rejected(env.stub.GetState, pb.GetStateRequest(agent_id="status-nope"))


def _unknown_cost_term(env, monkeypatch):
    return _rejected(env.stub.SetCostWeights, pb.SetCostWeightsRequest(
        agent_id=env.healthy, cost_weights={"Verticality": 1.0}))


def _parameter_out_of_range(env, monkeypatch):
    return _rejected(env.stub.SetTaskParameters, pb.SetTaskParametersRequest(
        agent_id=env.healthy, parameters={"Goal": pb.TaskParameterValue(numeric=9.0)}))


def _qpos_of_the_wrong_size(env, monkeypatch):
    return _rejected(env.stub.SetState, pb.SetStateRequest(
        agent_id=env.healthy, state=pb.State(qpos=[1.0, 2.0, 3.0])))


def _negative_deadline(env, monkeypatch):
    return _rejected(env.stub.PlannerStep, pb.PlannerStepRequest(
        agent_id=env.healthy, deadline_seconds=-1.0))


def _nan_deadline(env, monkeypatch):
    return _rejected(env.stub.PlannerStep, pb.PlannerStepRequest(
        agent_id=env.healthy, deadline_seconds=float("nan")))


def _negative_averaging(env, monkeypatch):
    return _rejected(env.stub.GetAction, pb.GetActionRequest(
        agent_id=env.healthy, averaging_duration=-0.1))


def _model_that_does_not_load(env, monkeypatch):
    return _rejected(env.stub.CreateAgent, pb.CreateAgentRequest(
        task_id="cartpole", model=pb.Model(mjb=b"not a model")))


def _settings_error(env, monkeypatch):
    # No request reaches an unwrapped SettingsError (the agent rewraps it), so the agent method
    # behind GetPlannerSettings raises one.
    from recede.server.engine.settings import SettingsError

    def broken():
        raise SettingsError("setting 'sampling_trajectories' must be >= 1, got 0")

    monkeypatch.setattr(env.agent(env.healthy), "planner_settings", broken)
    return _rejected(env.stub.GetPlannerSettings,
                     pb.GetPlannerSettingsRequest(agent_id=env.healthy))


def _planning_in_the_background(env, monkeypatch):
    env.stub.StartPlanning(pb.StartPlanningRequest(agent_id=env.healthy), timeout=TIMEOUT)
    try:
        return _rejected(env.stub.PlannerStep, pb.PlannerStepRequest(agent_id=env.healthy))
    finally:
        env.stub.StopPlanning(pb.StopPlanningRequest(agent_id=env.healthy), timeout=TIMEOUT)


def _server_full(env, monkeypatch):
    held = len(env.stub.ListAgents(pb.ListAgentsRequest(), timeout=TIMEOUT).agents)
    fillers = [env.stub.CreateAgent(pb.CreateAgentRequest(task_id="particle"),
                                    timeout=TIMEOUT).agent_id
               for _ in range(env.server.service.max_agents - held)]
    try:
        return _rejected(env.stub.CreateAgent, pb.CreateAgentRequest(task_id="particle"))
    finally:
        for agent_id in fillers:
            env.stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)


def _residual_not_implemented(env, monkeypatch):
    return _rejected(env.stub.GetResiduals, pb.GetResidualsRequest(agent_id=env.unfinished))


def _planning_a_task_without_residual(env, monkeypatch):
    return _rejected(env.stub.PlannerStep, pb.PlannerStepRequest(agent_id=env.unfinished))


def _residual_of_the_wrong_shape(env, monkeypatch):
    return _rejected(env.stub.CreateAgent, pb.CreateAgentRequest(task_id="status_misshapen"))


def _runtime_error_in_the_engine(env, monkeypatch):
    # A plain RuntimeError is a bug, not a FailedPreconditionError (which subclasses it).
    def broken():
        raise RuntimeError("status table: injected engine bug")

    monkeypatch.setattr(env.agent(env.healthy), "residuals", broken)
    return _rejected(env.stub.GetResiduals, pb.GetResidualsRequest(agent_id=env.healthy))


def _planning_past_the_deadline(env, monkeypatch):
    # The client's deadline passes mid-call; the server stops at its next iteration, so the
    # table's follow-up PlannerStep on the same agent is not kept waiting.
    with pytest.raises(grpc.RpcError) as e:
        env.stub.PlannerStep(pb.PlannerStepRequest(agent_id=env.healthy, iterations=10_000),
                             timeout=0.3)
    return e.value


def _agent_closed_mid_call(env, monkeypatch):
    agent_id = env.stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole"),
                                    timeout=TIMEOUT).agent_id
    call = env.stub.PlannerStep.future(pb.PlannerStepRequest(agent_id=agent_id,
                                                             iterations=10_000), timeout=TIMEOUT)
    agent = env.agent(agent_id)
    wait_until(lambda: agent.stats is not None, TIMEOUT, "a first iteration")
    env.stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)
    with pytest.raises(grpc.RpcError) as e:
        call.result(timeout=TIMEOUT)
    return e.value


# (row id, exception class _rpc catches, status, texts the details must contain, trigger)
STATUS_CASES = [
    ("unknown_agent", "NotFoundError", grpc.StatusCode.NOT_FOUND,
     ("agent 'status-nope' not found",), _unknown_agent),
    ("unknown_cost_term", "NotFoundError", grpc.StatusCode.NOT_FOUND,
     ("'Verticality'", "Vertical"), _unknown_cost_term),
    ("parameter_out_of_range", "OutOfRangeError", grpc.StatusCode.OUT_OF_RANGE,
     ("Goal", "[-1.5, 1.5]"), _parameter_out_of_range),
    ("qpos_size", "InvalidArgumentError", grpc.StatusCode.INVALID_ARGUMENT,
     ("qpos", "expected 2 values"), _qpos_of_the_wrong_size),
    ("negative_deadline", "InvalidArgumentError", grpc.StatusCode.INVALID_ARGUMENT,
     ("deadline_seconds", "-1"), _negative_deadline),
    ("nan_deadline", "InvalidArgumentError", grpc.StatusCode.INVALID_ARGUMENT,
     ("deadline_seconds", "nan"), _nan_deadline),
    ("negative_averaging", "InvalidArgumentError", grpc.StatusCode.INVALID_ARGUMENT,
     ("averaging_duration",), _negative_averaging),
    ("model_does_not_load", "TaskSpecError", grpc.StatusCode.INVALID_ARGUMENT,
     ("mjb does not load",), _model_that_does_not_load),
    ("settings_error", "SettingsError", grpc.StatusCode.INVALID_ARGUMENT,
     ("sampling_trajectories",), _settings_error),
    ("planning_in_background", "FailedPreconditionError", grpc.StatusCode.FAILED_PRECONDITION,
     ("is planning in the background", "StopPlanning"), _planning_in_the_background),
    ("server_full", "ResourceExhaustedError", grpc.StatusCode.RESOURCE_EXHAUSTED,
     ("--max-agents", f"{STATUS_MAX_AGENTS} agents"), _server_full),
    ("residual_not_implemented", "NotImplementedError", grpc.StatusCode.UNIMPLEMENTED,
     ("status_unfinished", "residual()"), _residual_not_implemented),
    ("plan_without_residual", "NotImplementedError", grpc.StatusCode.UNIMPLEMENTED,
     ("status_unfinished", "residual()"), _planning_a_task_without_residual),
    ("residual_wrong_shape", "InvalidArgumentError", grpc.StatusCode.INVALID_ARGUMENT,
     ("task 'status_misshapen'", "term 'Control'", "(2, 3, 1)"), _residual_of_the_wrong_shape),
    ("past_the_deadline", "CancelledError", grpc.StatusCode.DEADLINE_EXCEEDED,
     ("eadline",), _planning_past_the_deadline),  # the server's words or the client's
    ("closed_mid_call", "CancelledError", grpc.StatusCode.CANCELLED,
     ("the agent was closed",), _agent_closed_mid_call),
    ("runtime_error", "Exception", grpc.StatusCode.INTERNAL,
     ("RuntimeError: status table: injected engine bug",), _runtime_error_in_the_engine),
]


@pytest.mark.parametrize("via,code,texts,trigger", [c[1:] for c in STATUS_CASES],
                         ids=[c[0] for c in STATUS_CASES])
def test_every_status_code_over_a_real_request(status_env, monkeypatch, via, code, texts,
                                               trigger):
    env = status_env
    error = trigger(env, monkeypatch)
    assert error.code() == code, (error.code(), error.details())
    for text in texts:
        assert text in error.details(), (text, error.details())
    # The failure stayed inside its request: undo any patch, then the server answers the same
    # RPC family for the healthy agent and still holds every agent of the table.
    monkeypatch.undo()
    env.stub.GetResiduals(pb.GetResidualsRequest(agent_id=env.healthy), timeout=TIMEOUT)
    stats = env.stub.PlannerStep(pb.PlannerStepRequest(agent_id=env.healthy),
                                 timeout=TIMEOUT).stats
    assert stats.iterations >= 1
    listed = {a.agent_id for a in env.stub.ListAgents(pb.ListAgentsRequest(),
                                                     timeout=TIMEOUT).agents}
    assert listed == {env.healthy, env.unfinished}


def test_every_mapping_of_the_adapter_has_a_row():
    # Reads the mapping out of the adapter itself: a new except clause or status code needs a
    # row.
    import inspect
    import re

    from recede.server.rpc import service

    source = inspect.getsource(service._abort)  # _call and _stream_rpc both map through it
    codes = set(re.findall(r"grpc\.StatusCode\.(\w+)", source))
    caught = {name.strip() for group in re.findall(r"except \(?([\w, ]+?)\)? as e", source)
              for name in group.split(",")}
    assert codes == {c[2].name for c in STATUS_CASES}
    assert caught == {c[1] for c in STATUS_CASES}


# -- actions from the nominal and the previous policy; planning by deadline and by count --------

# Actions read back over gRPC are float64 copies of the engine's: equal up to round-off.
ACTION_TOL = 1e-12
# A plant step over gRPC against the same mj_step run here: identical arithmetic, up to round-off.
STEP_TOL = 1e-12
# Knots of the plan at which the nominal action is compared with the plan's own actions.
NOMINAL_KNOTS = (0, 3, 7)
# The deadline test asks for far more iterations than fit into its deadline (each takes ms).
HUGE_ITERATIONS = 1_000_000
PLANNING_DEADLINE_S = 0.3
HANG_GUARD_S = 60.0  # only stops a broken deadline from hanging the run; no timing is asserted


@pytest.fixture
def ilqg_cartpole(stub):
    """A cartpole agent planning with iLQG (a feedback policy), from a state off the plan."""
    response = stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole", planner="ilqg", seed=1),
                                timeout=TIMEOUT)
    agent = response.agent_id
    stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(
        time=0.0, qpos=[0.1, 2.5], qvel=[0.2, 0.0])), timeout=TIMEOUT)
    yield agent
    stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent), timeout=TIMEOUT)


def _action(stub, agent: str, **fields) -> np.ndarray:
    return np.asarray(stub.GetAction(pb.GetActionRequest(agent_id=agent, **fields),
                                     timeout=TIMEOUT).action)


def _plan(stub, agent: str, iterations: int = 1) -> pb.PlannerStats:
    return stub.PlannerStep(pb.PlannerStepRequest(agent_id=agent, iterations=iterations),
                            timeout=TIMEOUT).stats


def test_nominal_action_is_the_plans_open_loop_action(stub, ilqg_cartpole):
    agent = ilqg_cartpole
    _plan(stub, agent, 2)
    traj = stub.GetBestTrajectory(pb.GetBestTrajectoryRequest(agent_id=agent), timeout=TIMEOUT)
    times, actions = array(traj.times), array(traj.actions)
    # Oracle: the plan's own actions at its knots (the policy's nominal spline passes there).
    for k in NOMINAL_KNOTS:
        np.testing.assert_allclose(_action(stub, agent, time=times[k], nominal_action=True),
                                   actions[k], rtol=0, atol=ACTION_TOL, err_msg=f"knot {k}")
    # Push the plant off the plan: the nominal action ignores that, the feedback action does not
    # (so this test tells the two apart).
    stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(
        time=times[0], qpos=[0.3, 2.9], qvel=[0.5, 0.0])), timeout=TIMEOUT)
    nominal = _action(stub, agent, nominal_action=True)
    np.testing.assert_allclose(nominal, actions[0], rtol=0, atol=ACTION_TOL)
    feedback = _action(stub, agent)
    assert not np.allclose(feedback, nominal, rtol=0, atol=ACTION_TOL), (feedback, nominal)


def test_get_action_use_previous_policy_is_the_policy_before_the_last_iteration(
        stub, ilqg_cartpole):
    agent = ilqg_cartpole
    t = 0.05  # a time inside the horizon, fixed so only the policy differs between reads
    # Before any iteration the previous policy is the initial one, as is the current one.
    np.testing.assert_allclose(_action(stub, agent, time=t, use_previous_policy=True),
                               _action(stub, agent, time=t), rtol=0, atol=ACTION_TOL)
    _plan(stub, agent)
    first = _action(stub, agent, time=t)
    first_nominal = _action(stub, agent, time=t, nominal_action=True)
    _plan(stub, agent)
    second = _action(stub, agent, time=t)
    assert not np.allclose(second, first, rtol=0, atol=ACTION_TOL)  # the iteration changed it
    # Oracle: what the current policy answered before the last iteration, with and without
    # feedback (the two flags combine).
    np.testing.assert_allclose(_action(stub, agent, time=t, use_previous_policy=True), first,
                               rtol=0, atol=ACTION_TOL)
    np.testing.assert_allclose(
        _action(stub, agent, time=t, use_previous_policy=True, nominal_action=True),
        first_nominal, rtol=0, atol=ACTION_TOL)


def _local_step(state: pb.State, ctrl: np.ndarray) -> np.ndarray:
    """``qpos, qvel`` after one cartpole plant step from ``state`` with ``ctrl``, run here."""
    import mujoco

    from recede.server.engine.registry import task_definition

    model = task_definition("cartpole").load().model
    data = mujoco.MjData(model)
    data.time, data.qpos[:], data.qvel[:] = state.time, state.qpos, state.qvel
    data.ctrl[:] = ctrl
    mujoco.mj_step(model, data)
    return np.concatenate([data.qpos, data.qvel])


def test_step_use_previous_policy_acts_with_the_policy_before_the_last_iteration(
        stub, ilqg_cartpole):
    agent = ilqg_cartpole
    start = stub.GetState(pb.GetStateRequest(agent_id=agent), timeout=TIMEOUT).state
    _plan(stub, agent)
    first = _action(stub, agent)  # at the start state: what the policy of iteration 1 does
    _plan(stub, agent)
    second = _action(stub, agent)
    assert not np.allclose(second, first, rtol=0, atol=ACTION_TOL)

    def step(use_previous_policy: bool) -> np.ndarray:
        stub.SetState(pb.SetStateRequest(agent_id=agent, state=start), timeout=TIMEOUT)
        s = stub.Step(pb.StepRequest(agent_id=agent, use_previous_policy=use_previous_policy),
                      timeout=TIMEOUT).state
        return np.concatenate([s.qpos, s.qvel])

    # Oracle: the same plant step run here with the action each policy gave at that state.
    np.testing.assert_allclose(step(True), _local_step(start, first), rtol=0, atol=STEP_TOL)
    np.testing.assert_allclose(step(False), _local_step(start, second), rtol=0, atol=STEP_TOL)


def test_planner_step_deadline_overrides_the_iteration_count(stub, server):
    created = stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole", seed=3), timeout=TIMEOUT)
    agent = created.agent_id
    engine = server.service.agent(agent)
    try:
        # HANG_GUARD_S only keeps a server that ignores the deadline from blocking the run for
        # HUGE_ITERATIONS iterations; how long the call took is not asserted.
        try:
            stats = stub.PlannerStep(pb.PlannerStepRequest(
                agent_id=agent, iterations=HUGE_ITERATIONS, deadline_seconds=PLANNING_DEADLINE_S),
                timeout=HANG_GUARD_S).stats
        except grpc.RpcError:
            # Nothing cancels a count on the server, so a server that ignored the deadline keeps
            # iterating after this call failed, pinning a CPU and the process's exit: make its
            # next iteration raise, then report the failure.
            def runaway(*args, **kwargs):
                raise RuntimeError("deadline test: stopped a runaway PlannerStep")

            engine.planner.optimize = runaway
            raise
        assert 1 <= stats.iterations < HUGE_ITERATIONS
        # The reply reports where planning stopped: nothing kept iterating after it.
        after = stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent),
                                     timeout=TIMEOUT).stats
        assert after.iterations == stats.iterations
    finally:
        stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent), timeout=TIMEOUT)


def test_planner_step_iteration_counts(stub, server, cartpole):
    agent = cartpole.agent_id
    # The proto's uint32 says "at least 1 (0 means 1)": 0 runs exactly one iteration.
    assert _plan(stub, agent, 0).iterations == 1
    assert _plan(stub, agent, 3).iterations == 4
    # Negative counts and counts past uint32 cannot even be written into the request.
    for unrepresentable in (-1, 2**32):
        with pytest.raises(ValueError):
            pb.PlannerStepRequest(agent_id=agent, iterations=unrepresentable)
    # The engine behind the RPC rejects what the wire cannot carry (its own callers can pass
    # it), naming the field, and runs nothing.
    from recede.server.engine.errors import InvalidArgumentError

    engine = server.service.agent(agent)
    for bad in (0, -1, 1.5, float("nan"), True):
        with pytest.raises(InvalidArgumentError, match="iterations"):
            engine.planner_step(bad)
    stats = stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent), timeout=TIMEOUT).stats
    assert stats.iterations == 4


# -- the servicer's own defaults, replies and arguments, over a loopback channel -----------------
#
# These host an AgentService directly (create_server passes its own callback and server info), so
# the servicer's defaults are what answers.

# Agents the servicer holds by default (AgentService's max_agents).
DEFAULT_MAX_AGENTS = 16
# Worker threads of a hosted servicer: enough for a callback that calls back into the server.
HOSTED_WORKERS = 4


class Hosted:
    """An AgentService served on loopback.

    Attributes:
        service: the servicer (its ``_agents`` reach the engine agents behind the RPCs).
        stub: a stub on a loopback channel to it.
    """

    def __init__(self, service, stub: agent_pb2_grpc.AgentStub):
        self.service, self.stub = service, stub


@pytest.fixture
def host():
    """Serves AgentServices on loopback: ``host(service)`` returns a :class:`Hosted`."""
    from concurrent import futures

    started = []

    def start(service) -> Hosted:
        srv = grpc.server(futures.ThreadPoolExecutor(max_workers=HOSTED_WORKERS),
                          interceptors=[SerializedResponses()])
        agent_pb2_grpc.add_AgentServicer_to_server(service, srv)
        port = srv.add_insecure_port("127.0.0.1:0")
        srv.start()
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        started.append((srv, channel, service))
        grpc.channel_ready_future(channel).result(timeout=TIMEOUT)
        return Hosted(service, agent_pb2_grpc.AgentStub(channel))

    yield start
    for srv, channel, _ in started:
        channel.close()
        srv.stop(grace=None)
    for _, _, service in started:
        service.close()


class Recorder:
    """An ``on_change`` callback that records its calls and names a stream key per agent.

    Attributes:
        calls: ``(agent_id, agent)`` per call, in order.
        during_create: run with the agent id inside the creation call, before it returns.
        fail: raise after ``during_create`` when an agent is created.
    """

    def __init__(self):
        self.calls: list[tuple[str, object]] = []
        self.during_create: Callable[[str], None] | None = None
        self.fail = False

    @staticmethod
    def key(agent_id: str) -> str:
        """The stream key this callback gives an agent."""
        return f"recede/test/{agent_id}"

    def __call__(self, agent_id: str, agent) -> str:
        self.calls.append((agent_id, agent))
        if agent is not None and self.during_create is not None:
            self.during_create(agent_id)
        if agent is not None and self.fail:
            raise RuntimeError(f"on_change: injected failure for {agent_id}")
        return self.key(agent_id)


def _create(stub, task_id: str = "particle", **fields) -> pb.CreateAgentResponse:
    return stub.CreateAgent(pb.CreateAgentRequest(task_id=task_id, **fields), timeout=TIMEOUT)


def _listed(stub) -> dict[str, pb.AgentInfo]:
    return {a.agent_id: a for a in stub.ListAgents(pb.ListAgentsRequest(), timeout=TIMEOUT).agents}


def test_server_info_reports_the_installed_version(host):
    from importlib.metadata import version

    from recede.server.rpc.service import AgentService

    hosted = host(AgentService())
    info = hosted.stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT)
    assert info.version == version("recede")
    assert (info.server_id, info.streaming) == ("", False)


def test_server_info_given_is_what_the_server_answers(host):
    from recede.server.rpc.service import AgentService

    given = pb.GetServerInfoResponse(version="9.9.9-test", server_id="box", streaming=True)
    hosted = host(AgentService(server_info=given))
    assert hosted.stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=TIMEOUT) == given


def test_version_is_unknown_when_the_package_is_not_installed(monkeypatch):
    import importlib.metadata

    from recede.protocol.version import UNKNOWN, package_version

    def not_installed(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", not_installed)
    assert package_version() == UNKNOWN == "unknown"


def test_model_xml_errors_are_exact(stub):
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(
        task_id="cartpole", model=pb.Model(xml="<mujoco><worldbody></mujoco>")))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details.startswith("model.xml: malformed XML: mismatched tag"), details
    xml = '<mujoco><include file="/etc/passwd"/></mujoco>'
    code, details = _code(stub.CreateAgent, pb.CreateAgentRequest(
        task_id="cartpole", model=pb.Model(xml=xml)))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details == ('model.xml: <include file="/etc/passwd"> would read the server\'s files; '
                       "send a self-contained model (inline includes, or send mjb)")


def test_default_servicer_ids_limit_and_no_callback(host):
    from recede.server.rpc.service import AgentService

    hosted = host(AgentService(nthread=1))
    assert hosted.service.max_agents == DEFAULT_MAX_AGENTS
    ids = [_create(hosted.stub).agent_id for _ in range(DEFAULT_MAX_AGENTS)]
    # Unguessable and distinct: a stale client's id never names somebody else's new agent.
    assert all(re.fullmatch(r"particle-[0-9a-f]{16}", i) for i in ids), ids
    assert len(set(ids)) == len(ids)
    # Without a callback nothing streams: every stream key is empty.
    assert {i: a.stream_key for i, a in _listed(hosted.stub).items()} == {i: "" for i in ids}
    code, details = _code(hosted.stub.CreateAgent, pb.CreateAgentRequest(task_id="particle"))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert details == (f"the server holds {DEFAULT_MAX_AGENTS} agents, its maximum "
                       "(--max-agents); close one first")
    hosted.stub.CloseAgent(pb.CloseAgentRequest(agent_id=ids[0]), timeout=TIMEOUT)
    assert _create(hosted.stub).agent_id not in ids  # never reused


def test_nthread_reaches_every_agent(host):
    from recede.server.rpc.service import AgentService

    hosted = host(AgentService(nthread=1))
    ids = [_create(hosted.stub, task).agent_id for task in ("particle", "cartpole")]
    for agent_id in ids:
        assert hosted.service._agents[agent_id].planner.problem.engine._fixed_threads == 1


def test_seed_and_settings_reach_the_agent(stub):
    def plan(seed: int) -> np.ndarray:
        created = _create(stub, "cartpole", seed=seed, settings={
            "sampling_trajectories": pb.Values(values=[5])})
        agent = created.agent_id
        try:
            settings = stub.GetPlannerSettings(pb.GetPlannerSettingsRequest(agent_id=agent),
                                               timeout=TIMEOUT)
            assert list(settings.settings["sampling_trajectories"].values) == [5]
            stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(
                qpos=[0.1, 2.5], qvel=[0.2, 0.0])), timeout=TIMEOUT)  # off the equilibrium
            _plan(stub, agent, 2)
            traj = stub.GetBestTrajectory(pb.GetBestTrajectoryRequest(agent_id=agent),
                                          timeout=TIMEOUT)
            return array(traj.actions)
        finally:
            stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent), timeout=TIMEOUT)

    first = plan(7)
    np.testing.assert_array_equal(plan(7), first)  # the same seed: the same plan, exactly
    assert not np.array_equal(plan(8), first)  # another seed: another plan


def test_on_change_stream_keys_and_listing(host):
    from recede.server.rpc.service import AgentService

    record = Recorder()
    hosted = host(AgentService(on_change=record))
    created = _create(hosted.stub)
    agent_id = created.agent_id
    engine = hosted.service._agents[agent_id]
    assert record.calls == [(agent_id, engine)]
    assert created.stream_key == Recorder.key(agent_id)
    hosted.stub.StartPlanning(pb.StartPlanningRequest(agent_id=agent_id), timeout=TIMEOUT)
    other = _create(hosted.stub, "cartpole", planner="ilqg").agent_id
    try:
        listed = _listed(hosted.stub)
        assert listed[agent_id] == pb.AgentInfo(
            agent_id=agent_id, task_id="particle", planner="sampling", planning=True,
            stream_key=Recorder.key(agent_id))
        assert listed[other] == pb.AgentInfo(
            agent_id=other, task_id="cartpole", planner="ilqg", planning=False,
            stream_key=Recorder.key(other))
    finally:
        hosted.stub.StopPlanning(pb.StopPlanningRequest(agent_id=agent_id), timeout=TIMEOUT)
    hosted.stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)
    assert record.calls[-1] == (agent_id, None)
    assert agent_id not in hosted.service._stream_keys
    assert set(_listed(hosted.stub)) == {other}
    # Closing the server closes the rest, telling the callback.
    hosted.service.close()
    assert record.calls[-1] == (other, None)
    assert _listed(hosted.stub) == {}


def test_an_agent_being_created_is_listed_without_a_stream_key(host):
    from recede.server.rpc.service import AgentService

    record = Recorder()
    hosted = host(AgentService(on_change=record))
    seen = {}
    record.during_create = lambda agent_id: seen.update(_listed(hosted.stub))
    agent_id = _create(hosted.stub).agent_id
    assert seen[agent_id].stream_key == ""  # its key is only known once the callback returned
    assert _listed(hosted.stub)[agent_id].stream_key == Recorder.key(agent_id)


def test_an_agent_closed_while_being_created_closes_cleanly(host):
    from recede.server.rpc.service import AgentService

    record = Recorder()
    hosted = host(AgentService(on_change=record))
    record.during_create = lambda agent_id: hosted.stub.CloseAgent(
        pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)
    code, details = _code(hosted.stub.CreateAgent, pb.CreateAgentRequest(task_id="particle"))
    # The close inside succeeded; the creator learns its agent is gone, and what the callback
    # set up for it (streams, health) is withdrawn again after its setup finished.
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    agent_id = record.calls[0][0]
    assert details == f"agent '{agent_id}' was closed while it was being created"
    assert record.calls == [(agent_id, record.calls[0][1]), (agent_id, None), (agent_id, None)]
    assert agent_id not in _listed(hosted.stub)
    assert hosted.service._stream_keys == {}


def test_a_failing_callback_after_a_close_reports_its_own_error(host):
    from recede.server.rpc.service import AgentService

    record = Recorder()
    hosted = host(AgentService(on_change=record))
    record.during_create = lambda agent_id: hosted.stub.CloseAgent(
        pb.CloseAgentRequest(agent_id=agent_id), timeout=TIMEOUT)
    record.fail = True
    code, details = _code(hosted.stub.CreateAgent, pb.CreateAgentRequest(task_id="particle"))
    assert code == grpc.StatusCode.INTERNAL
    assert details == f"RuntimeError: on_change: injected failure for {record.calls[0][0]}"
    assert _listed(hosted.stub) == {}


def test_a_failing_callback_leaves_no_agent(host):
    from recede.server.rpc.service import AgentService

    record = Recorder()
    record.fail = True
    hosted = host(AgentService(on_change=record))
    code, details = _code(hosted.stub.CreateAgent, pb.CreateAgentRequest(task_id="particle"))
    assert code == grpc.StatusCode.INTERNAL
    assert re.fullmatch(r"RuntimeError: on_change: injected failure for particle-[0-9a-f]{16}",
                        details), details
    assert _listed(hosted.stub) == {} and hosted.service._agents == {}


def test_close_unknown_agent_names_it_and_the_available_ones(host):
    from recede.server.rpc.service import AgentService

    hosted = host(AgentService())
    ids = [_create(hosted.stub).agent_id for _ in range(2)]
    code, details = _code(hosted.stub.CloseAgent, pb.CloseAgentRequest(agent_id="particle-9"))
    assert code == grpc.StatusCode.NOT_FOUND
    assert details == f"agent 'particle-9' not found; available: {', '.join(ids)}"


def test_close_that_loses_a_race_is_not_found(host):
    # A second CloseAgent of the same agent arrives while the first is withdrawing it: the
    # removal is atomic, so the second finds nothing and tells nobody.
    from recede.server.rpc.service import AgentService

    record = Recorder()
    service = AgentService(on_change=record)
    hosted = host(service)
    loser, other = (_create(hosted.stub).agent_id for _ in range(2))
    seen = []

    def close_again(agent_id, agent):
        if agent is None and not seen:
            seen.append(_code(hosted.stub.CloseAgent, pb.CloseAgentRequest(agent_id=agent_id)))
        return record(agent_id, agent)

    service._on_change = close_again
    hosted.stub.CloseAgent(pb.CloseAgentRequest(agent_id=loser), timeout=TIMEOUT)
    ((code, details),) = seen
    assert code == grpc.StatusCode.NOT_FOUND
    assert details == f"agent '{loser}' not found; available: {other}"
    assert [agent_id for agent_id, agent in record.calls if agent is None] == [loser]


def test_catalogue_details(stub):
    from recede.server.engine.planners import PLANNERS, documented_settings
    from recede.server.engine.registry import task_definition

    tasks = {t.task_id: t for t in stub.ListTasks(pb.ListTasksRequest(), timeout=TIMEOUT).tasks}
    cartpole = tasks["cartpole"]
    assert cartpole.horizon == 1.0
    assert list(cartpole.cost_terms) == ["Vertical", "Centered", "Velocity", "Control"]
    for name, task in tasks.items():
        spec = task_definition(name).load().spec
        assert task.horizon == spec.agent.horizon > 0, name
        assert list(task.cost_terms) == list(spec.term_names) and task.cost_terms, name
    planners = stub.ListPlanners(pb.ListPlannersRequest(), timeout=TIMEOUT).planners
    assert [(p.name, p.index) for p in planners] == [(c.name, c.index) for c in PLANNERS.values()]
    sampling = {s.name: s for s in planners[0].settings}
    assert sampling["sampling_trajectories"].doc == "candidate rollouts per iteration (N)"
    for p in planners:
        cls = PLANNERS[p.name]
        assert [(s.name, s.doc) for s in p.settings] == [
            (d.name, d.doc) for d in documented_settings(cls)]
        assert all(s.doc for s in p.settings), p.name
    # What a settings panel needs: kind, bounds and choices, as settings.py declares them.
    trajectories = sampling["sampling_trajectories"]
    assert (trajectories.kind, trajectories.lower, trajectories.upper) == ("int", 1.0, 4096.0)
    assert not trajectories.lower_open and trajectories.HasField("lower")
    representation = sampling["sampling_representation"]
    assert [(c.value, c.name) for c in representation.choices] == [
        (0, "zero"), (1, "linear"), (2, "cubic")]
    exploration = sampling["sampling_exploration"]
    assert exploration.kind == "floats" and (exploration.min_values, exploration.max_values) == (
        1, 2)
    assert exploration.lower == 0.0 and not exploration.HasField("upper")
    gradient = {s.name: s for s in planners[1].settings}
    assert gradient["gradient_fd_epsilon"].lower_open  # > 0
    assert gradient["gradient_fd_centered"].kind == "bool"


def test_set_state_time_only_when_given(stub, cartpole):
    agent = cartpole.agent_id
    stepped = stub.Step(pb.StepRequest(agent_id=agent, steps=3), timeout=TIMEOUT).state
    assert stepped.time > 0.0
    kept = stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(qpos=[0.2, 3.0])),
                         timeout=TIMEOUT).state
    assert kept.time == stepped.time and list(kept.qpos) == [0.2, 3.0]
    zeroed = stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(time=0.0)),
                           timeout=TIMEOUT).state
    assert zeroed.time == 0.0 and list(zeroed.qpos) == [0.2, 3.0]


def test_get_action_time_defaults_to_the_states_time(stub, cartpole):
    agent = cartpole.agent_id
    _plan(stub, agent, 2)
    later = 0.1  # s: inside the plan, far enough from its start for the action to differ
    stub.SetState(pb.SetStateRequest(agent_id=agent, state=pb.State(time=later)),
                  timeout=TIMEOUT)
    np.testing.assert_array_equal(_action(stub, agent), _action(stub, agent, time=later))
    assert not np.array_equal(_action(stub, agent, time=later), _action(stub, agent, time=0.0))


# A fake clock for the deadline loop: each reading is this many seconds after the previous one.
FAKE_TICK_S = 1.0
# Deadline in fake seconds: readings at 0 (the start), 1, 2, 3, 4 lie before it, 5 reaches it.
FAKE_DEADLINE_S = 5.0
# Iterations planned by then: the first, then one per reading before the deadline (1 .. 4).
FAKE_DEADLINE_ITERATIONS = 5


def test_planner_step_deadline_counts_iterations_by_its_clock(stub, cartpole, monkeypatch):
    # The deadline loop reads the service module's clock; a fake one that advances a fixed
    # amount per reading makes the iteration count exact (no wall time involved).
    import itertools
    import types

    from recede.server.rpc import service

    readings = itertools.count()
    monkeypatch.setattr(service, "time", types.SimpleNamespace(
        perf_counter=lambda: FAKE_TICK_S * next(readings)))
    stats = stub.PlannerStep(pb.PlannerStepRequest(
        agent_id=cartpole.agent_id, iterations=HUGE_ITERATIONS, deadline_seconds=FAKE_DEADLINE_S),
        timeout=HANG_GUARD_S).stats
    # Planning starts no iteration once the deadline has passed ("until" it has passed).
    assert stats.iterations == FAKE_DEADLINE_ITERATIONS


def test_parameter_without_a_value_is_named(stub, cartpole):
    agent = cartpole.agent_id
    code, details = _code(stub.SetTaskParameters, pb.SetTaskParametersRequest(
        agent_id=agent, parameters={"Goal": pb.TaskParameterValue()}))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details == "parameters['Goal']: missing value (numeric or selection)"
    code, details = _code(stub.Update, pb.UpdateRequest(
        agent_id=agent, parameters={"Goal": pb.TaskParameterValue()}))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details == "parameters['Goal']: missing value (numeric or selection)"


def test_set_cost_weights_reset_to_defaults(stub, cartpole):
    agent = cartpole.agent_id

    def weights():
        got = stub.GetCostValuesAndWeights(pb.GetCostValuesAndWeightsRequest(agent_id=agent),
                                           timeout=TIMEOUT).values_weights
        return {n: v.weight for n, v in got.items()}

    defaults = weights()
    stub.SetCostWeights(pb.SetCostWeightsRequest(agent_id=agent, cost_weights={"Control": 2.0}),
                        timeout=TIMEOUT)
    stub.SetCostWeights(pb.SetCostWeightsRequest(agent_id=agent, cost_weights={"Vertical": 3.0}),
                        timeout=TIMEOUT)
    assert weights() == {**defaults, "Control": 2.0, "Vertical": 3.0}  # updates accumulate
    stub.SetCostWeights(pb.SetCostWeightsRequest(agent_id=agent, cost_weights={"Velocity": 4.0},
                                                 reset_to_defaults=True), timeout=TIMEOUT)
    assert weights() == {**defaults, "Velocity": 4.0}


def test_planner_settings_report_the_horizon_steps(stub, cartpole):
    settings = stub.GetPlannerSettings(pb.GetPlannerSettingsRequest(agent_id=cartpole.agent_id),
                                       timeout=TIMEOUT)
    assert settings.horizon_steps == cartpole.model.horizon_steps > 1


# Background iterations to wait for before reading the planning rate.
RATE_ITERATIONS = 3


def test_planner_stats_rate(stub, cartpole):
    agent = cartpole.agent_id

    def stats() -> pb.PlannerStats:
        return stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent),
                                    timeout=TIMEOUT).stats

    assert stats().iterations_per_second == 0.0
    stub.StartPlanning(pb.StartPlanningRequest(agent_id=agent), timeout=TIMEOUT)
    try:
        # The rate counts iterations of the last second: read it right after iterations came.
        (seen,) = wait_until(lambda: (s := stats()).iterations >= RATE_ITERATIONS and (s,),
                             WAIT_S, f"{RATE_ITERATIONS} background iterations")
        assert seen.iterations_per_second > 0.0
    finally:
        stub.StopPlanning(pb.StopPlanningRequest(agent_id=agent), timeout=TIMEOUT)
    assert stats().iterations_per_second == 0.0
