"""The user's own tasks: folders, folders of folders, Python files, installed plugins."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from recede.server.engine import registry
from recede.server.engine.spec import TaskSpecError
from recede.server.tools.conformance import check_task

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "tasks"
TIMEOUT = 120

# A minimal task as one Python file: the class names its MJCF in task_file.
MODULE = '''
"""Slider: a mass on a rail moves to the origin (a one-file user task)."""

import numpy as np

from recede.server.engine.task import Task


class Slider(Task):
    """A damped slider driven to x = 0."""

    name = "slider"
    task_file = "slider.xml"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._x = self.joint_qpos("x")

    def residual(self, rollout, params):
        return np.stack([rollout.qpos[..., self._x], rollout.ctrl[..., 0]], axis=-1)
'''

SLIDER_XML = """
<mujoco model="slider">
  <worldbody>
    <body name="mass"><joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <geom type="sphere" size="0.05"/></body>
  </worldbody>
  <actuator><motor name="push" joint="x" ctrlrange="-1 1"/></actuator>
  <custom><numeric name="agent_horizon" data="0.3"/></custom>
  <sensor>
    <user name="Position" dim="1" user="0 1 0 10"/>
    <user name="Control" dim="1" user="0 0.01 0 1"/>
  </sensor>
  <keyframe><key name="home" qpos="0.5"/></keyframe>
</mujoco>
"""


@pytest.fixture(autouse=True)
def fresh_registry():
    """Each test starts with only the built-in tasks (user tasks are process-wide)."""
    yield
    with registry._user_lock:
        registry._user.clear()


def _slider_module(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "slider.xml").write_text(SLIDER_XML)
    path = folder / "slider_task.py"
    path.write_text(MODULE)
    return path


def test_a_task_folder_wrapping_an_existing_model():
    # The example includes robot.xml unchanged and adds a target, cost terms and settings.
    assert registry.add_tasks(EXAMPLES / "reacher") == ["reacher"]
    definition = registry.task_definition("Reacher")
    assert definition.source == str((EXAMPLES / "reacher").resolve())
    report = check_task("reacher")
    assert report.planner == "sampling" and report.terms == 3


def test_a_folder_of_task_folders():
    assert registry.add_tasks(EXAMPLES) == ["reacher"]
    assert "reacher" in registry.task_definitions()


def test_a_python_file_with_task_file(tmp_path):
    path = _slider_module(tmp_path / "mine")
    assert registry.add_tasks(path) == ["slider"]
    check_task("slider")


def test_an_importable_module_by_name(tmp_path, monkeypatch):
    _slider_module(tmp_path / "pkg" / "mytasks")
    (tmp_path / "pkg" / "mytasks" / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path / "pkg"))
    assert registry.add_tasks("mytasks.slider_task") == ["slider"]
    assert registry.task_definition("slider").source == "module mytasks.slider_task"
    with pytest.raises(TaskSpecError, match="importing it as a module failed"):
        registry.add_tasks("no_such_module_here")


def test_bad_paths_and_clashes_are_explained(tmp_path):
    with pytest.raises(TaskSpecError, match="expected a task folder"):
        registry.add_tasks(tmp_path / "missing.xml")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(TaskSpecError, match="no task folders in it"):
        registry.add_tasks(empty)
    clash = tmp_path / "cartpole"
    shutil.copytree(EXAMPLES / "reacher", clash)
    with pytest.raises(TaskSpecError, match="clashes with the registered one from built-in"):
        registry.add_tasks(clash)
    broken = tmp_path / "broken"
    shutil.copytree(EXAMPLES / "reacher", broken)
    (broken / "residual.py").write_text("this is not python(\n")
    with pytest.raises(TaskSpecError, match="importing it failed: SyntaxError"):
        registry.add_tasks(broken)
    nameless = tmp_path / "nameless.py"
    nameless.write_text("from recede.server.engine.task import Task\n\n"
                        "class A(Task):\n    name = 'a'\n")
    with pytest.raises(TaskSpecError, match="needs a class attribute task_file"):
        registry.add_tasks(nameless)


def test_an_installed_plugin_through_its_entry_point(tmp_path):
    # A distribution on the path with an entry point in the group "recede.tasks", the way
    # `pip install` leaves one: no import of ours names it.
    package = tmp_path / "site" / "slider_plugin"
    _slider_module(package)
    (package / "__init__.py").write_text("")
    info = tmp_path / "site" / "slider_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: slider-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[recede.tasks]\nslider = slider_plugin.slider_task:Slider\n")
    env = {"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"}
    run = [sys.executable, "-m", "recede.server.tools.cli"]
    listed = subprocess.run(run + ["tasks", "-v"], capture_output=True, text=True, env=env,
                            timeout=TIMEOUT)
    assert listed.returncode == 0, listed.stderr
    line = next(x for x in listed.stdout.splitlines() if x.startswith("slider "))
    assert "plugin slider = slider_plugin.slider_task:Slider" in line
    demo = subprocess.run(run + ["demo", "slider", "--duration", "0.2"], capture_output=True,
                          text=True, env=env, timeout=TIMEOUT)
    assert demo.returncode == 0, demo.stderr
    assert "task slider" in demo.stdout


def test_a_broken_plugin_is_skipped_with_a_warning(tmp_path):
    info = tmp_path / "broken_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[recede.tasks]\nnope = no_such_module\n")
    out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "tasks"],
                         capture_output=True, text=True, timeout=TIMEOUT,
                         env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0 and "cartpole" in out.stdout
    assert "skipping task plugin nope" in out.stderr


def test_serve_and_demo_take_tasks_paths():
    from recede.client import Agent, start_server

    proc, address = start_server("--no-zenoh", "--tasks", str(EXAMPLES / "reacher"))
    try:
        with Agent("reacher", server_address=address) as agent:
            assert agent.description.task_id == "reacher"
            assert agent.planner_step().iterations == 1
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    demo = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "demo", "reacher",
                           "--tasks", str(EXAMPLES / "reacher"), "--duration", "0.5"],
                          capture_output=True, text=True, timeout=TIMEOUT)
    # Seeded and synchronous: 0.5 s reaches no target (the criterion wants 2), so exit 1.
    assert demo.returncode == 1 and "task reacher" in demo.stdout, demo.stderr
    assert "success: NO - reached 0 target(s)" in demo.stdout
    missing = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "demo", "reacher",
                              "--tasks", "/nonexistent/place"], capture_output=True, text=True,
                             timeout=TIMEOUT)
    assert missing.returncode == 2 and "expected a task folder" in missing.stderr


def test_tasks_check_command():
    out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "tasks", "--check",
                          "--tasks", str(EXAMPLES), "reacher", "particle"],
                         capture_output=True, text=True, timeout=TIMEOUT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("ok   reacher: sampling, 3 terms")


def test_bench_tasks_writes_its_section(tmp_path):
    report = tmp_path / "BENCHMARKS.md"
    report.write_text("# Benchmarks\n\nkept text\n")
    out = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "bench", "tasks",
                          "--tasks", "particle", str(EXAMPLES / "reacher"), "--duration", "0.3",
                          "--output", str(report), "--json", str(tmp_path / "tasks.json")],
                         capture_output=True, text=True, timeout=TIMEOUT)
    # 1: a task failed its criterion, certainly: particle cannot reach its goal in 0.3 s
    # (tests/test_cli_options.py::test_particle_cannot_succeed_that_fast).
    assert out.returncode == 1, out.stderr
    text = report.read_text()
    assert "kept text" in text and "| particle | sampling |" in text and "| reacher |" in text
    assert "Machine:" in text
    again = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "bench", "tasks",
                            "--tasks", "particle", "--duration", "0.3", "--output", str(report),
                            "--json", str(tmp_path / "tasks.json")],
                           capture_output=True, text=True, timeout=TIMEOUT)
    assert again.returncode == 1, again.stderr  # particle alone, as short: fails again
    text = report.read_text()
    assert text.count("recede bench tasks: begin") == 1  # replaced, not appended
    assert "| reacher |" in text  # a partial run keeps the other tasks' rows
    unknown = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "bench", "tasks",
                              "--tasks", "nope"], capture_output=True, text=True, timeout=TIMEOUT)
    assert unknown.returncode == 2 and "unknown task(s) nope" in unknown.stderr


def test_guide_example_is_in_the_readme():
    # The README's "Write your own task" walks through examples/tasks/reacher: keep them one.
    readme = (REPO / "README.md").read_text()
    assert "## Write your own task" in readme
    for name in ("robot.xml", "task.xml", "residual.py"):
        assert f"examples/tasks/reacher/{name}" in readme
    body = (EXAMPLES / "reacher" / "residual.py").read_text()
    assert "class Reacher(Task)" in body


def test_a_task_imported_by_two_threads_at_once_is_whole_for_both(tmp_path):
    # Two agents of a task not yet imported, created at once (the server's threads): the
    # residual module is in sys.modules while the first thread still executes it, and the
    # second must wait for it rather than find no Task subclass in the half-made module.
    folder = tmp_path / "slow_slider"
    folder.mkdir()
    (folder / "task.xml").write_text(SLIDER_XML)
    (folder / "residual.py").write_text(
        "import time\ntime.sleep(0.3)  # a residual module slow to import\n"
        + MODULE.replace('"slider"', '"slow_slider"').replace('task_file = "slider.xml"', ""))
    definition = registry.TaskDefinition("slow_slider", folder / "task.xml",
                                         "recede_user_tasks.slow_slider_race.residual",
                                         str(folder), file=folder / "residual.py")
    results: list[object] = []

    def load() -> None:
        try:
            results.append(definition.task_class())
        except Exception as e:  # the race's symptom, reported by the assert below
            results.append(e)

    threads = [threading.Thread(target=load) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(TIMEOUT)
    assert len(results) == 2
    assert all(isinstance(r, type) and r.name == "slow_slider" for r in results), results
