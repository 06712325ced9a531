"""What a new user tripped on: ports in use, broken user tasks, tracebacks, packaging, bench rows.

Servers run as ``recede serve`` subprocesses on free loopback ports; Zenoh only on explicit
``tcp/127.0.0.1`` endpoints. Every wait has a deadline.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import json
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_user_tasks import SLIDER_XML

from recede.client import Agent, AgentError, start_server
from recede.protocol.zenoh_config import free_loopback_port
from recede.server.engine import registry
from recede.server.engine.checks import BATCH, ResidualError, check_residual
from recede.server.tools import serve
from recede.server.tools.cli import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, main

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "recede.server.tools.cli"]
DEADLINE = 60.0


def _recede(*args: str, timeout: float = DEADLINE) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=timeout)


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    assert proc.wait(timeout=DEADLINE) == 0


def _one_clear_line(out: subprocess.CompletedProcess, *words: str) -> str:
    """The error went to stderr as one ``recede: ...`` line naming ``words``, no traceback."""
    assert "Traceback" not in out.stderr, out.stderr
    lines = [line for line in out.stderr.splitlines() if line.startswith("recede: ")]
    assert len(lines) == 1, out.stderr
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


# -- recede serve: ports -----------------------------------------------------------------------


def test_serve_on_a_port_in_use_fails_clearly():
    # Before: gRPC's default SO_REUSEPORT let the second server bind the same port, silently,
    # and the kernel split new clients between the two.
    proc, address = start_server("--no-zenoh")
    try:
        port = address.rsplit(":", 1)[1]
        second = subprocess.Popen(CLI + ["serve", "--port", port, "--no-zenoh"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        first = second.stdout.readline()  # "recede listening ..." if it started; "" if it exits
        if first:
            second.kill()
            second.communicate()
            pytest.fail(f"a second server started on the taken port {port}: {first}")
        out, err = second.communicate(timeout=DEADLINE)
        assert second.returncode == EXIT_USAGE, err
        line = _one_clear_line(subprocess.CompletedProcess([], second.returncode, out, err),
                               f"127.0.0.1:{port}", "Address already in use", "--port 0")
        assert line.startswith("recede: gRPC cannot listen")
        with Agent("particle", server_address=address) as agent:  # the first one still serves
            assert agent.agent_id
    finally:
        _stop(proc)


def test_the_grpc_server_does_not_share_a_port(monkeypatch):
    # Without the early check, gRPC itself must refuse a port another process listens on with
    # SO_REUSEPORT (as a gRPC server with default options does): grpc.so_reuseport is off.
    monkeypatch.setattr(serve, "check_address", lambda host, port: None)
    with socket.socket() as other:
        other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        with pytest.raises(RuntimeError, match=f"cannot bind 127.0.0.1:{port}"):
            server = serve.create_server("127.0.0.1", port)
            server.stop(grace=0)


@pytest.mark.parametrize("port", ["99999", "-1", "65536"])
def test_serve_refuses_a_port_out_of_range(port):
    # Before: 99999 listened on 34463 (99999 mod 65536).
    out = _recede("serve", "--port", port, "--no-zenoh")
    assert out.returncode == EXIT_USAGE
    _one_clear_line(out, "--port must be in 0..65535", port)
    assert "recede listening" not in out.stdout


def test_serve_on_a_zenoh_port_in_use_says_what_to_do():
    zenoh_port = free_loopback_port()
    proc, _ = start_server("--zenoh-port", str(zenoh_port))
    try:
        out = _recede("serve", "--port", "0", "--zenoh-port", str(zenoh_port))
        assert out.returncode == EXIT_USAGE, out.stderr
        _one_clear_line(out, f"tcp/127.0.0.1:{zenoh_port}", "Address already in use",
                        "--zenoh-port 0", "--no-zenoh")
        assert ".rs:" not in out.stderr  # not Zenoh's Rust source locations
    finally:
        _stop(proc)


# -- a user task whose residual has the wrong shape ----------------------------------------------

# The user-task guide's slider (tests/test_user_tasks.py) under its own name.
BAD_XML = SLIDER_XML.replace('model="slider"', 'model="badshape"')

BAD_RESIDUAL = '''
"""A user task whose residual forgets its Control term."""

from recede.server.engine.task import Task


class Badshape(Task):
    """Returns (B, T, 1) although its terms declare 1 + 1."""

    name = "badshape"

    def residual(self, rollout, params):
        return rollout.qpos[..., :1]
'''


@pytest.fixture
def bad_tasks(tmp_path) -> Path:
    """A folder of task folders: ``badshape`` (a residual of the wrong shape)."""
    folder = tmp_path / "tasks" / "badshape"
    folder.mkdir(parents=True)
    (folder / "task.xml").write_text(BAD_XML)
    (folder / "residual.py").write_text(BAD_RESIDUAL)
    return tmp_path / "tasks"


def test_check_reports_a_wrong_residual_shape_and_goes_on(bad_tasks):
    # Before: a ValueError traceback, and the tasks after it were never checked.
    out = _recede("tasks", "--tasks", str(bad_tasks), "--check", "badshape", "particle",
                  timeout=120)
    assert out.returncode == EXIT_FAILED, out.stdout + out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("FAIL badshape: "), out.stdout
    assert "term 'Control'" in lines[0] and "(2, 3, 1)" in lines[0] and "(2, 3, 2)" in lines[0]
    assert lines[1].startswith("ok   particle: "), out.stdout


def test_create_agent_rejects_a_wrong_residual_shape(bad_tasks):
    # Before: CreateAgent succeeded and the first PlannerStep failed with INTERNAL.
    proc, address = start_server("--no-zenoh", "--tasks", str(bad_tasks))
    try:
        with pytest.raises(AgentError) as refused:
            Agent("badshape", server_address=address)
        assert refused.value.code.name == "INVALID_ARGUMENT"
        assert "task 'badshape'" in refused.value.details
        assert "term 'Control'" in refused.value.details
        with Agent("particle", server_address=address) as agent:  # the server is fine
            assert agent.agent_id
    finally:
        _stop(proc)


def test_check_residual_names_what_is_wrong():
    task = registry.load_task("particle")  # terms Position[2], Velocity[2], Control[2]
    B, T = BATCH
    assert check_residual(task).shape == (B, T, 6)
    cases = [
        (np.zeros((B, T, 5)), r"term 'Control' expects shape \(2,\) at residual columns 4:6, "
                              r"got \(1,\).*\(2, 3, 5\), expected \(2, 3, 6\)"),
        (np.zeros((B, T, 3)), r"term 'Velocity' expects shape \(2,\).*got \(1,\)"),
        (np.zeros((B, T, 4)), r"term 'Control' expects shape \(2,\) at residual columns 4:6, "
                              r"got \(0,\)"),
        (np.zeros((B, T, 8)), r"residual\(\) returned 2 more column\(s\) than the terms declare, "
                              r"after the last term 'Control'"),
        (np.zeros((T, B, 6)), r"shape \(3, 2, 6\) for B=2 rollouts of T=3 knots"),
        (np.zeros((B * T, 6)), r"shape \(6, 6\) for B=2"),
        ([0.0] * 6, r"returned a list, expected an array"),
    ]
    for returned, message in cases:
        task.residual = lambda rollout, params, r=returned: r
        with pytest.raises(ResidualError, match="^task 'particle': .*" + message):
            check_residual(task)

    def broken(rollout, params):
        raise IndexError("index 7 is out of bounds")

    task.residual = broken
    with pytest.raises(ResidualError, match="residual.. failed at the home state: IndexError"):
        check_residual(task)

    def unfinished(rollout, params):  # no residual yet: not a shape error (UNIMPLEMENTED on use)
        raise NotImplementedError("task 'particle' does not implement residual()")

    task.residual = unfinished
    with pytest.raises(NotImplementedError):
        check_residual(task)


# -- no tracebacks for user errors; one exit-code convention -------------------------------------


def test_demo_with_a_wrong_zenoh_endpoint_says_so_in_one_line():
    proc, address = start_server()  # streams, on a free loopback Zenoh port
    try:
        malformed = _recede("demo", "particle", "--server", address, "--zenoh", "notanendpoint",
                            "--duration", "0.1")
        assert malformed.returncode == EXIT_USAGE
        _one_clear_line(malformed, "--zenoh notanendpoint", "PROTOCOL/ADDRESS")
        # Nothing listens on port 1: nobody answers the plant's states.
        nobody = _recede("demo", "particle", "--server", address, "--zenoh", "tcp/127.0.0.1:1",
                         "--duration", "0.1")
        assert nobody.returncode == EXIT_USAGE
        _one_clear_line(nobody, "--zenoh tcp/127.0.0.1:1", "no server subscribed")
    finally:
        _stop(proc)


def test_ctrl_c_in_demo_exits_130_without_a_traceback():
    demo = subprocess.Popen(CLI + ["demo", "particle", "--duration", "1000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started = demo.stderr.readline()  # printed once the agent is built, before the loop
        assert started.startswith("recede demo: particle"), started
        demo.send_signal(signal.SIGINT)
        out, err = demo.communicate(timeout=DEADLINE)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == EXIT_INTERRUPTED == 130, err
    assert "Traceback" not in err, err
    assert "recede: interrupted" in err


def test_exit_codes_are_documented_and_usage_errors_exit_2(capsys):
    assert (EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED) == (1, 2, 130)
    help_text = _recede("--help").stdout
    assert "exit codes:" in help_text, help_text
    section = help_text.split("exit codes:", 1)[1]
    for code in ("0", "1", "2", "130"):
        assert re.search(rf"^\s+{code}\s+\S", section, re.M), section
    readme = (REPO / "README.md").read_text()
    assert re.search(r"exit codes?.*\b2\b.*usage.*\b1\b.*\b130\b", readme, re.I | re.S)
    with pytest.raises(SystemExit) as bad_set:
        main(["demo", "particle", "--set", "oops"])
    assert bad_set.value.code == EXIT_USAGE
    assert "--set takes NAME=VALUE" in capsys.readouterr().err


def test_version():
    out = _recede("--version")
    assert out.returncode == 0
    assert out.stdout.strip() == f"recede {importlib.metadata.version('recede')}"


# -- packaging: license, Docker -------------------------------------------------------------------

# MD5 of the Apache License 2.0 as apache.org distributes it (LICENSE-2.0.txt).
APACHE_2_MD5 = "3b83ef96387f14655fc854ddc3c6bd57"


def test_license_is_apache_2_as_pyproject_says():
    pyproject = (REPO / "pyproject.toml").read_text()  # (tomllib is Python 3.11+)
    assert re.findall(r'^license = "(.*)"$', pyproject, re.M) == ["Apache-2.0"]
    text = (REPO / "LICENSE").read_text()
    copyright_line, blank, body = text.split("\n", 2)
    assert re.fullmatch(r"Copyright 20\d\d The recede authors", copyright_line)
    assert blank == ""
    assert hashlib.md5(body.encode()).hexdigest() == APACHE_2_MD5  # the standard text, verbatim
    assert "Version 2.0, January 2004" in body


def _dockerignore() -> list[re.Pattern]:
    """.dockerignore's patterns as regexes, with Docker's meaning of ``*``, ``?`` and ``**``."""
    patterns = []
    for line in (REPO / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        assert not line.startswith("!"), "exceptions are not modelled here"
        regex = re.escape(line).replace(r"\*\*/", "(?:.*/)?").replace(r"\*", "[^/]*")
        regex = regex.replace(r"\?", "[^/]").replace(r"\[", "[").replace(r"\]", "]")
        patterns.append(re.compile(regex))
    return patterns


def _ignored(path: str, patterns: list[re.Pattern]) -> bool:
    """Whether Docker leaves ``path`` out: a pattern matches it or one of its folders."""
    parts = path.split("/")
    return any(rx.fullmatch("/".join(parts[:i])) for rx in patterns
               for i in range(1, len(parts) + 1))


def test_dockerignore_keeps_local_state_out_and_the_sources_in():
    patterns = _dockerignore()
    for local in (".git", ".git/objects/ab", ".venv/bin/python", ".venv-wheel/bin/recede",
                  "build/mutation/norms", "mutants/x.py", "server/__pycache__/cli.cpython.pyc",
                  "examples/node/node_modules/@grpc/grpc-js", "recede.egg-info/PKG-INFO",
                  "benchmarks/results/tasks.json.tmp"):
        assert _ignored(local, patterns), local
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    copied = [src for line in dockerfile.splitlines() if line.startswith("COPY ")
              and "--from" not in line for src in line.split()[1:-1]]
    assert {"pyproject.toml", "server", "proto", "docker/zenoh"} <= set(copied)
    for source in copied + ["server/tools/cli/__init__.py", "proto/recede/v1/agent.proto",
                            "tasks/particle/task.xml"]:
        assert not _ignored(source, patterns), source


def _service(compose: str, name: str) -> str:
    """The text of one service of compose.yaml (its indented block)."""
    block = re.search(rf"^  {name}:\n((?:    .*\n|\s*\n)+)", compose, re.M)
    assert block, name
    return block.group(1)


def test_compose_waits_for_the_router_and_restarts_on_failure():
    compose = (REPO / "docker" / "compose.yaml").read_text()
    router, server = _service(compose, "router"), _service(compose, "server")
    simulator, watch = _service(compose, "simulator"), _service(compose, "watch")
    # The router's healthcheck uses what its image has (busybox on alpine: nc, no curl) and
    # checks the listener its config opens.
    test = re.search(r"healthcheck:\n\s+test: \[(.*)\]", router)
    assert test, router
    assert [a.strip().strip('"') for a in test.group(1).split(",")] == [
        "CMD", "nc", "-z", "127.0.0.1", "7447"]
    assert "tcp/0.0.0.0:7447" in (REPO / "docker" / "zenoh" / "router.json5").read_text()
    assert "image: eclipse/zenoh:" in router
    for service, upstream in ((server, "router"), (simulator, "server"), (watch, "router")):
        assert re.search(rf"depends_on:\n\s+{upstream}:\n\s+condition: service_healthy",
                         service), service
    for service in (router, server, simulator):
        assert re.search(r"^    restart: \"?(unless-stopped|on-failure(:\d+)?|always)\"?$",
                         service, re.M), service


# -- recede bench tasks on a subset -----------------------------------------------------------


def test_bench_on_some_tasks_keeps_the_other_rows_and_marks_the_new(tmp_path, capsys):
    old = {
        "acrobot": "| acrobot | sampling | 0.01 | 10.00 | 3.60 | 2.78 | 120.7 | 3.603 | yes |",
        "walker": "| walker | ilqg | 0.01 | 4.00 | 10.24 | 0.39 | 0.01168 | 0.01119 | yes |",
        "particle": "| particle | sampling | 0.01 | 4.00 | 0.67 | 5.98 | 0.1069 | 0.05153 | yes |",
    }
    output, results = tmp_path / "BENCH.md", tmp_path / "tasks.json"
    # The section as an older recede wrote it: no date column, the run's date in its text.
    output.write_text(
        "# Benchmarks\n\nintro\n\n<!-- recede bench tasks: begin -->\n## Tasks\n\nMachine: x; run "
        "on 2001-02-03. More.\n\n| task | planner | control step (s) | sim (s) | wall (s) | "
        "real-time factor | mean cost | final cost | success |\n|---|---|---|---|---|---|---|---|"
        "---|\n" + "\n".join(old.values()) + "\n\nSuccess criteria as judged:\n\n- acrobot: "
        "close\n- walker: tall\n- particle: 4 goals\n\n<!-- recede bench tasks: end -->\n\n"
        "## Other section\n\nkept\n")
    code = main(["bench", "tasks", "--tasks", "particle", "cartpole", "--duration", "0.1",
                 "--output", str(output), "--json", str(results)])
    assert code == EXIT_FAILED  # 0.1 s is too short for either to succeed
    text = output.read_text()
    assert text.startswith("# Benchmarks\n\nintro\n")
    assert text.endswith("## Other section\n\nkept\n")
    rows = {line.split("|")[1].strip(): line for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| task")}
    assert sorted(rows) == ["acrobot", "cartpole", "particle", "walker"]
    for task in ("acrobot", "walker"):  # kept as they were, with their own date
        # The old success column is the successes one; the final cost's range was not measured.
        assert rows[task] == old[task][:-7] + "| - | yes | 2001-02-03 |"
        assert "(new)" not in rows[task]
    today = json.loads(results.read_text())["date"]
    for task in ("particle", "cartpole"):
        assert rows[task].endswith(f"| {today} (new) |"), rows[task]
    assert "- acrobot: close" in text and "- walker: tall" in text
    assert "- particle: 4 goals" not in text  # replaced by this run's verdict
    out = capsys.readouterr().out
    assert "cartpole" in out and "particle" in out
    assert "acrobot" not in out and "walker" not in out and old["particle"] not in out
    # A second subset run keeps the first one's rows with their date, no longer new.
    assert main(["bench", "tasks", "--tasks", "particle", "--duration", "0.1",
                 "--output", str(output), "--json", str(results)]) == EXIT_FAILED
    again = output.read_text()
    assert f"| {today} |" in next(line for line in again.splitlines()
                                  if line.startswith("| cartpole |"))
    dates = {r["task"]: r["date"] for r in json.loads(results.read_text())["tasks"]}
    assert dates == {"cartpole": today, "particle": today}


def test_bench_tasks_over_seeds_reports_k_of_n_and_the_cost_range(tmp_path):
    output, results = tmp_path / "BENCH.md", tmp_path / "tasks.json"
    code = main(["bench", "tasks", "--tasks", "particle", "--duration", "0.1", "--seeds", "2",
                 "--seed", "3", "--output", str(output), "--json", str(results)])
    assert code == EXIT_FAILED  # 0.1 s is too short on either seed
    row = json.loads(results.read_text())["tasks"][0]
    assert (row["seeds"], row["successes"], row["success"]) == ([3, 4], 0, False)
    finals = [run["final_cost"] for run in row["runs"]]
    assert finals[0] != finals[1]  # another start and other noise: another trajectory
    assert (row["final_cost_min"], row["final_cost_max"]) == (min(finals), max(finals))
    line = next(x for x in output.read_text().splitlines() if x.startswith("| particle |"))
    assert "| **0/2** |" in line and f"{min(finals):.4g} to {max(finals):.4g}" in line
    assert "once per seed (2 seeds, 3-4)" in output.read_text()


# -- examples/own_simulator.py (the README's "Bring your own simulator") ------------------------


def test_own_simulator_example_closes_the_loop():
    spec = importlib.util.spec_from_file_location("own_simulator",
                                                  REPO / "examples" / "own_simulator.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    with Agent("particle") as agent:  # a private server
        result = example.run(agent, seconds=2.0)
    assert result["time"] == pytest.approx(2.0)
    # The particle reached its first goal, and the transition on the server moved it on.
    assert result["closest"] < 0.05, result
    assert len(result["goals"]) >= 2, result
    assert np.allclose(result["goals"][0], [0.2, 0.15])
