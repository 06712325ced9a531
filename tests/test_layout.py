"""The package's layout: import arrows point one way, the client is thin, packages are found.

Imports are checked in fresh interpreters, so nothing the test process already loaded hides
an import.
"""

from __future__ import annotations

import ast
import json
import runpy
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Subpackage folder -> the recede packages its modules may import (besides itself).
ALLOWED = {
    "proto/recede/protocol": {"recede.v1"},
    # recede.server._deprecated: for the deprecated alias recede.server.engine.quat only.
    "server/engine": {"recede.protocol.state", "recede.protocol.policy", "recede.protocol.quat",
                      "recede.tasks", "recede.server._deprecated"},
    "server/rpc": {"recede.v1", "recede.protocol", "recede.server.engine"},
    "server/streaming": {"recede.v1", "recede.protocol", "recede.server.engine"},
    "server/tools": {"recede.v1", "recede.protocol", "recede.server", "recede.client"},
    "client": {"recede.v1", "recede.protocol", "recede.server.engine"},
}
# The client's imports of the engine are local (inside the local-plant helpers' functions).
LAZY_ONLY = {"client": {"recede.server.engine", "recede.server.tools"}}


def _loaded_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; import json; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT / "tests")
    return set(json.loads(out.stdout))


def _prefixed(modules: set[str], *prefixes: str) -> set[str]:
    return {m for m in modules if any(m == p or m.startswith(p + ".") for p in prefixes)}


def test_the_client_loads_neither_the_engine_nor_mujoco():
    loaded = _loaded_after("import recede.client")
    assert not _prefixed(loaded, "recede.server", "recede.tasks", "mujoco")
    assert "grpc" in loaded and "recede.protocol.messages" in loaded  # it did load the client


def test_the_local_plant_helpers_load_mujoco_when_first_used():
    loaded = _loaded_after("import recede.client as c; c.RemotePlant, c.ZenohPlant")
    assert "mujoco" in loaded and "recede.client.bridge" in loaded


def test_the_engine_loads_neither_grpc_zenoh_nor_protobuf():
    loaded = _loaded_after("import recede.server.engine.agent, recede.server.engine.registry; "
                           "from recede.server import Agent, Task, load_task; "
                           "load_task('particle')")
    assert "recede.server.engine.planners.ilqg" in loaded
    assert not _prefixed(loaded, "grpc", "zenoh", "google.protobuf", "recede.v1",
                         "recede.server.rpc", "recede.server.streaming", "recede.server.tools",
                         "recede.client")


def _imports(path: Path) -> list[tuple[str, bool]]:
    """``(module, at top level)`` of every recede import in a file."""
    tree = ast.parse(path.read_text())
    top = set(map(id, tree.body))
    guarded = set()
    for node in tree.body:  # `if TYPE_CHECKING:` blocks import nothing at run time
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            guarded |= {id(n) for n in ast.walk(node)}
    out = []
    for node in ast.walk(tree):
        if id(node) in guarded:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("recede"):
            names = [node.module] if node.names[0].name == "*" else [
                f"{node.module}.{a.name}" for a in node.names]
            out += [(n, id(node) in top) for n in names]
        elif isinstance(node, ast.Import):
            out += [(a.name, id(node) in top) for a in node.names if a.name.startswith("recede")]
    return out


def _within(module: str, prefixes: set[str]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_imports_point_one_way(folder):
    own = "recede." + folder.replace("proto/recede/", "").replace("/", ".")
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for module, top in _imports(path):
            if _within(module, {own}):
                continue
            if not _within(module, ALLOWED[folder]):
                bad.append(f"{path.relative_to(ROOT)} imports {module}")
            elif top and _within(module, LAZY_ONLY.get(folder, set())):
                bad.append(f"{path.relative_to(ROOT)} imports {module} at module level")
    assert not bad


def _setup_module() -> dict:
    import setuptools

    original = setuptools.setup
    setuptools.setup = lambda **kwargs: None  # read setup.py's functions, build nothing
    try:
        return runpy.run_path(str(ROOT / "setup.py"))
    finally:
        setuptools.setup = original


def test_packages_are_discovered_without_a_list():
    found = set(_setup_module()["discover_packages"]())
    tasks = {f"recede.tasks.{p.parent.name}" for p in (ROOT / "tasks").glob("*/task.xml")}
    subpackages = {"recede.server." + p.parent.relative_to(ROOT / "server").as_posix()
                   .replace("/", ".") for p in (ROOT / "server").glob("*/**/__init__.py")}
    assert tasks and tasks <= found
    assert subpackages <= found
    assert {"recede.server", "recede.client", "recede.protocol", "recede.v1"} <= found
    assert not any("__pycache__" in p for p in found)


def test_a_new_task_folder_ships_without_editing_pyproject(tmp_path):
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    for folder in ("server", "client", "tasks", "proto/recede/v1", "proto/recede/protocol"):
        (tmp_path / folder).mkdir(parents=True)
    new = tmp_path / "tasks" / "my_reacher"  # no __init__.py: a task folder needs none
    new.mkdir()
    (new / "task.xml").write_text("<mujoco/>")
    (new / "residual.py").write_text("")
    (tmp_path / "tasks" / "my_reacher" / "__pycache__").mkdir()
    found = _setup_module()["discover_packages"](tmp_path)
    assert "recede.tasks.my_reacher" in found
    assert not any("__pycache__" in p for p in found)
