"""The locks agree with ``pyproject.toml``: every declared dependency pinned inside its range.

``.ci/lock --check`` re-resolves the locks with uv (it needs the package index); this checks
offline what a hand edit of either file or of ``pyproject.toml`` most often breaks.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
# What CI tests the locks on (their header says the same).
ENVIRONMENT = {"python_version": "3.11", "python_full_version": "3.11.0", "sys_platform": "linux",
               "platform_system": "Linux", "platform_machine": "x86_64",
               "implementation_name": "cpython", "platform_python_implementation": "CPython"}


def _declared() -> list[Requirement]:
    """The core dependencies and the test extra, as pyproject.toml declares them."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = project["dependencies"] + project["optional-dependencies"]["test"]
    return [Requirement(r) for r in declared]


def _pins(lock: str) -> dict[str, Version]:
    """Name -> pinned version of the lines of ``lock`` that apply to CPython 3.11 on Linux."""
    pins = {}
    for line in (ROOT / lock).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        if req.marker is None or req.marker.evaluate(ENVIRONMENT):
            (spec,) = req.specifier
            assert spec.operator == "==", f"{lock}: {line!r} is not an exact pin"
            pins[canonicalize_name(req.name)] = Version(spec.version)
    return pins


@pytest.mark.parametrize("lock", ["requirements.lock", "requirements-lowest.lock"])
def test_each_declared_dependency_is_pinned_inside_its_range(lock):
    pins = _pins(lock)
    for req in _declared():
        name = canonicalize_name(req.name)
        assert name in pins, f"{lock} has no pin for {req.name} (run .ci/lock --keep)"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"{lock} pins {req.name}=={pins[name]}, outside pyproject.toml's {req.specifier}"


def test_every_declared_dependency_has_an_upper_bound():
    for req in _declared():
        assert any(s.operator in ("<", "==", "<=", "~=") for s in req.specifier), \
            f"{req.name} has no upper bound in pyproject.toml: bound it at what was tested"


def test_the_lowest_lock_pins_each_floor():
    pins = _pins("requirements-lowest.lock")
    for req in _declared():
        floors = [Version(s.version) for s in req.specifier if s.operator in (">=", "==")]
        if floors:
            assert pins[canonicalize_name(req.name)] == max(floors), req.name
    assert pins["mujoco"] == Version("4.0.1")
