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
                      "recede.protocol.home", "recede.tasks", "recede.server._deprecated"},
    "server/rpc": {"recede.v1", "recede.protocol", "recede.server.engine"},
    "server/streaming": {"recede.v1", "recede.protocol", "recede.server.engine"},
    "server/tools": {"recede.v1", "recede.protocol", "recede.server", "recede.client"},
    # recede.server._deprecated: for the deprecated aliases client/loop.py and client/bridge.py.
    "client": {"recede.v1", "recede.protocol", "recede.server._deprecated"},
}
# Imports that must stay inside functions (none since the plants moved to the tools).
LAZY_ONLY: dict[str, set[str]] = {}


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


def test_the_moved_plants_load_the_engine_only_when_asked_for():
    # (their warnings: test_deprecated_imports.py)
    loaded = _loaded_after("import warnings; warnings.simplefilter('ignore'); "
                           "import recede.client as c; c.RemotePlant, c.ZenohPlant")
    assert "mujoco" in loaded and "recede.server.tools.plants.zenoh_plant" in loaded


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


# Dependencies that no import statement shows, declared: (file, the module it reaches, how).
# Each must still be there (the file names the module) and point the allowed way.
HIDDEN = [
    ("server/engine/registry.py", "recede.tasks", "imports built-in tasks by name (importlib)"),
    ("client/agent.py", "recede.server.tools.cli", "start_server runs 'python -m' it"),
    ("client/__init__.py", "recede.server.tools.plants",
     "the moved plants' old names, deprecated, imported on first use"),
    ("server/__init__.py", "recede.server.engine", "its public names, imported on first use"),
    ("server/__init__.py", "recede.protocol.quat", "recede.server.quat, on first use"),
]
# Where a hidden dependency may point from each file's folder (a subprocess is no import).
HIDDEN_ALLOWED = {"server/engine": ALLOWED["server/engine"],
                  "client": {"recede.server.tools.cli", "recede.server.tools.plants"},
                  "server": {"recede.server.engine", "recede.protocol.quat"}}


@pytest.mark.parametrize(("path", "module", "how"), HIDDEN)
def test_hidden_dependencies_are_declared_and_point_one_way(path, module, how):
    assert module in (ROOT / path).read_text(), f"{path} no longer {how}: update HIDDEN"
    assert _within(module, HIDDEN_ALLOWED[str(Path(path).parent)]), (path, module)


def _deprecated_aliases() -> set[str]:
    """The old module paths kept for one release (files that call _deprecated.moved)."""
    out = set()
    for package in ("server", "client"):
        for path in (ROOT / package).rglob("*.py"):
            if "_deprecated.moved(" in path.read_text():
                rel = path.relative_to(ROOT / package).with_suffix("")
                parts = [p for p in rel.parts if p != "__init__"]
                out.add(".".join(["recede", package, *parts]))
    return out


# The folders beyond the packages: what each may import (tasks and their guide's example use
# recede.server's public names only, as a task author does).
OUTSIDE = {
    "tasks": {"recede.server", "recede.tasks"},
    "examples": {"recede.server", "recede.client", "recede.protocol", "recede.v1"},
    "benchmarks": {"recede.server", "recede.client", "recede.protocol", "recede.v1",
                   "recede.tasks"},
}


@pytest.mark.parametrize("folder", sorted(OUTSIDE))
def test_tasks_examples_and_benchmarks_import_what_they_may(folder):
    from recede import server

    deprecated = _deprecated_aliases()
    assert "recede.server.task" in deprecated  # the scan finds the aliases
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        if "node_modules" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("recede"):
                pairs = [(node.module, a.name) for a in node.names]
            elif isinstance(node, ast.Import):
                pairs = [(a.name, None) for a in node.names if a.name.startswith("recede")]
            else:
                continue
            for module, name in pairs:
                where = f"{path.relative_to(ROOT)} imports {module}" + (f".{name}" if name else "")
                if not _within(module, OUTSIDE[folder]):
                    bad.append(where)
                elif module in deprecated:
                    bad.append(where + " (a deprecated path)")
                elif folder != "benchmarks" and module == "recede.server" and (
                        name not in server.__all__):
                    bad.append(where + " (not one of recede.server's public names)")
                elif folder != "benchmarks" and _within(module, {"recede.server"}) and (
                        module != "recede.server"):
                    bad.append(where + " (task code imports recede.server's public names)")
    assert not bad


def test_the_server_package_exports_only_engine_and_protocol_names():
    from recede import server

    # Its imports are importlib calls on first use: the names it maps must be the engine's.
    assert set(server._EXPORTS) | {"quat"} == set(server.__all__)
    for name, module in server._EXPORTS.items():
        assert (ROOT / "server" / "engine" / f"{module}.py").is_file(), name
        assert name in (ROOT / "server" / "engine" / f"{module}.py").read_text(), name
