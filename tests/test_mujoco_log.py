"""MuJoCo's warnings go to the server's log, rate-limited, and never to MUJOCO_LOG.TXT."""

from __future__ import annotations

import logging

import mujoco
import pytest

from recede.server.engine.mujoco_log import WarningRouter, route_mujoco_warnings

UNSTABLE_XML = """
<mujoco><worldbody><body><joint/><geom size="0.1"/></body></worldbody></mujoco>
"""


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def restore_handler():
    previous = mujoco.get_mju_user_warning()
    yield
    mujoco.set_mju_user_warning(previous)


def _blow_up(times: int) -> None:
    # Each fresh MjData warns once about its huge velocity (MuJoCo warns on the first time).
    model = mujoco.MjModel.from_xml_string(UNSTABLE_XML)
    for dof in range(times):
        data = mujoco.MjData(model)
        data.qvel[:] = 1e300 * (dof + 1)
        mujoco.mj_step(model, data)


def test_warnings_reach_the_log_and_nothing_else(tmp_path, monkeypatch, capfd, caplog,
                                                 restore_handler):
    monkeypatch.chdir(tmp_path)
    route_mujoco_warnings()
    with caplog.at_level(logging.WARNING, logger="recede.server"):
        _blow_up(3)
    lines = [r.getMessage() for r in caplog.records if r.name == "recede.server"]
    assert len(lines) == 3 and all(m.startswith("MuJoCo: Nan, Inf or huge value in QVEL")
                                   for m in lines)
    assert not list(tmp_path.iterdir())  # no MUJOCO_LOG.TXT
    out, err = capfd.readouterr()
    assert "Nan, Inf" not in out + err


def test_a_flood_is_cut_to_a_few_lines_and_a_count(restore_handler, caplog):
    clock = _Clock()
    route_mujoco_warnings(per_kind=2, window_s=10.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="recede.server"):
        _blow_up(50)
        assert len([r for r in caplog.records if r.name == "recede.server"]) == 2
        clock.now = 11.0  # the next window: what was left out is said, then two again
        _blow_up(3)
    lines = [r.getMessage() for r in caplog.records if r.name == "recede.server"]
    assert lines[2].startswith("MuJoCo: 48 more warning(s) like ")
    assert len(lines) == 5


def test_kinds_are_counted_apart_and_the_table_stays_bounded():
    logger = logging.getLogger("test-mujoco-log")
    seen = []
    logger.warning = lambda *args: seen.append(args[0] % args[1:])  # type: ignore[method-assign]
    router = WarningRouter(logger, per_kind=1, clock=_Clock())
    router("Nan in QACC at DOF 1. Time = 0.5")
    router("Nan in QACC at DOF 7. Time = 2.5")  # same kind: left out
    router("Too many contacts: 500")  # another kind
    assert seen == ["MuJoCo: Nan in QACC at DOF 1. Time = 0.5", "MuJoCo: Too many contacts: 500"]
    for k in range(3000):  # texts that differ in more than numbers
        router(f"warning {'x' * (k % 7)}{chr(65 + k % 26)}{chr(65 + k // 26 % 26)}")
    assert len(router._kinds) <= 1000
    router.flush()
    assert router._kinds == {}


def test_a_server_logs_client_made_warnings_and_writes_no_file(tmp_path):
    # A client that drives the plant unstable, twenty times: the server's log says so a few
    # times, stderr carries nothing else of it, and its working directory stays empty.
    import subprocess
    import sys

    import grpc

    from recede.v1 import agent_pb2 as pb
    from recede.v1 import agent_pb2_grpc

    log = tmp_path / "server.log"
    work = tmp_path / "cwd"
    work.mkdir()
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "recede.server.tools.cli", "serve", "--port", "0",
             "--no-zenoh"], cwd=work, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        line = proc.stdout.readline()
        while line and not line.startswith("recede listening on "):
            line = proc.stdout.readline()
        address = line.split("recede listening on ", 1)[1].strip()
        with grpc.insecure_channel(address) as channel:
            stub = agent_pb2_grpc.AgentStub(channel)
            for _ in range(20):
                agent_id = stub.CreateAgent(pb.CreateAgentRequest(task_id="cartpole"),
                                            timeout=30).agent_id
                stub.SetState(pb.SetStateRequest(agent_id=agent_id,
                                                 state=pb.State(qvel=[1e300, 0.0])), timeout=30)
                stub.Step(pb.StepRequest(agent_id=agent_id), timeout=30)
                stub.CloseAgent(pb.CloseAgentRequest(agent_id=agent_id), timeout=30)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    text = log.read_text()
    warned = [ln for ln in text.splitlines() if "Nan, Inf or huge value" in ln]
    assert 1 <= len(warned) <= 5, text[-2000:]
    assert all(ln.startswith("recede: WARNING: MuJoCo: ") for ln in warned)
    assert list(work.iterdir()) == []
