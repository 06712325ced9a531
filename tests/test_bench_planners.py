"""``recede bench planners``: the task x planner table and its files."""

from __future__ import annotations

import json
from pathlib import Path

from recede.server.tools.cli import main


def test_the_table_has_a_row_per_task_and_planner(tmp_path, capsys):
    output, results = tmp_path / "BENCH.md", tmp_path / "planners.json"
    output.write_text("# Benchmarks\n\nkept text\n")
    code = main(["bench", "planners", "--tasks", "particle", "--planners", "sampling", "mppi",
                 "--duration", "0.3", "--seeds", "2", "--output", str(output),
                 "--json", str(results)])
    # 1: both planners suit the particle, and neither reaches its goal in 0.3 s.
    assert code == 1
    assert "below 90% where the README says the planner suits the task: sampling on particle " \
        "(0/2), mppi on particle (0/2)" in capsys.readouterr().err
    text = output.read_text()
    assert "kept text" in text and "## Planners x tasks in closed loop" in text
    assert "once per seed (2 seeds, 0-1)" in text
    rows = [line for line in text.splitlines() if line.startswith("| particle |")]
    assert [r.split("|")[2].strip() for r in rows] == ["mppi", "sampling"]  # by planner name
    assert [r.split("|")[3:5] for r in rows] == [[" yes ", " **0/2** "]] * 2
    pairs = json.loads(results.read_text())["runs"]
    assert [(r["task"], r["planner"]) for r in pairs] == [("particle", "mppi"),
                                                          ("particle", "sampling")]
    for r in pairs:
        assert (r["seeds"], r["successes"], r["held"]) == ([0, 1], 0, False)
        assert r["final_cost_min"] <= r["final_cost"] <= r["final_cost_max"]
        assert [run["seed"] for run in r["runs"]] == [0, 1]
        for run in r["runs"]:
            assert run["iterations"] >= 1 and run["iterations_per_second"] > 0
            assert abs(run["realtime_factor"] - run["sim_time"] / run["wall_time"]) < 1e-9
        # Seed 1 starts elsewhere, and plans with other noise: another trajectory.
        assert r["runs"][0]["final_cost"] != r["runs"][1]["final_cost"]
    # A second run of one pair replaces the section instead of adding another, redoes its row
    # (marked new) and keeps the other pair's, as written, with the date it ran on.
    first = {r.split("|")[2].strip(): r for r in rows}
    main(["bench", "planners", "--tasks", "particle", "--planners", "mppi", "--duration", "0.3",
          "--output", str(output), "--json", ""])
    text = output.read_text()
    assert text.count("## Planners x tasks") == 1
    rows = [line for line in text.splitlines() if line.startswith("| particle |")]
    assert [r.split("|")[2].strip() for r in rows] == ["mppi", "sampling"]
    assert rows[0].rstrip(" |").endswith("(new)") and "(new)" not in rows[1]
    assert rows[1] == first["sampling"]
    assert "- particle (sampling): " in text and "- particle (mppi): " in text
    assert "others are kept from earlier runs" in text


def test_unknown_names_are_usage_errors(capsys):
    assert main(["bench", "planners", "--planners", "nope", "--output", "", "--json", ""]) == 2
    assert "unknown planner(s) nope" in capsys.readouterr().err
    assert main(["bench", "planners", "--tasks", "nope", "--output", "", "--json", ""]) == 2
    assert main(["bench", "planners", "--seeds", "0", "--output", "", "--json", ""]) == 2
    assert "--seeds must be >= 1, got 0" in capsys.readouterr().err


def test_the_planners_the_readme_says_suit_a_task_are_the_ones_the_bench_holds():
    # The README's table "Which planner for which task" and SUITS say the same.
    from recede.server.engine.planners import PLANNERS
    from recede.server.tools.bench_planners import DEFAULT_TASKS, SUITS

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    table = readme.split("Which planner for which task", 1)[1].split("\n\n", 2)[1]
    claimed = {}
    for line in table.splitlines()[2:]:
        planner, *cells = [c.strip().strip("`") for c in line.strip("|").split("|")]
        claimed[planner] = tuple(t for t, c in zip(DEFAULT_TASKS, cells, strict=True)
                                 if c == "yes")
        assert all(c in ("yes", "no") for c in cells), line
    assert claimed == SUITS
    assert set(SUITS) == set(PLANNERS)
