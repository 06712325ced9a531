"""The Python client against a real server on loopback."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time

import grpc
import numpy as np
import pytest
from conftest import wait_until

from recede.client import Agent, AgentError
from recede.client.agent import DEFAULT_CONNECT_TIMEOUT
from recede.server.tools.serve import create_server

WAIT_S = 60.0  # deadline of a wait on a condition: a hang guard, not a speed requirement
# A client pointed at a closed port gives up after its 2 s connect timeout: this bound is that
# plus generous slack (the only timed assertion here).
NO_SERVER_BOUND_S = 3.0
LATE_START_S = DEFAULT_CONNECT_TIMEOUT + 0.5  # a server that starts after the default wait
# Residuals and states cross the wire as float64: they match a local computation up to round-off.
VALUE_TOL = 1e-12


@pytest.fixture(scope="module")
def address():
    server = create_server("127.0.0.1", 0)
    yield f"127.0.0.1:{server.port}"
    server.stop(grace=None)


def test_mjpc_style_session(address):
    with Agent("cartpole", server_address=address, seed=2) as agent:
        assert agent.get_all_modes() == ["default_mode"]
        state = agent.set_state(qpos=[0.2, 0.5], qvel=[1.0, 1.0])
        np.testing.assert_array_equal(state.qpos, [0.2, 0.5])
        values = agent.get_cost_term_values()  # Control is 0: no action applied yet
        assert all(abs(values[n]) > 1e-4 for n in ("Vertical", "Centered", "Velocity"))
        agent.set_task_parameter("Goal", 0.5)
        assert agent.get_task_parameters() == {"Goal": 0.5}
        agent.set_cost_weights({"Vertical": 1, "Centered": 1, "Velocity": 1, "Control": 1})
        assert agent.get_cost_weights() == {"Vertical": 1, "Centered": 1, "Velocity": 1,
                                            "Control": 1}
        stats = agent.planner_step(iterations=2)
        assert stats.iterations == 2
        action = agent.get_action()
        assert action.shape == (1,)
        traj = agent.best_trajectory()
        assert traj.states.shape == (agent.description.model.horizon_steps, 4)
        # Averaging never changes the state.
        before = agent.get_state()
        agent.get_action(averaging_duration=0.05)
        after = agent.get_state()
        np.testing.assert_array_equal(before.qpos, after.qpos)
        assert after.time == before.time
        stepped = agent.step(steps=3)
        assert stepped.time == pytest.approx(0.006)
        total = agent.get_total_cost()
        assert total == pytest.approx(sum(agent.get_cost_term_values().values()))


def test_zero_weights_give_zero_action(address):
    # MJPC's acceptance case: only the control cost left, one planner step: the action is 0.
    with Agent("cartpole", server_address=address) as agent:
        agent.set_cost_weights({"Vertical": 0, "Centered": 0, "Velocity": 0, "Control": 1},
                               reset_to_defaults=True)
        agent.planner_step()
        np.testing.assert_array_equal(agent.get_action(), [0.0])


def test_second_client_sees_the_same_agent(address):
    with Agent("cartpole", server_address=address) as first:
        with Agent(server_address=address, agent_id=first.agent_id) as second:
            second.set_task_parameter("Goal", 1.25)
            assert first.get_task_parameters()["Goal"] == 1.25
            second.set_state(qpos=[0.3, 0.2])
        # The attached client does not close the agent.
        np.testing.assert_array_equal(first.get_state().qpos, [0.3, 0.2])


def test_mocap_and_planner_control(address):
    with Agent("particle", server_address=address) as agent:
        state = agent.set_mocap({"goal": ([0.1, 0.2, 0.01], [1, 1, 1, 1])})
        np.testing.assert_array_equal(state.mocap_pos[0], [0.1, 0.2, 0.01])
        np.testing.assert_array_equal(state.mocap_quat[0], [0.5, 0.5, 0.5, 0.5])
        agent.set_planner("ilqg", ilqg_num_rollouts=3)
        settings = agent.get_planner_settings()
        assert settings["planner"] == "ilqg" and settings["settings"]["ilqg_num_rollouts"] == (3.0,)
        agent.start_planning()
        try:
            wait_until(lambda: agent.planner_stats().iterations >= 2, WAIT_S,
                       "2 background iterations")
        finally:
            agent.stop_planning()


def test_errors_are_agent_errors(address):
    with Agent("cartpole", server_address=address) as agent:
        with pytest.raises(AgentError) as e:
            agent.set_state(qpos=[1, 2, 3])
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "qpos" in e.value.details
        with pytest.raises(AgentError) as e:
            agent.set_mode("Run")
        assert e.value.code == grpc.StatusCode.NOT_FOUND
    with pytest.raises(AgentError) as e:
        Agent("nosuchtask", server_address=address)
    assert e.value.code == grpc.StatusCode.NOT_FOUND
    with pytest.raises(AgentError) as e:
        Agent(server_address=address, agent_id="missing-7")
    assert e.value.code == grpc.StatusCode.NOT_FOUND


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_no_server_fails_fast_with_unavailable():
    start = time.monotonic()
    with pytest.raises(AgentError) as e:
        Agent("cartpole", server_address=f"127.0.0.1:{_closed_port()}")
    elapsed = time.monotonic() - start
    assert e.value.code == grpc.StatusCode.UNAVAILABLE and "connect_timeout" in e.value.details
    assert elapsed < NO_SERVER_BOUND_S, elapsed


def test_connect_timeout_waits_for_a_server_that_is_starting():
    port = _closed_port()
    servers = []
    # The server comes up later than the default connect timeout: only waiting longer reaches it.
    starter = threading.Timer(LATE_START_S,
                              lambda: servers.append(create_server("127.0.0.1", port)))
    starter.start()
    try:
        with Agent("particle", server_address=f"127.0.0.1:{port}",
                   connect_timeout=WAIT_S) as agent:
            assert agent.get_state().qpos.shape == (2,)
    finally:
        starter.join()
        for server in servers:
            server.stop(grace=None)


def test_private_server_subprocess():
    with Agent("particle") as agent:
        assert agent.server_address.startswith("127.0.0.1:")
        agent.planner_step()
        assert agent.get_action().shape == (2,)
        process = agent._process
    assert process.poll() is not None  # stopped on close


@pytest.mark.parametrize("background", [False, True])
def test_remote_closed_loop_demo(address, tmp_path, capsys, background):
    # `recede demo --server`: the plant runs here, the server plans; the particle reaches its
    # goal within 3 s either way (per-step planning, or the server planning in the background).
    import json

    from recede.server.tools.cli import main

    out = tmp_path / "remote.json"
    argv = ["demo", "particle", "--server", address, "--duration", "3", "--json", str(out)]
    code = main(argv + (["--background"] if background else []))
    data = json.loads(out.read_text())
    assert code == 0 and data["success"], data
    assert "on 127.0.0.1" in capsys.readouterr().err


@pytest.mark.parametrize("policy", [True, False])
@pytest.mark.parametrize("background", [False, True])
def test_remote_summary_reports_what_the_server_ran(address, background, policy):
    # A remote run's summary counts the server's iterations (its PlannerStats before and after)
    # and the plant's gRPC calls, not the iterations asked for.
    from recede.server.engine.registry import load_task
    from recede.server.tools.demo import format_report, run_closed_loop
    from recede.server.tools.plants.grpc_plant import RemotePlant

    with Agent("cartpole", server_address=address, seed=1) as client:
        client.planner_step(3)  # iterations before the run are not the run's
        plant = RemotePlant(client, load_task("cartpole"), background=background, policy=policy)
        try:
            before = client.planner_stats().iterations
            waited = []

            def first_background_iteration() -> None:
                # The loop does not wait for the wall clock: on a loaded machine a 0.05 s run
                # can end before the server's first background iteration. Wait for it (not
                # the plant's traffic: the test's own call), once, at the first control step.
                if background and not waited:
                    waited.append(wait_until(
                        lambda: client.planner_stats().iterations > before, WAIT_S,
                        "a background iteration"))

            result = run_closed_loop(plant, 0.05, iterations_per_step=2,
                                     on_step=first_background_iteration)
        finally:
            plant.close()  # stops background planning: the count below is final
        after = client.planner_stats().iterations
    remote, substeps = result.remote, result.physics_steps_per_control
    nsteps = round(result.sim_time / result.control_timestep)
    assert (nsteps, substeps) == (5, 5)
    assert result.iterations == remote.server_iterations
    if background:
        assert result.iterations_per_step is None
        assert 0 < remote.server_iterations <= after - before
        per_control = 1  # SetState
    else:
        assert result.iterations_per_step == 2
        assert remote.server_iterations == after - before == 2 * nsteps
        per_control = 2  # SetState, PlannerStep
    if policy:
        # GetPolicy once per control step; every action (the physics steps', and the one the
        # loop's record() reads per control step and at the end) is evaluated at the plant.
        assert remote.round_trips == nsteps * (per_control + 1)
    else:
        # GetAction per physics step, and for record() once per control step and at the end.
        assert remote.round_trips == nsteps * (per_control + substeps + 1) + 1
    assert remote.states_sent == nsteps
    assert remote.round_trips_per_control_step == pytest.approx(remote.round_trips / nsteps)
    assert remote.round_trips_per_physics_step == pytest.approx(
        remote.round_trips / (nsteps * substeps))
    assert remote.iterations_per_control_step == pytest.approx(remote.server_iterations / nsteps)
    assert remote.iterations_per_second == pytest.approx(
        remote.server_iterations / result.wall_time)
    assert (remote.transport, remote.background, remote.realtime) == ("grpc", background, False)
    report = format_report(result)
    assert ("planner iteration(s) per control step" in report) is not background
    assert f"iterations        {remote.server_iterations:10d}  (run by the server" in report
    assert f"round trips       {remote.round_trips:10d}" in report
    assert result.to_json()["remote"] == remote.to_json()


def _home(task: str):
    """The task's ``home`` keyframe, read from its MJCF here (the oracle for Reset)."""
    from recede.server.engine.registry import task_definition

    model = task_definition(task).load().model
    return model.key("home")


def test_get_residuals_follow_the_cartpole_formulas(address):
    # Oracle: the residuals as the cartpole task documents them, from the state the server
    # reports and the action it applied: Vertical cos(angle) - 1, Centered cart - Goal,
    # Velocity the hinge's angular velocity, Control the action.
    with Agent("cartpole", server_address=address, seed=4) as agent:
        agent.set_task_parameter("Goal", 0.5)
        agent.set_state(qpos=[0.2, 2.0], qvel=[0.3, -1.1])
        agent.planner_step()
        action = agent.get_action()  # the open-loop action the next step applies
        state = agent.step()
        residuals = agent.get_residuals()
        assert set(residuals) == {"Vertical", "Centered", "Velocity", "Control"}  # a proto map
        expected = {"Vertical": [np.cos(state.qpos[1]) - 1.0], "Centered": [state.qpos[0] - 0.5],
                    "Velocity": [state.qvel[1]], "Control": action}
        for name, value in expected.items():
            np.testing.assert_allclose(residuals[name], value, rtol=0, atol=VALUE_TOL,
                                       err_msg=name)
        assert abs(action[0]) > VALUE_TOL  # else Control would pass against a missing ctrl


def test_reset_returns_to_home_and_keeps_the_configuration(address):
    home = _home("cartpole")
    with Agent("cartpole", server_address=address, seed=5) as agent:
        agent.set_task_parameter("Goal", 1.0)
        agent.set_cost_weights({"Control": 0.25})
        weights = agent.get_cost_weights()
        agent.set_state(time=1.5, qpos=[0.4, 0.3], qvel=[1.0, -2.0])
        agent.planner_step(iterations=2)
        agent.step(steps=2)
        state = agent.reset()
        assert state.time == home.time
        np.testing.assert_array_equal(state.qpos, home.qpos)
        np.testing.assert_array_equal(state.qvel, home.qvel)
        after = agent.get_state()
        np.testing.assert_array_equal(after.qpos, home.qpos)
        np.testing.assert_array_equal(after.qvel, home.qvel)
        # The plan is cleared: no iterations, no trajectory, the keyframe's action.
        assert agent.planner_stats().iterations == 0
        assert agent.best_trajectory() is None
        np.testing.assert_array_equal(agent.get_action(), home.ctrl)
        # Weights and parameters are kept (as MJPC's Reset).
        assert agent.get_cost_weights() == weights and weights["Control"] == 0.25
        assert agent.get_task_parameters() == {"Goal": 1.0}


def test_update_changes_state_mode_weights_and_parameters_together(address):
    with Agent("quadruped_flat", server_address=address) as agent:
        assert agent.get_all_modes() == ["Loop", "Stay"]
        assert agent.get_mode() == "Loop"
        start = agent.get_state()
        qpos = np.array(start.qpos)
        qpos[2] += 0.05  # the trunk 5 cm higher
        target = dataclasses.replace(start, qpos=qpos)
        state = agent.update(state=target, cost_weights={"Posture": 0.5},
                             parameters={"Height Goal": 0.3}, mode="Stay")
        np.testing.assert_allclose(state.qpos, qpos, rtol=0, atol=VALUE_TOL)
        np.testing.assert_allclose(agent.get_state().qpos, qpos, rtol=0, atol=VALUE_TOL)
        assert agent.get_mode() == "Stay"
        weights = agent.get_cost_weights()
        assert weights["Posture"] == 0.5
        assert agent.get_task_parameters()["Height Goal"] == pytest.approx(0.3, abs=VALUE_TOL)
        # All or nothing: an unknown mode rejects the weights and the state sent with it.
        with pytest.raises(AgentError) as e:
            agent.update(state=start, cost_weights={"Posture": 2.0}, mode="Run")
        assert e.value.code == grpc.StatusCode.NOT_FOUND and "'Run'" in e.value.details
        assert agent.get_mode() == "Stay" and agent.get_cost_weights() == weights
        np.testing.assert_allclose(agent.get_state().qpos, qpos, rtol=0, atol=VALUE_TOL)
        # A second change, back to the first mode: get_mode follows every update.
        agent.update(mode="Loop")
        assert agent.get_mode() == "Loop"


@pytest.mark.parametrize("planner", ["sampling", "ilqg"])
def test_a_plant_evaluating_the_policy_acts_as_one_asking_every_step(address, planner):
    # Synchronous planning, one physics step per control step: the policy the plant fetches
    # after each PlannerStep is the one GetAction evaluates, at the state just sent, so both
    # plants follow the same trajectory.
    from recede.server.engine.registry import load_task
    from recede.server.tools.demo import run_closed_loop
    from recede.server.tools.plants.grpc_plant import RemotePlant

    logs = {}
    for policy in (True, False):
        with Agent("particle", server_address=address, planner=planner, seed=3) as client:
            plant = RemotePlant(client, load_task("particle"), policy=policy)
            try:
                logs[policy] = run_closed_loop(plant, 0.1).log
            finally:
                plant.close()
    assert logs[True].qpos.shape[0] > 5
    for name in ("qpos", "qvel", "ctrl"):
        np.testing.assert_allclose(getattr(logs[True], name), getattr(logs[False], name),
                                   rtol=0, atol=1e-12, err_msg=name)
    assert np.ptp(logs[True].ctrl, axis=0).max() > 0  # the plan did change the action


def test_a_plant_feeds_its_own_state_back_between_control_steps(address):
    # Between control steps (the server knows only the state sent at the last one) the plant's
    # feedback policy acts on the plant's own state, which GetAction cannot see.
    from recede.server.engine.registry import load_task
    from recede.server.tools.plants.grpc_plant import RemotePlant

    with Agent("particle", server_address=address, planner="ilqg", seed=3) as client:
        plant = RemotePlant(client, load_task("particle"))
        try:
            plant.planner_step()
            policy = plant._policy
            assert policy.uses_state and policy.iteration == 1
            plant.data.qvel[:] += 0.05  # off the nominal, not sent
            action = plant.get_action()
            np.testing.assert_array_equal(action, policy.action(plant.data.time, plant.data))
            assert np.abs(action - policy.action(plant.data.time, None)).max() > 1e-6
            assert plant.plan_age()[0] >= 0.0
        finally:
            plant.close()
