"""The recede command line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from recede.server.tools.cli import main


def test_tasks_lists_each_task(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "particle" in out and "cartpole" in out and "acrobot" in out
    assert "Vertical[1], Centered[1], Velocity[1], Control[1]" in out


def test_demo_writes_json_and_plot(tmp_path, capsys):
    out_json, out_png = tmp_path / "run.json", tmp_path / "run.png"
    code = main(["demo", "particle", "--duration", "1.5", "--json", str(out_json),
                 "--plot", str(out_png), "--seed", "3"])
    report = capsys.readouterr()
    data = json.loads(out_json.read_text())
    for key in ("task", "planner", "sim_time", "wall_time", "realtime_factor", "final_cost",
                "success"):
        assert key in data
    assert data["task"] == "particle" and data["planner"] == "sampling"
    assert data["sim_time"] == pytest.approx(1.5)
    # Seeded and synchronous, so deterministic: 1.5 s reaches the first goal (at about 1 s).
    assert data["success"] is True and code == 0
    assert "real-time factor" in report.out and "planner iteration(s)" in report.out
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_that_fails_its_criterion_exits_1(tmp_path, capsys):
    # 0.3 s is too short for the particle to reach its goal at all (the force limit bounds it;
    # see tests/test_cli_options.py::test_particle_cannot_succeed_that_fast).
    out_json = tmp_path / "run.json"
    code = main(["demo", "particle", "--duration", "0.3", "--json", str(out_json)])
    assert code == 1
    data = json.loads(out_json.read_text())
    assert data["success"] is False and data["success_reason"]
    assert "success: NO - reached 0 goal(s)" in capsys.readouterr().out


def test_demo_settings_and_errors(capsys):
    assert main(["demo", "nosuchtask"]) == 2
    assert "task 'nosuchtask' not found; available:" in capsys.readouterr().err
    assert main(["demo", "particle", "--set", "sampling_trajectorie=3", "--duration", "0.1"]) == 2
    assert "unknown setting 'sampling_trajectorie'" in capsys.readouterr().err
    assert main(["demo", "particle", "--duration", "-1"]) == 2
    with pytest.raises(SystemExit):
        main(["demo", "particle", "--set", "oops"])


def test_console_script_help():
    out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "demo", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert "--iterations" in out and "--json" in out and "--plot" in out
