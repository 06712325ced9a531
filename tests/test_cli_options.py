"""The options of ``recede demo`` and ``recede serve`` have their documented effect.

Servers run as ``recede serve`` subprocesses on free loopback ports (``start_server``); Zenoh
configs are peers with multicast scouting and gossip off and explicit ``tcp/127.0.0.1`` endpoints.
Every wait has a deadline and waits on an event (a reply, a deadline on a call), never a bare
sleep.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import grpc
import mujoco
import numpy as np
import pytest
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from recede.client import Agent, AgentError, start_server
from recede.protocol.zenoh_config import free_loopback_port
from recede.server.engine.registry import load_task
from recede.server.tools.cli import main
from recede.v1 import agent_pb2, agent_pb2_grpc

# Deadline of a call that must be answered (s): generous, for a loaded 2-core machine.
DEADLINE = 30.0
# Deadline of a call that must NOT be answered while the server's only worker is held (s): it
# cannot be answered at all until the worker is released, so this only bounds the test's time.
BLOCKED_DEADLINE = 2.0
# A particle run this long cannot reach its goal (see test_particle_cannot_succeed_that_fast):
# the demo certainly fails its criterion and must exit 1.
TOO_SHORT_S = 0.3
# --realtime paces the plant to the wall clock: the loop can fall behind on a loaded machine but
# never run ahead, apart from the moment between the plant's pacing start and the loop's clock
# start. A real-time factor above 1 + this means the pacing is off.
REALTIME_SLACK = 0.1
CLI = [sys.executable, "-m", "recede.server.tools.cli"]


@pytest.fixture
def server() -> Iterator[tuple[subprocess.Popen, str]]:
    """A ``recede serve --no-zenoh`` subprocess on a free loopback port."""
    proc, address = start_server("--no-zenoh")
    yield proc, address
    proc.terminate()
    assert proc.wait(timeout=DEADLINE) == 0


def _demo_json(tmp_path: Path, *args: str) -> tuple[int, dict]:
    """Runs ``recede demo`` in-process with ``--json``; returns the exit code and the summary."""
    out = tmp_path / "run.json"
    code = main(["demo", *args, "--json", str(out)])
    return code, json.loads(out.read_text())


def test_particle_cannot_succeed_that_fast():
    # Why TOO_SHORT_S certainly fails: from rest, with each motor's force at most gear * ctrl
    # limit on the point mass (damping only slows it), covering the x distance to the goal less
    # the goal tolerance takes at least sqrt(2 d / a_max).
    task = load_task("particle")
    m = task.model
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
    x0, goal = m.key_qpos[key, 0], m.key_mpos[key, 0]
    tolerance = next(p.value for p in task.spec.parameters if p.name == "Goal tolerance")
    d = abs(goal - x0) - tolerance
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pointmass")
    a_max = float(np.max(np.abs(m.actuator_gear[:, 0] * m.actuator_ctrlrange[:, 1]))) / float(
        m.body_subtreemass[body])
    control_dt = task.spec.agent.timestep
    assert TOO_SHORT_S + control_dt < np.sqrt(2 * d / a_max)


# -- recede demo ---------------------------------------------------------------------------------


def test_demo_planner_option(tmp_path, capsys):
    code, default = _demo_json(tmp_path, "particle", "--duration", str(TOO_SHORT_S))
    assert code == 1 and default["planner"] == "sampling"
    from recede.server.engine.planners import PLANNERS
    for planner in [name for name in PLANNERS if name != default["planner"]]:
        code, data = _demo_json(tmp_path, "particle", "--planner", planner, "--duration",
                                str(TOO_SHORT_S))
        assert code == 1 and data["planner"] == planner
        assert f"planner {planner}" in capsys.readouterr().out
    assert main(["demo", "particle", "--planner", "nosuch", "--duration", "0.1"]) == 2
    assert "nosuch" in capsys.readouterr().err


def test_demo_iterations_option(tmp_path, capsys):
    code, one = _demo_json(tmp_path, "particle", "--duration", str(TOO_SHORT_S))
    capsys.readouterr()
    code3, three = _demo_json(tmp_path, "particle", "--iterations", "3", "--duration",
                              str(TOO_SHORT_S))
    assert (code, code3) == (1, 1)
    assert "3 planner iteration(s) every" in capsys.readouterr().err
    assert one["iterations_per_step"] == 1 and three["iterations_per_step"] == 3
    assert three["iterations"] == 3 * one["iterations"] > 0
    # A local run's summary is what it always was: no remote section.
    assert set(one) == {"task", "planner", "sim_time", "wall_time", "planning_time",
                        "realtime_factor", "iterations", "iterations_per_step",
                        "control_timestep", "physics_steps_per_control", "mean_cost",
                        "final_cost", "terms", "success", "success_reason"}
    # More planning per control step changes the run (same seed, same plant).
    assert three["final_cost"] != one["final_cost"]
    assert main(["demo", "particle", "--iterations", "0"]) == 2


def test_demo_realtime_option(server, tmp_path):
    _, address = server
    code, data = _demo_json(tmp_path, "particle", "--server", address, "--realtime",
                            "--duration", str(TOO_SHORT_S))
    assert code == 1
    assert data["sim_time"] == pytest.approx(TOO_SHORT_S)
    # A behaviour check, not a speed target: paced, the loop never runs ahead of the wall clock.
    assert data["realtime_factor"] <= 1.0 + REALTIME_SLACK, data
    # The summary says what the server ran and what the plant asked, per control step: one
    # SetState, one PlannerStep and one GetPolicy (every action is evaluated at the plant).
    remote = data["remote"]
    assert remote["realtime"] and not remote["background"] and remote["transport"] == "grpc"
    assert data["iterations"] == remote["server_iterations"] == round(
        TOO_SHORT_S / data["control_timestep"])
    assert remote["round_trips_per_control_step"] == pytest.approx(3)


# With --slowdown S the plant runs at 1/S of real time; it may fall further behind on a loaded
# machine but never run ahead of that (the same slack as real time's, scaled).
SLOWDOWN = 2.0


def test_demo_slowdown_option(server, tmp_path, capsys):
    _, address = server
    code, data = _demo_json(tmp_path, "particle", "--server", address, "--background",
                            "--realtime", "--slowdown", str(SLOWDOWN),
                            "--duration", str(TOO_SHORT_S))
    assert code == 1 and data["sim_time"] == pytest.approx(TOO_SHORT_S)
    assert "at 1/2 of real time" in capsys.readouterr().err
    assert data["realtime_factor"] <= (1.0 + REALTIME_SLACK) / SLOWDOWN, data
    # Usage errors: not a number > 0, or not paced (no --realtime), name the option.
    for args, words in ((["--realtime", "--slowdown", "0"], "--slowdown 0: expected a number > 0"),
                        (["--realtime", "--slowdown", "nan"], "expected a number > 0"),
                        (["--slowdown", "2"], "--slowdown needs --realtime")):
        assert main(["demo", "particle", "--server", address, "--duration", "0.1", *args]) == 2
        assert words in capsys.readouterr().err


def _peer_config(path: Path, connect: str) -> Path:
    """A Zenoh peer config that connects to ``connect`` only, listens nowhere, scouts nothing."""
    path.write_text(
        "{\n"
        '  mode: "peer",\n'
        f'  connect: {{ endpoints: ["{connect}"] }},\n'
        "  listen: { endpoints: [] },\n"
        "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },\n"
        "}\n")
    return path


def test_demo_zenoh_config_option(tmp_path):
    port = free_loopback_port()
    proc, address = start_server("--zenoh-port", str(port), "--server-id", "cfg")
    try:
        config = _peer_config(tmp_path / "peer.json5", f"tcp/127.0.0.1:{port}")
        summary = tmp_path / "zenoh.json"
        out = subprocess.run(CLI + ["demo", "particle", "--server", address, "--zenoh-config",
                                    str(config), "--duration", str(TOO_SHORT_S),
                                    "--json", str(summary)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 1, out.stderr  # ran over Zenoh, failed its criterion
        assert "states and actions over Zenoh (cfg)" in out.stderr
        assert "zenoh state-in to action-out: p50" in out.stderr
        # The server planned in the background: the summary says so and counts its iterations;
        # the plant published one state per physics step and waited for each one's action.
        data = json.loads(summary.read_text())
        remote = data["remote"]
        assert data["iterations_per_step"] is None and remote["transport"] == "zenoh"
        assert data["iterations"] == remote["server_iterations"] > 0
        assert remote["states_per_physics_step"] == remote["round_trips_per_physics_step"] == 1
        assert "planner iteration(s) per control step" not in out.stdout
        assert "the server plans in the background" in out.stdout
        # The file is what configures the session: a broken one is refused.
        bad = tmp_path / "bad.json5"
        bad.write_text('{ mode: "sideways" }')
        refused = subprocess.run(CLI + ["demo", "particle", "--server", address,
                                        "--zenoh-config", str(bad), "--duration", "0.1"],
                                 capture_output=True, text=True, timeout=120)
        assert refused.returncode == 2, refused.stderr
        assert "Traceback" not in refused.stderr
    finally:
        proc.terminate()
        assert proc.wait(timeout=DEADLINE) == 0
    # Without --server the Zenoh options are a usage error.
    alone = subprocess.run(CLI + ["demo", "particle", "--zenoh-config", str(config)],
                           capture_output=True, text=True, timeout=120)
    assert alone.returncode == 2, alone.stderr
    assert "--zenoh-config needs --server ADDRESS" in alone.stderr


@pytest.mark.parametrize("flags", [["--realtime"], ["--background"], ["--zenoh", "--realtime"],
                                   ["--slowdown", "2"]])
def test_remote_only_demo_options_need_a_server(flags):
    # A local demo is synchronous: pacing or background planning there would be ignored, so
    # asking for it is a usage error rather than a silent no-op.
    out = subprocess.run(CLI + ["demo", "particle", "--duration", "0.1"] + flags,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    named = " and ".join(f for f in flags if f.startswith("--"))  # the options, not values
    assert named in out.stderr and "--server ADDRESS" in out.stderr


# -- recede serve --------------------------------------------------------------------------------


def test_serve_max_agents_option():
    proc, address = start_server("--no-zenoh", "--max-agents", "1")
    try:
        with Agent("particle", server_address=address):
            with pytest.raises(AgentError) as second:
                Agent("particle", server_address=address)
            assert second.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        with Agent("particle", server_address=address) as again:  # the slot was given back
            assert again.agent_id
    finally:
        proc.terminate()
        assert proc.wait(timeout=DEADLINE) == 0
    bad = subprocess.run(CLI + ["serve", "--port", "0", "--no-zenoh", "--max-agents", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--max-agents must be >= 1" in bad.stderr


@pytest.mark.parametrize("given, expected", [((), 1), (("--reserve-cpus", "0"), 0)])
def test_serve_reserve_cpus_option(given, expected, monkeypatch):
    # The option reaches every agent the server creates (the CLI builds the server in process
    # here, so the agent behind the id can be read).
    from recede.server.tools import serve as serve_module

    built = {}
    original = serve_module.create_server

    def create_server(*args, **kwargs):
        built["server"] = original(*args, **kwargs)
        return built["server"]

    def serve(host, port, workers, max_agents, zenoh_config=None, server_id=None,
              reserve_cpus=None, **other):  # other: options this test does not look at
        server = create_server(host, port, workers, max_agents, zenoh_config=zenoh_config,
                               server_id=server_id, reserve_cpus=reserve_cpus)
        try:
            with Agent("particle", server_address=f"127.0.0.1:{server.port}") as agent:
                built["reserve"] = server.service._agents[agent.agent_id].reserve_cpus
        finally:
            server.stop()
        return 0

    monkeypatch.setattr(serve_module, "serve", serve)
    assert main(["serve", "--port", "0", "--no-zenoh", *given]) == 0
    assert built["reserve"] == expected
    assert main(["serve", "--port", "0", "--no-zenoh", "--reserve-cpus", "-1"]) == 2


def _hold_a_worker(channel: grpc.Channel) -> tuple[threading.Event, threading.Thread]:
    """Opens a reflection stream and keeps it open, occupying one RPC worker thread.

    Its handler holds the thread until the returned event is set. Returns once the server has
    answered on it (so the handler is running), with the event and the thread feeding the stream.
    """
    release, answered = threading.Event(), threading.Event()
    request = reflection_pb2.ServerReflectionRequest(list_services="")

    def requests():
        yield request
        release.wait(DEADLINE)

    def run():
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        for _ in stub.ServerReflectionInfo(requests(), timeout=DEADLINE):
            answered.set()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert answered.wait(DEADLINE), "no reflection reply"
    return release, thread


@pytest.mark.parametrize("workers", [1, 2])
def test_serve_workers_option(workers):
    proc, address = start_server("--no-zenoh", "--workers", str(workers))
    try:
        with grpc.insecure_channel(address) as channel:
            stub = agent_pb2_grpc.AgentStub(channel)
            release, thread = _hold_a_worker(channel)
            try:
                if workers == 1:  # the only worker is busy: the call waits in the queue
                    with pytest.raises(grpc.RpcError) as blocked:
                        stub.ListTasks(agent_pb2.ListTasksRequest(), timeout=BLOCKED_DEADLINE)
                    assert blocked.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
                else:  # a second worker answers
                    assert stub.ListTasks(agent_pb2.ListTasksRequest(), timeout=DEADLINE).tasks
            finally:
                release.set()
                thread.join(DEADLINE)
            assert not thread.is_alive()
            # Released, the worker serves again.
            assert stub.ListTasks(agent_pb2.ListTasksRequest(), timeout=DEADLINE).tasks
    finally:
        proc.terminate()
        assert proc.wait(timeout=DEADLINE) == 0


def test_serve_host_option():
    proc, address = start_server("--no-zenoh", "--host", "localhost")
    try:
        host, port = address.rsplit(":", 1)
        assert host == "localhost" and int(port) > 0  # the announcement names the bound host
        with Agent("particle", server_address=address) as agent:
            assert agent.agent_id
    finally:
        proc.terminate()
        assert proc.wait(timeout=DEADLINE) == 0
    # An address this machine does not have (TEST-NET-1, RFC 5737): binding fails locally, no
    # packet is sent; a clear error and exit 2, not a traceback.
    out = subprocess.run(CLI + ["serve", "--port", "0", "--no-zenoh", "--host", "192.0.2.1"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "192.0.2.1" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
