"""Module paths from before the restructure still import, with a warning, for one release.

Each old path warns once with a DeprecationWarning that names the new import (attributed to the
importing code) and gives the new modules' objects themselves; ``import recede.server`` and the
project's own code warn of nothing.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Old path -> the modules that replace it, the main one first (CHANGELOG.md lists the same).
MOVED = {
    "recede.client.bridge": ("recede.server.tools.plants.zenoh_plant",),
    "recede.client.loop": ("recede.server.tools.plants.grpc_plant",),
    "recede.server.agent": ("recede.server.engine.agent", "recede.protocol.home"),
    "recede.server.cli": ("recede.server.tools.cli",),
    "recede.server.conformance": ("recede.server.tools.conformance",),
    "recede.server.cost": ("recede.server.engine.cost",),
    "recede.server.demo": ("recede.server.tools.demo",),
    "recede.server.derivatives": ("recede.server.engine.derivatives",),
    "recede.server.engine.quat": ("recede.protocol.quat",),
    "recede.server.errors": ("recede.server.engine.errors",),
    "recede.server.norms": ("recede.server.engine.norms",),
    "recede.server.parameters": ("recede.server.engine.parameters",),
    "recede.server.planners": ("recede.server.engine.planners",),
    "recede.server.planners.base": ("recede.server.engine.planners.base",),
    "recede.server.planners.gradient": ("recede.server.engine.planners.gradient",),
    "recede.server.planners.ilqg": ("recede.server.engine.planners.ilqg",),
    "recede.server.planners.sampling": ("recede.server.engine.planners.sampling",),
    "recede.server.quat": ("recede.protocol.quat",),
    "recede.server.registry": ("recede.server.engine.registry",),
    "recede.server.riccati": ("recede.server.engine.riccati",),
    "recede.server.rollout": ("recede.server.engine.rollout",),
    "recede.server.serve": ("recede.server.tools.serve",),
    "recede.server.service": ("recede.server.rpc.service",),
    "recede.server.settings": ("recede.server.engine.settings",),
    "recede.server.spec": ("recede.server.engine.spec",),
    "recede.server.spline": ("recede.server.engine.spline",),
    "recede.server.state": ("recede.server.engine.state",),
    "recede.server.stream": ("recede.server.streaming.server",),
    "recede.server.tangent": ("recede.server.engine.tangent",),
    "recede.server.task": ("recede.server.engine.task",),
    "recede.server.taskbench": ("recede.server.tools.bench",),
    "recede.server.wire": ("recede.protocol.messages", "recede.server.rpc.convert",
                           "recede.server.streaming.payloads"),
    "recede.server.zenoh_config": ("recede.protocol.zenoh_config", "recede.protocol.streams"),
}

# Names the old modules had that live elsewhere now: old path -> {name: where it is}.
ELSEWHERE = {
    "recede.server.agent": {"AgentListener": "recede.server.engine.listeners",
                            "BACKGROUND_RESERVED_CPUS": "recede.server.engine.background",
                            "HOME_KEYFRAME": "recede.protocol.home"},
    "recede.server.planners.ilqg": {"FeedbackPolicy": "recede.protocol.policy",
                                    "feedback": "recede.protocol.policy"},
    "recede.server.spline": {"Interpolation": "recede.protocol.policy",
                             "SplinePolicy": "recede.protocol.policy"},
    "recede.server.state": {"State": "recede.protocol.state"},
    "recede.server.stream": {"STREAM_TYPES": "recede.protocol.streams"},
    "recede.server.wire": {"serialize": "recede.protocol.messages",
                           "settings_dict": "recede.server.rpc.convert",
                           "action_payload": "recede.server.streaming.payloads"},
    "recede.server.zenoh_config": {"agent_key": "recede.protocol.streams",
                                   "open_session": "recede.protocol.zenoh_config"},
}


def _import_afresh(old: str) -> list[warnings.WarningMessage]:
    """Imports ``old`` as if for the first time; returns the warnings it gave."""
    parent, _, child = old.rpartition(".")
    with warnings.catch_warnings():  # a deprecated parent package warns on its own
        warnings.simplefilter("ignore")
        for name in (parent, *MOVED[old]):
            importlib.import_module(name)
    sys.modules.pop(old, None)
    vars(sys.modules[parent]).pop(child, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        exec(compile(f"import {old}", __file__, "exec"), {})  # an import statement in this file
    return caught


def _star(module: str) -> dict:
    """What ``from module import *`` binds."""
    names: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        exec(f"from {module} import *", names)
    del names["__builtins__"]
    return names


def _shim_file(old: str) -> Path:
    package, _, rest = old.removeprefix("recede.").partition(".")
    path = ROOT / package / rest.replace(".", "/")
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def _public(module) -> list[str]:
    return getattr(module, "__all__", None) or [n for n in vars(module) if not n.startswith("_")]


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_path_warns_once_naming_the_new_import(old):
    caught = _import_afresh(old)
    assert [w.category for w in caught] == [DeprecationWarning], [str(w.message) for w in caught]
    message = str(caught[0].message)
    assert message.startswith(f"{old} is deprecated and will be removed in the next release; ")
    assert all(new in message for new in MOVED[old])
    assert caught[0].filename == __file__  # the importer's line, not the shim's


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_path_gives_the_new_modules_objects(old):
    _import_afresh(old)
    shim = sys.modules[old]
    modules = [importlib.import_module(new) for new in MOVED[old]]
    for i, module in enumerate(modules):
        for name in _public(module):
            if not any(hasattr(m, name) for m in modules[:i]):
                assert getattr(shim, name) is getattr(module, name), name
    for name, where in ELSEWHERE.get(old, {}).items():
        assert getattr(shim, name) is getattr(importlib.import_module(where), name), name
    star = {}
    for new in reversed(MOVED[old]):
        star.update(_star(new))
    assert _star(old).keys() == star.keys()
    assert all(value is star[name] for name, value in _star(old).items())
    with pytest.raises(AttributeError, match=f"module '{old}' has no attribute 'nothing'"):
        shim.nothing  # noqa: B018


def test_the_spellings_task_authors_followed():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from recede.server.quat import mul
        from recede.server.task import Rollout, Success, Task

    import recede.protocol.quat
    import recede.server.engine.task
    assert mul is recede.protocol.quat.mul
    assert Task is recede.server.engine.task.Task
    assert (Rollout, Success) == (recede.server.engine.task.Rollout,
                                  recede.server.engine.task.Success)


def test_the_package_and_the_projects_own_imports_warn_of_nothing():
    code = ("import sys, warnings; warnings.simplefilter('error'); "
            "import recede.server; from recede.server import quat, Task, Agent, load_task; "
            "warnings.resetwarnings(); "
            "import recede.client, recede.server.tools.cli, recede.server.tools.serve, "
            "recede.server.rpc.service, recede.server.streaming.server; load_task('particle'); "
            "print(' '.join(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT / "tests")
    assert out.stderr == ""
    assert not set(out.stdout.split()) & set(MOVED)


def test_no_code_of_the_project_imports_an_old_path():
    import recede.server

    shims = {_shim_file(old) for old in MOVED}
    bad = []
    for folder in ("server", "client", "proto/recede/protocol", "tasks", "examples", "benchmarks",
                   "docs", "tests"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path in shims or path == Path(__file__):
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    # `from recede.server import quat` is the package's attribute, not the shim
                    names = [node.module] + [f"{node.module}.{a.name}" for a in node.names
                                             if node.module != "recede.server"
                                             or a.name not in recede.server.__all__]
                else:
                    continue
                bad += [f"{path.relative_to(ROOT)}: {n}" for n in names if n in MOVED]
    assert not bad


def test_every_shim_is_one_call_and_listed_here():
    shims = {p for folder in ("server", "client") for p in (ROOT / folder).rglob("*.py")
             if "_deprecated.moved(" in p.read_text()}
    assert shims == {_shim_file(old) for old in MOVED}
    for old, new in MOVED.items():
        body = ast.parse(_shim_file(old).read_text()).body
        assert isinstance(body[0].value.value, str)  # the docstring, naming the new module
        assert MOVED[old][0] in body[0].value.value
        assert [ast.unparse(n) for n in body[1:]] == [
            "from recede.server import _deprecated",
            f"_deprecated.moved(globals(), {', '.join(map(repr, new))})"], old


@pytest.mark.parametrize("old, module, new", [
    ("RemotePlant", "recede.server.tools.plants.grpc_plant", "RemotePlant"),
    ("ZenohPlant", "recede.server.tools.plants.zenoh_plant", "ZenohPlant"),
    ("Policy", "recede.client", "PublishedPolicy"),
])
def test_the_clients_moved_and_renamed_names(old, module, new):
    import recede.client

    with pytest.warns(DeprecationWarning, match=rf"recede\.client\.{old} is deprecated.*"
                                                rf"use {module}\.{new}") as caught:
        got = getattr(recede.client, old)
    assert caught[0].filename == __file__
    assert got is getattr(importlib.import_module(module), new)
    assert old not in recede.client.__all__
    with pytest.raises(AttributeError, match="no attribute 'Nothing'"):
        recede.client.Nothing  # noqa: B018


def test_the_clients_agent_is_mjpcs_name_for_remote_agent():
    import recede.client

    assert recede.client.Agent is recede.client.RemoteAgent
    assert recede.client.RemoteAgent.__name__ == "RemoteAgent"
