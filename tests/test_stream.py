"""Zenoh streaming across processes on loopback: streams, gating, liveliness, input, topology.

Every wait is on an event (a sample arriving, a liveliness change, a publisher's matching
status) with a deadline, never a bare sleep.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from recede.client import Agent, start_server
from recede.client.stream import Streams, decode
from recede.protocol import messages
from recede.protocol.zenoh_config import (
    free_loopback_port,
    load_config,
    loopback_config,
    open_session,
    read_back,
)
from recede.server.streaming import payloads
from recede.server.tools.serve import create_server

DEADLINE = 20.0  # s: generous, for a loaded 2-core CI machine
REPO = Path(__file__).resolve().parents[1]


def _wait(predicate, what: str, timeout: float = DEADLINE) -> None:
    """Polls a cheap predicate (a matching status, a counter) until true."""
    end = time.perf_counter() + timeout
    while not predicate():
        if time.perf_counter() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.002)


@pytest.fixture(scope="module")
def remote():
    """A ``recede serve`` subprocess streaming on a free loopback port, server id "test"."""
    port = free_loopback_port()
    proc, address = start_server("--zenoh-port", str(port), "--server-id", "test")
    yield SimpleNamespace(address=address, endpoint=f"tcp/127.0.0.1:{port}", proc=proc)
    proc.terminate()
    assert proc.wait(timeout=30) == 0


def test_server_info_and_stream_key(remote):
    with Agent("cartpole", server_address=remote.address) as agent:
        info = agent.server_info()
        assert info.streaming and info.server_id == "test" and info.zenoh_mode == "peer"
        assert list(info.zenoh_listen) == [remote.endpoint]
        assert agent.stream_key == f"recede/test/{agent.agent_id}"
        assert agent.zenoh_endpoint() == remote.endpoint


def test_every_stream_while_the_agent_plans(remote):
    with Agent("cartpole", server_address=remote.address) as agent, \
            Streams(remote.endpoint, server="test") as streams:
        T = agent.description.model.horizon_steps
        subs = {name: streams.subscribe(agent.agent_id, name, latest=False)
                for name in ("state", "action", "plan", "traces", "costs", "stats")}
        agent.start_planning()
        try:
            # States: the plant moves forward in time through SetState.
            for k in range(1, 40):
                agent.set_state(time=0.01 * k, qpos=[0.0, 3.0], qvel=[0.0, 0.0])
            received = {name: [sub.get(timeout=DEADLINE) for _ in range(5)]
                        for name, sub in subs.items()}
        finally:
            agent.stop_planning()
    plans, traces, costs = received["plan"], received["traces"], received["costs"]
    for plan in plans:
        assert plan.times.shape == (T,) and plan.states.shape == (T, 4)
        assert plan.actions.shape == (T - 1, 1)
        assert np.all(np.diff(plan.times) > 0)
    for tr in traces:
        assert tr.names == ("trace0",) and tr.best.shape == (T, 1, 3)
        assert tr.candidates.ndim == 4 and tr.candidates.shape[1:] == (T, 1, 3)
        assert tr.candidates.shape[0] >= 1
    for c in costs:
        assert c.terms == ("Vertical", "Centered", "Velocity", "Control")
        assert c.term_values.shape == (T, 4) and c.stage_costs.shape == (T,)
        assert c.total == pytest.approx(float(c.weights @ c.term_values[0]))
        assert c.total_return == pytest.approx(c.stage_costs.mean())
    for name in ("plan", "traces", "costs"):
        iterations = [m.iteration for m in received[name]]
        assert iterations == sorted(iterations) and len(set(iterations)) == len(iterations)
    stats = [s.iterations for s in received["stats"]]
    assert stats == sorted(stats) and len(set(stats)) == len(stats)
    times = [s.time for s in received["state"]]
    assert np.all(np.diff(times) > 0), times
    for a in received["action"]:
        assert a.action.shape == (1,) and abs(a.action[0]) <= 1.0


def test_state_in_gives_actions_out(remote):
    with Agent("cartpole", server_address=remote.address) as agent, \
            Streams(remote.endpoint, server="test") as streams:
        agent.planner_step(2)
        actions = streams.subscribe(agent.agent_id, "action", latest=False)
        states = streams.subscribe(agent.agent_id, "state", latest=False)
        streams.wait_for_input(agent.agent_id, DEADLINE)
        for k in range(5):
            t = 1.0 + 0.01 * k
            qpos = [0.1 * k, 3.0]
            streams.publish_state(agent.agent_id, time=t, qpos=qpos, qvel=[0.0, 0.0])
            # The sample answering this state (states may be re-answered; skip older ones).
            while True:
                sample = actions.get(timeout=DEADLINE)
                if sample.time == t:
                    break
            state = states.get(timeout=DEADLINE)
            while state.time != t:
                state = states.get(timeout=DEADLINE)
            np.testing.assert_array_equal(state.qpos, qpos)
            # The action is the policy's at that state, exactly what GetAction returns.
            np.testing.assert_array_equal(sample.action, agent.get_action())
        assert agent.get_state().time == pytest.approx(1.04)


def test_the_policy_stream_follows_background_planning(remote):
    # A plant evaluates the streamed policy itself: one sample per iteration, newer and newer,
    # stamped with the server's wall clock; the last one acts as GetAction does.
    with Agent("cartpole", server_address=remote.address, planner="ilqg") as agent, \
            Streams(remote.endpoint, server="test") as streams:
        policies = streams.subscribe(agent.agent_id, "policy", latest=False)
        agent.set_state(qpos=[0.0, 3.0], qvel=[0.0, 0.0])
        agent.start_planning()
        try:
            received = [policies.get(timeout=DEADLINE) for _ in range(5)]
        finally:
            agent.stop_planning()
        iterations = [p.iteration for p in received]
        assert iterations == sorted(iterations) and len(set(iterations)) == 5
        assert all(p.kind == "feedback" and 0 <= p.age() < DEADLINE for p in received)
        last = agent.get_policy()
        while received[-1].iteration < last.iteration:
            received.append(policies.get(timeout=DEADLINE))
        state = agent.set_state(qpos=[0.05, 2.9], qvel=[0.1, -0.2])
        for t in (state.time, state.time + 0.3):
            np.testing.assert_allclose(received[-1].action(t, state), agent.get_action(time=t),
                                       atol=1e-12, rtol=0)


def test_bad_input_is_rejected_and_the_state_kept(remote):
    with Agent("cartpole", server_address=remote.address) as agent, \
            Streams(remote.endpoint, server="test") as streams:
        good = agent.set_state(time=2.0, qpos=[0.3, 0.4], qvel=[0.1, 0.2])
        status = streams.subscribe(agent.agent_id, "status", latest=False)
        streams.wait_for_input(agent.agent_id, DEADLINE)
        streams.publish_state(agent.agent_id, b"\xff\xff\xff not a protobuf")
        assert "not a serialised recede.v1.State" in status.get(timeout=DEADLINE).message
        streams.publish_state(agent.agent_id, qpos=[1.0, 2.0, 3.0])
        message = status.get(timeout=DEADLINE)
        assert message.level == "ERROR"
        assert "qpos: expected 2 values" in message.message and "(3,)" in message.message
        assert message.key == f"recede/test/{agent.agent_id}/in/state"
        streams.publish_state(agent.agent_id, qvel=[float("nan"), 0.0])
        assert "qvel: values must be finite" in status.get(timeout=DEADLINE).message
        after = agent.get_state()  # the server still answers, with the last good state
        assert after.time == good.time
        np.testing.assert_array_equal(after.qpos, good.qpos)
        np.testing.assert_array_equal(after.qvel, good.qvel)
    assert remote.proc.poll() is None


def test_liveliness_announces_server_and_agents():
    port = free_loopback_port()
    proc, address = start_server("--zenoh-port", str(port), "--server-id", "alive")
    events: list[tuple[str, bool]] = []
    changed = threading.Condition()

    def on_token(sample) -> None:
        with changed:
            events.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
            changed.notify_all()

    def wait_for(event) -> None:
        with changed:
            assert changed.wait_for(lambda: event in events, timeout=DEADLINE), (event, events)

    try:
        with Streams(f"tcp/127.0.0.1:{port}", server="alive") as streams:
            watcher = streams.session.liveliness().declare_subscriber(
                "recede/alive/**", on_token, history=True)
            wait_for(("recede/alive", True))
            with Agent("particle", server_address=address) as agent:
                key = f"recede/alive/{agent.agent_id}"
                wait_for((key, True))
                assert key in streams.agents()
            wait_for((key, False))  # closing the agent withdraws its token
            proc.terminate()
            assert proc.wait(timeout=30) == 0
            wait_for(("recede/alive", False))  # and a stopped server its own
            watcher.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_unwatched_streams_are_not_built(monkeypatch):
    built = {"plan": 0, "traces": 0, "costs": 0}
    for name, fn in (("plan", "plan_payload"), ("traces", "traces_payload"),
                     ("costs", "costs_payload")):
        original = getattr(payloads, fn)

        def counting(*args, _name=name, _original=original, **kwargs):
            built[_name] += 1
            return _original(*args, **kwargs)

        monkeypatch.setattr(payloads, fn, counting)
    port = free_loopback_port()
    server = create_server(zenoh_config=loopback_config(listen=[f"tcp/127.0.0.1:{port}"]),
                           server_id="gate")
    try:
        with Agent("cartpole", server_address=f"127.0.0.1:{server.port}") as agent, \
                Streams(f"tcp/127.0.0.1:{port}", server="gate") as streams:
            pub = server.streams.streams(agent.agent_id)._pub
            agent.planner_step(3)
            agent.set_state(qpos=[0.0, 1.0])
            assert built == {"plan": 0, "traces": 0, "costs": 0}
            plans = streams.subscribe(agent.agent_id, "plan", latest=False)
            _wait(lambda: pub["plan"].matching_status.matching, "the plan subscriber")
            agent.planner_step(2)
            while plans.get(timeout=DEADLINE).iteration != 5:  # 4 may be skipped (latest value)
                pass
            assert built["plan"] in (1, 2) and built["traces"] == built["costs"] == 0
            plans.close()
            _wait(lambda: not pub["plan"].matching_status.matching, "the plan unsubscribe")
            count = built["plan"]
            agent.planner_step(1)
            assert built["plan"] == count
    finally:
        server.stop(grace=None)


def test_recede_watch_shows_rates_and_latest_values(remote):
    with Agent("cartpole", server_address=remote.address) as agent:
        agent.start_planning()
        try:
            out = subprocess.run(
                [sys.executable, "-m", "recede.server.tools.cli", "watch",
                 "--connect", remote.endpoint, "--server", "test", "--agent", agent.agent_id,
                 "--duration", "2.5", "--interval", "1"],
                capture_output=True, text=True, timeout=60)
        finally:
            agent.stop_planning()
    assert out.returncode == 0, out.stderr
    last = out.stdout.strip().split("\n\n")[-1]
    assert f"test/{agent.agent_id}  [alive]" in last
    for stream in ("plan", "stats", "costs", "traces", "action"):
        line = next(x for x in last.splitlines() if x.strip().startswith(stream))
        # Every stream was seen (its latest value is shown); its rate is a number. How high the
        # rate is belongs to the stream benchmark, not here.
        fields = line.split()
        assert float(fields[1]) >= 0.0 and fields[2] == "Hz", line
        assert fields[3] != "-", line
    assert "101 knots over 1.000 s" in last


def test_watch_rejects_unknown_streams():
    out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "watch",
                          "--key", "planz"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "unknown stream(s) planz" in out.stderr


def test_demo_over_zenoh_closes_the_loop(remote):
    out = subprocess.run(
        [sys.executable, "-m", "recede.server.tools.cli", "demo", "particle", "--server",
         remote.address, "--zenoh", "--duration", "0.3"],
        capture_output=True, text=True, timeout=120)
    # 1: the loop ran and the criterion failed, certainly: 0.3 s is too short to reach the goal
    # (tests/test_cli_options.py::test_particle_cannot_succeed_that_fast); 2 would be an error.
    assert out.returncode == 1, out.stderr
    assert "states and actions over Zenoh (test)" in out.stderr
    assert "zenoh state-in to action-out: p50" in out.stderr
    assert "sim time" in out.stdout


def test_health_command():
    port = free_loopback_port()
    proc, address = start_server("--zenoh-port", str(port))
    try:
        ok = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "health", address],
                            capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0 and "SERVING" in ok.stdout
        agent = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "health", address,
                                "--service", "recede.v1.Agent/nope-1"],
                               capture_output=True, text=True, timeout=60)
        assert agent.returncode == 2 and "NOT_FOUND" in agent.stderr
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    gone = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "health", address,
                           "--timeout", "1"], capture_output=True, text=True, timeout=60)
    assert gone.returncode == 2 and "UNAVAILABLE" in gone.stderr


def test_zenoh_options_are_checked(tmp_path):
    cli = [sys.executable, "-m", "recede.server.tools.cli", "serve", "--port", "0"]
    missing = subprocess.run(cli + ["--zenoh-config", str(tmp_path / "nope.json5")],
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "no such file" in missing.stderr
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "sideways" }')
    invalid = subprocess.run(cli + ["--zenoh-config", str(bad)], capture_output=True, text=True,
                             timeout=60)
    assert invalid.returncode == 2 and "not a valid Zenoh config" in invalid.stderr
    both = subprocess.run(cli + ["--no-zenoh", "--zenoh-config", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert both.returncode == 2 and "exclude each other" in both.stderr
    # A port in use: a clear error, not a traceback.
    port = free_loopback_port()
    with open_session(loopback_config(listen=[f"tcp/127.0.0.1:{port}"])) as holder:
        busy = subprocess.run(cli + ["--zenoh-port", str(port)], capture_output=True, text=True,
                              timeout=60)
        assert holder is not None
    assert busy.returncode == 2 and "Address already in use" in busy.stderr
    assert "Traceback" not in busy.stderr
    bad_id = subprocess.run(cli + ["--zenoh-port", "0", "--server-id", "a/b"],
                            capture_output=True, text=True, timeout=60)
    assert bad_id.returncode == 2 and "cannot be a Zenoh key chunk" in bad_id.stderr


def test_no_zenoh_turns_streaming_off():
    proc, address = start_server("--no-zenoh")
    try:
        with Agent("particle", server_address=address) as agent:
            assert agent.stream_key == ""
            assert not agent.server_info().streaming
            with pytest.raises(RuntimeError, match="does not stream"):
                agent.zenoh_endpoint()
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_default_config_stays_on_loopback():
    settings = read_back(loopback_config(listen=["tcp/127.0.0.1:7447"]))
    assert settings.mode == "peer" and not settings.multicast
    assert settings.listen == ("tcp/127.0.0.1:7447",) and settings.connect == ()
    config = loopback_config(listen=["tcp/127.0.0.1:7447"])
    assert config.get_json("scouting/gossip/enabled") == "false"


def test_decode_rejects_unknown_streams():
    with pytest.raises(KeyError, match="unknown stream"):
        decode("nope", b"")


# -- deployment: the router topology and the image's commands, outside containers --------------

_ROUTER = textwrap.dedent("""
    import sys, zenoh
    from recede.protocol.zenoh_config import load_config, open_session
    with open_session(load_config(sys.argv[1])):
        print("router up", flush=True)
        sys.stdin.read()  # until the test closes our stdin
""")


def _loopback_copy(name: str, tmp_path: Path, port: int) -> Path:
    """docker/zenoh/<name> with its endpoints moved to 127.0.0.1:<port>."""
    text = (REPO / "docker" / "zenoh" / name).read_text()
    text = text.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}")
    text = text.replace("tcp/router:7447", f"tcp/127.0.0.1:{port}")
    out = tmp_path / name
    out.write_text(text)
    return out


def test_router_topology(tmp_path):
    # compose.yaml's topology: a router; the server and a subscriber are Zenoh clients of it.
    port = free_loopback_port()
    router_config = _loopback_copy("router.json5", tmp_path, port)
    client_config = _loopback_copy("client.json5", tmp_path, port)
    server_config = _loopback_copy("server.json5", tmp_path, port)
    assert read_back(load_config(router_config)).mode == "router"
    assert read_back(load_config(server_config)).mode == "client"
    router = subprocess.Popen([sys.executable, "-c", _ROUTER, str(router_config)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert router.stdout.readline().strip() == "router up"
        proc, address = start_server("--zenoh-config", str(server_config), "--server-id", "srv")
        try:
            with Agent("cartpole", server_address=address) as agent:
                info = agent.server_info()
                assert info.zenoh_mode == "client" and list(info.zenoh_listen) == []
                with pytest.raises(RuntimeError, match="listens on no Zenoh endpoint"):
                    agent.zenoh_endpoint()
                with agent.open_streams(config_file=client_config) as streams:
                    stats = streams.subscribe(agent.agent_id, "stats", latest=False)
                    actions = streams.subscribe(agent.agent_id, "action", latest=False)
                    agent.start_planning()
                    try:
                        first = stats.get(timeout=DEADLINE).iterations
                        assert stats.get(timeout=DEADLINE).iterations > first
                        streams.wait_for_input(agent.agent_id, DEADLINE)
                        streams.publish_state(agent.agent_id, time=7.0, qpos=[0.0, 3.0])
                        while actions.get(timeout=DEADLINE).time != 7.0:
                            pass
                    finally:
                        agent.stop_planning()
        finally:
            proc.terminate()
            assert proc.wait(timeout=30) == 0
    finally:
        router.stdin.close()
        router.wait(timeout=30)


def _dockerfile_command(instruction: str) -> list[str]:
    for line in (REPO / "docker" / "Dockerfile").read_text().replace("\\\n", " ").splitlines():
        if line.startswith(instruction + " "):
            rest = line[len(instruction) + 1:]
            if instruction == "HEALTHCHECK":
                rest = rest.split(" CMD ", 1)[1]
            return json.loads(rest)
    raise AssertionError(f"no {instruction} in docker/Dockerfile")


def test_image_entrypoint_and_healthcheck_outside_a_container(tmp_path):
    # The image runs ENTRYPOINT + CMD and checks HEALTHCHECK's command. Run both here with the
    # installed recede, the ports moved to free loopback ones (tests never bind 0.0.0.0) and
    # the secrets (/run/secrets/..., as docker/make-secrets.sh makes them) to test-time files.
    from pki import make_pki

    entry, cmd = _dockerfile_command("ENTRYPOINT"), _dockerfile_command("CMD")
    health = _dockerfile_command("HEALTHCHECK")
    assert entry == ["recede"] and health[:2] == ["recede", "health"]
    grpc_port, zenoh_port = free_loopback_port(), free_loopback_port()
    config = _loopback_copy("standalone.json5", tmp_path, zenoh_port)
    pki = make_pki(tmp_path / "secrets")
    (tmp_path / "token").write_text("image-test-token\n")
    secrets = {"/run/secrets/recede_server_cert": str(pki.server_cert),
               "/run/secrets/recede_server_key": str(pki.server_key),
               "/run/secrets/recede_token": str(tmp_path / "token"),
               "/run/secrets/recede_ca": str(pki.ca)}
    args = [{"0.0.0.0": "127.0.0.1", "50051": str(grpc_port),
             "/etc/recede/zenoh/standalone.json5": str(config), **secrets}.get(a, a)
            for a in cmd]
    assert "/etc/recede/zenoh/standalone.json5" in cmd and "0.0.0.0" in cmd
    assert {"--tls-cert", "--tls-key", "--token-file"} <= set(cmd)  # 0.0.0.0 needs them
    proc = subprocess.Popen([sys.executable, "-m", "recede.server.tools.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith(
            f"recede zenoh: peer, listening on tcp/127.0.0.1:{zenoh_port}")
        assert proc.stdout.readline().startswith("recede security: TLS, bearer token")
        assert proc.stdout.readline().startswith(f"recede listening on 127.0.0.1:{grpc_port}")
        check = [secrets.get(a, a).replace("127.0.0.1:50051", f"127.0.0.1:{grpc_port}")
                 for a in health[2:]]
        out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "health", *check],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0


def test_every_shipped_zenoh_config_loads():
    modes = {"standalone.json5": "peer", "router.json5": "router", "server.json5": "client",
             "client.json5": "client"}
    for name, mode in modes.items():
        settings = read_back(load_config(REPO / "docker" / "zenoh" / name))
        assert settings.mode == mode and not settings.multicast, name


def test_fast_stream_payloads_decode_as_the_plain_messages():
    from recede.server.engine.agent import Agent as LocalAgent
    from recede.v1 import agent_pb2 as pb
    from recede.v1 import stream_pb2 as spb

    for a in (np.arange(6.0).reshape(2, 3), np.zeros((0, 4, 1, 3)), np.array([1.5]),
              np.linspace(-1e300, 1e300, 1000).reshape(10, 100)):
        assert pb.Tensor.FromString(messages.tensor_bytes(a)) == messages.tensor(a)
    with LocalAgent("cartpole") as agent:
        agent.planner_step(2)
        traj, stats = agent.best_trajectory(), agent.stats
        plan = spb.Plan.FromString(payloads.plan_payload(traj, 2))
        assert plan == spb.Plan(iteration=2, steps=len(traj.times),
                                times=messages.tensor(traj.times),
                                states=messages.tensor(traj.states),
                                actions=messages.tensor(traj.actions),
                                total_return=traj.total_return)
        cand = agent.planner.candidate_traces()
        traces = spb.Traces.FromString(payloads.traces_payload(["trace0"], traj.traces, cand, 2))
        np.testing.assert_array_equal(messages.array(traces.candidates), cand)
        assert cand.shape == (agent.planner.settings.trajectories, len(traj.times), 1, 3)
        # The winner's path is among the candidates'.
        assert any(np.array_equal(c, traj.traces) for c in cand)
        costs = spb.Costs.FromString(payloads.costs_payload(["a", "b", "c", "d"],
                                                        agent.config.weights, traj, 2))
        np.testing.assert_array_equal(messages.array(costs.term_values), traj.term_values)
        assert stats.iteration == 2
