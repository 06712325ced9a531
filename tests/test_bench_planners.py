"""``recede bench planners``: the task x planner table and its files."""

from __future__ import annotations

import json

from recede.server.tools.cli import main


def test_the_table_has_a_row_per_task_and_planner(tmp_path, capsys):
    output, results = tmp_path / "BENCH.md", tmp_path / "planners.json"
    output.write_text("# Benchmarks\n\nkept text\n")
    code = main(["bench", "planners", "--tasks", "particle", "--planners", "sampling", "mppi",
                 "--duration", "0.3", "--output", str(output), "--json", str(results)])
    assert code == 0
    text = output.read_text()
    assert "kept text" in text and "## Planners x tasks in closed loop" in text
    rows = [line for line in text.splitlines() if line.startswith("| particle |")]
    assert [r.split("|")[2].strip() for r in rows] == ["sampling", "mppi"]
    runs = json.loads(results.read_text())["runs"]
    assert [(r["task"], r["planner"]) for r in runs] == [("particle", "sampling"),
                                                         ("particle", "mppi")]
    for r in runs:
        assert r["iterations"] >= 1 and r["iterations_per_second"] > 0
        assert abs(r["realtime_factor"] - r["sim_time"] / r["wall_time"]) < 1e-9
    # A second run replaces the section instead of adding another.
    main(["bench", "planners", "--tasks", "particle", "--planners", "mppi", "--duration", "0.3",
          "--output", str(output), "--json", ""])
    assert output.read_text().count("## Planners x tasks") == 1


def test_unknown_names_are_usage_errors(capsys):
    assert main(["bench", "planners", "--planners", "nope", "--output", "", "--json", ""]) == 2
    assert "unknown planner(s) nope" in capsys.readouterr().err
    assert main(["bench", "planners", "--tasks", "nope", "--output", "", "--json", ""]) == 2
