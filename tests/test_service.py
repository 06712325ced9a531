"""The gRPC agent server on loopback: RPCs, error codes, health and many agents."""

from __future__ import annotations

import subprocess
import sys

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from recede.server.serve import SERVICE_NAME, create_server
from recede.server.wire import array
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

TIMEOUT = 30.0  # seconds per call: generous for a loaded CI machine, never infinite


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
        for _ in range(200):
            stats = stub.GetPlannerStats(pb.GetPlannerStatsRequest(agent_id=agent),
                                         timeout=TIMEOUT).stats
            if stats.iterations >= 3:
                break
            stub.GetAction(pb.GetActionRequest(agent_id=agent), timeout=TIMEOUT)
        assert stats.iterations >= 3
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
    (pb.SetPlannerRequest(agent_id="{id}", planner="mppi"), grpc.StatusCode.NOT_FOUND, "ilqg"),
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
    from recede.server.registry import task_definition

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
    assert [p.name for p in planners] == ["sampling", "gradient", "ilqg"]
    sampling = {s.name: s for s in planners[0].settings}
    assert list(sampling["sampling_trajectories"].default) == [10.0]


def test_health_per_agent(server, stub, cartpole):
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    health = health_pb2_grpc.HealthStub(channel)
    serving = health_pb2.HealthCheckResponse.SERVING
    assert health.Check(health_pb2.HealthCheckRequest(service=""), timeout=TIMEOUT).status == serving
    assert health.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME),
                        timeout=TIMEOUT).status == serving
    agent = health_pb2.HealthCheckRequest(service=f"{SERVICE_NAME}/{cartpole.agent_id}")
    assert health.Check(agent, timeout=TIMEOUT).status == serving
    channel.close()


def test_recede_serve_announces_and_stops_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "recede.server.cli", "serve", "--port", "0",
                             "--zenoh-port", "0"],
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
    import time as _time

    agent = stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole"), timeout=TIMEOUT).agent_id
    errors, stop = [], threading.Event()

    def run(body):
        def loop():
            i = 0
            try:
                while not stop.is_set():
                    body(i)
                    i += 1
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
    _time.sleep(2.0)  # a bounded soak: every thread loops until told to stop
    stop.set()
    for t in threads:
        t.join(timeout=30)
    stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent), timeout=TIMEOUT)
    assert not errors, errors[:3]


def test_create_agent_from_a_compiled_model(stub):
    import mujoco

    from recede.server.registry import task_definition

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
