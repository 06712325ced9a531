"""``recede bench live``: a task in wall-clock real time against a server subprocess, both ways.

One short real run of particle over gRPC and Zenoh writes a temporary section and JSON file;
the tests read the fields and their sanity (not speed targets), then a run too short to
succeed replaces the gRPC row only, exits 1 and keeps the Zenoh row.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from recede.server.tools import live
from recede.server.tools.cli import main

SIM_S = 2.5          # particle reaches its first goal in about 1 s of sim time
PHYSICS_DT = 0.01    # particle's timestep, one physics step per control step
TOO_SHORT_S = 0.3    # particle cannot reach a goal this fast (tests/test_cli_options.py)
# Paced, the plant never runs ahead of the wall clock (beyond the moment between the plant's
# clock start and the loop's); particle is cheap enough to keep up on a loaded 2-core machine.
REALTIME_SLACK = 0.1
SLOWEST_REALTIME = 0.6


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """``bench live --tasks particle`` over both transports: exit code, markdown, JSON, stdout."""
    where = tmp_path_factory.mktemp("live")
    md, js = where / "BENCHMARKS.md", where / "live.json"
    md.write_text("# Benchmarks\n\nintro\n")
    code = main(["bench", "live", "--tasks", "particle", "--duration", str(SIM_S),
                 "--output", str(md), "--json", str(js)])
    return SimpleNamespace(code=code, md=md, js=js, data=json.loads(js.read_text()))


def test_a_live_run_over_both_transports_records_sane_values(first_run):
    runs = {r["transport"]: r for r in first_run.data["runs"]}
    assert sorted(runs) == ["grpc", "zenoh"]
    failed = [t for t, r in runs.items() if r["success"] is not True]
    assert first_run.code == (1 if failed else 0)
    cpus = os.cpu_count()
    steps = round(SIM_S / PHYSICS_DT)
    for r in runs.values():
        assert r["task"] == "particle" and r["planner"] == "sampling", r
        assert isinstance(r["success"], bool) and r["reason"], r
        assert r["sim_time"] == pytest.approx(SIM_S)
        assert r["physics_steps"] == steps, r
        assert SLOWEST_REALTIME < r["realtime_factor"] <= 1 + REALTIME_SLACK, r
        assert r["iterations"] > 0 and r["iterations_per_second"] > 0, r
        # The server's iterations over the run's wall time and its control steps agree.
        assert r["iterations_per_control_step"] == pytest.approx(r["iterations"] / steps)
        assert r["iterations_per_second"] == pytest.approx(
            r["iterations"] / r["wall_time"], rel=0.2)
        assert 0 < r["server_cpu"] <= cpus, r
        age = r["plan_age"]
        assert age["samples"] + age["unmatched"] == steps, age
        assert age["samples"] > steps // 2, age
        assert 0 <= age["p50_ms"] <= age["p99_ms"] < 1e3 * r["wall_time"], age
        # The plants evaluate the server's policy and say how old it is (its publish time).
        assert age["method"] == "reported by the plant" and age["p99_iterations"] is None, age
        # Every iteration's start state is at most a control step and an iteration old, here
        # where the plant sends one per control step (a loaded machine: bounded by the run).
        state = r["state_age"]
        assert state["samples"] > 0 and 0 <= state["p50_ms"] <= state["p99_ms"], state
        assert state["p99_ms"] < 1e3 * r["wall_time"], state
        # Only the state goes out, after every physics step, on the Control stream (grpc) or
        # published (zenoh); in real time nothing waits on an answer.
        assert r["rpcs"] == 0 and r["round_trips"] == 0 and r["states_sent"] == steps, r
        assert r["states_sent_per_physics_step"] == pytest.approx(1.0)
        # One slowdown, real time: the row is that run; it needs 1 if it succeeded.
        assert r["slowdown"] == 1.0 and r["slowdowns_tried"] == [1.0], r
        assert r["needs"] == (1.0 if r["success"] else None), r


def test_the_section_has_both_rows_and_the_verdicts(first_run):
    text = first_run.md.read_text()
    assert text.startswith("# Benchmarks\n\nintro\n")
    body = text.split(live.BEGIN, 1)[1].split(live.END, 1)[0]
    assert "(new)" not in body  # a full run keeps nothing
    rows = live.REPORT.section_rows(first_run.md)
    assert sorted(rows) == [("particle", "grpc"), ("particle", "zenoh")]
    for r in first_run.data["runs"]:
        cells = rows[(r["task"], r["transport"])]["cells"]
        assert cells == live._cells(r)
        assert rows[(r["task"], r["transport"])]["reason"] == r["reason"]
    assert f"Machine: {first_run.data['machine']['cpu']}" in body


def test_a_run_that_fails_exits_1_and_keeps_the_other_rows(first_run, capsys):
    before = live.REPORT.section_rows(first_run.md)[("particle", "zenoh")]
    code = main(["bench", "live", "--tasks", "particle", "--transport", "grpc", "--duration",
                 str(TOO_SHORT_S), "--output", str(first_run.md), "--json", str(first_run.js)])
    assert code == 1
    out = capsys.readouterr()
    assert "failed: particle (grpc)" in out.err
    rows = live.REPORT.section_rows(first_run.md)
    assert rows[("particle", "zenoh")]["cells"] == before["cells"]
    assert rows[("particle", "grpc")]["cells"][-1] == "**no**"
    body = first_run.md.read_text().split(live.BEGIN, 1)[1]
    marked = [line for line in body.splitlines() if line.startswith("|") and "(new)" in line]
    assert len(marked) == 1 and marked[0].startswith("| particle | grpc |"), marked
    runs = {r["transport"]: r for r in json.loads(first_run.js.read_text())["runs"]}
    assert runs["grpc"]["success"] is False and runs["grpc"]["sim_time"] == pytest.approx(
        TOO_SHORT_S)
    assert runs["zenoh"] == next(r for r in first_run.data["runs"] if r["transport"] == "zenoh")


def test_slowdowns_are_tried_in_turn_until_one_succeeds(tmp_path, capsys):
    # Too short to succeed at any pace: each slowdown is tried, smallest first, and the row is
    # the last run, paced at 1/2 of real time.
    md, js = tmp_path / "B.md", tmp_path / "l.json"
    code = main(["bench", "live", "--tasks", "particle", "--transport", "grpc", "--duration",
                 str(TOO_SHORT_S), "--slowdown", "2", "1", "--output", str(md), "--json",
                 str(js)])
    assert code == 1
    assert "at 1/S of real time for the first S of 1, 2 that succeeds" in capsys.readouterr().err
    (r,) = json.loads(js.read_text())["runs"]
    assert r["slowdowns_tried"] == [1.0, 2.0] and r["slowdown"] == 2.0 and r["needs"] is None
    assert r["realtime_factor"] <= (1 + REALTIME_SLACK) / 2, r
    cells = live.REPORT.section_rows(md)[("particle", "grpc")]["cells"]
    assert cells[live.COLUMNS.index("slowdown needed")] == "> 2"
    # A row that succeeded at S says S; one from before slowdowns existed ran at 1.
    assert live._needs({"success": True, "slowdown": 1.5, "slowdowns_tried": [1, 1.5]}) == "1.5"
    assert live._needs({"success": True}) == "1" and live._needs({"success": False}) == "> 1"
    assert main(["bench", "live", "--slowdown", "0", "--output", "", "--json", ""]) == 2
    assert "--slowdown 0: expected numbers > 0" in capsys.readouterr().err


@pytest.mark.parametrize(("met", "factor", "slowdown", "success"), [
    (True, 1.0, 1.0, True), (True, 0.96, 1.0, True),
    (True, 0.92, 1.0, False),   # the walker's 0.92x: the plant fell behind the wall clock
    (True, 0.49, 2.0, True), (True, 0.46, 2.0, False),  # measured against its own pace
    (False, 1.0, 1.0, False)])
def test_a_live_run_succeeds_when_its_task_does_and_its_plant_kept_the_clock(
        met, factor, slowdown, success):
    result = SimpleNamespace(success=SimpleNamespace(success=met, reason="goal reached"),
                             realtime_factor=factor)
    verdict = live._verdict(result, slowdown)
    assert verdict["success"] is success
    assert verdict["reason"].startswith("goal reached")
    fell_behind = met and not success
    assert ("the plant kept only" in verdict["reason"]) is fell_behind, verdict
    if fell_behind:
        assert f"{factor * slowdown:.2f}x of its pace" in verdict["reason"]
    assert live._verdict(SimpleNamespace(success=None, realtime_factor=0.5), 1.0) == {
        "success": None, "reason": None}


def test_help_documents_the_options(capsys):
    with pytest.raises(SystemExit) as done:
        main(["bench", "live", "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    for option in ("--tasks", "--transport", "--duration", "--output", "--json", "--seed",
                   "--slowdown",
                   "grpc", "zenoh", "both", "benchmarks/results/live.json"):
        assert option in text, option
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    usage = next(line for line in readme.splitlines() if line.startswith("recede bench live ["))
    assert "--transport grpc|zenoh|both" in usage and "`recede bench live` is" in readme


def test_usage_errors_exit_2(capsys, tmp_path):
    out = ["--output", str(tmp_path / "B.md"), "--json", str(tmp_path / "l.json")]
    assert main(["bench", "live", "--tasks", "nosuch", *out]) == 2
    assert "nosuch" in capsys.readouterr().err
    assert main(["bench", "live", "--duration", "0", *out]) == 2
    with pytest.raises(SystemExit) as bad:
        main(["bench", "live", "--transport", "pigeon", *out])
    assert bad.value.code == 2
    assert not (tmp_path / "B.md").exists() and not (tmp_path / "l.json").exists()


# -- the plan-age measure over Zenoh, on samples made up here ------------------------------------


class _FakeStreams:
    def __init__(self):
        self.callbacks = {}

    def subscribe(self, agent, stream, *, latest=None, callback=None):
        self.callbacks[stream] = callback
        return SimpleNamespace(close=lambda: None)


def _received(message, at):
    return SimpleNamespace(message=message, received=at)


def test_a_zenoh_action_is_matched_to_the_iteration_that_gave_it():
    streams = _FakeStreams()
    probe = live.StreamedPlanAge(streams, "a-1", match_actions=True)
    stats, action = streams.callbacks["stats"], streams.callbacks["action"]
    u1, u2 = np.array([0.1, -0.2]), np.array([0.3, 0.4])
    stats(_received(SimpleNamespace(iterations=1), 10.000))
    action(_received(SimpleNamespace(iteration=1, action=u1), 10.001))
    stats(_received(SimpleNamespace(iterations=2), 10.004))
    action(_received(SimpleNamespace(iteration=2, action=u2), 10.005))
    stats(_received(SimpleNamespace(iterations=3), 10.007))
    plant = SimpleNamespace(data=SimpleNamespace(ctrl=u1.copy()))
    probe.applied(plant, 10.008, 10.009)        # applies iteration 1's action: 2 newer known
    plant.data.ctrl = u2.copy()
    probe.applied(plant, 10.006, 10.010)        # iteration 2's, before iteration 3 was known
    plant.data.ctrl = np.zeros(2)
    probe.applied(plant, 10.011, 10.012)        # nothing sent this: not counted
    assert probe.seconds == pytest.approx([0.008, 0.002])
    assert probe.iterations == [2, 0]
    assert probe.unmatched == 1
    s = probe.summary()
    assert s["samples"] == 2 and s["p99_iterations"] == pytest.approx(2, abs=0.05)


def test_over_grpc_the_age_is_the_time_since_the_newest_iteration():
    streams = _FakeStreams()
    probe = live.StreamedPlanAge(streams, "a-1", match_actions=False)
    assert "action" not in streams.callbacks
    probe.applied(None, 9.0, 9.0)               # before any iteration: not counted
    streams.callbacks["stats"](_received(SimpleNamespace(iterations=4), 10.0))
    streams.callbacks["stats"](_received(SimpleNamespace(iterations=5), 10.5))
    probe.applied(None, 10.2, 10.3)
    probe.applied(None, 10.75, 10.8)
    assert probe.seconds == pytest.approx([0.2, 0.25]) and probe.iterations == []
    assert probe.unmatched == 1


def test_a_plant_that_reports_its_plan_age_is_measured_by_itself():
    plant = SimpleNamespace(plan_age=lambda: (0.004, 1))
    probe = live.plan_age_probe(plant, _FakeStreams(), "a-1", "zenoh")
    assert isinstance(probe, live.PlantReportedAge)
    probe.applied(plant, 0.0, 0.0)
    assert probe.summary()["p50_ms"] == pytest.approx(4.0)


def test_server_cpu_is_read_from_proc():
    seconds = live.process_cpu_seconds(os.getpid())
    if not Path("/proc/self/stat").exists():
        assert seconds is None
        return
    total = sum(os.times()[:2])
    assert seconds == pytest.approx(total, abs=0.05)
    assert live.process_cpu_seconds(2**22 + 12345) is None  # no such process
