"""The task registry: task folders shipped in ``recede.tasks``, found on first use.

A task folder ``tasks/<name>/`` holds ``task.xml`` and ``residual.py`` defining exactly one
:class:`~recede.server.task.Task` subclass. Nothing is imported until a task is asked for.
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

from recede.server.errors import NotFoundError
from recede.server.planners import settings_by_prefix
from recede.server.spec import TaskSpecError, load_mjb, load_mjcf, parse_task_spec
from recede.server.task import Task

TASK_FILE = "task.xml"
RESIDUAL_MODULE = "residual"


@dataclass(frozen=True)
class TaskDefinition:
    """Where a task lives.

    Attributes:
        name: registry name (the folder's name).
        xml_path: the task file.
        module: the residual module's import name.
    """

    name: str
    xml_path: Path
    module: str

    def task_class(self) -> type[Task]:
        """Imports the residual module and returns its one ``Task`` subclass."""
        mod = importlib.import_module(self.module)
        classes = [
            c for _, c in inspect.getmembers(mod, inspect.isclass)
            if issubclass(c, Task) and c is not Task and c.__module__ == mod.__name__
        ]
        if len(classes) != 1:
            raise TaskSpecError(
                f"task '{self.name}': {self.module} must define exactly one Task subclass, "
                f"found {len(classes)}"
            )
        if classes[0].name != self.name:
            raise TaskSpecError(
                f"task '{self.name}': {classes[0].__name__}.name must be '{self.name}' (its "
                f"folder's name), got '{classes[0].name}'"
            )
        return classes[0]

    def load(self, xml: str | None = None, mjb: bytes | None = None) -> Task:
        """Compiles the task's model, parses its specification and builds the task.

        Args:
            xml: a replacement task MJCF as a string (defaults to the shipped file).
            mjb: a replacement compiled model (exclusive with ``xml``).

        Raises:
            TaskSpecError: the MJCF is malformed or breaks the task specification.
            NotFoundError: the model lacks a name the residual uses.
        """
        if mjb is not None:
            spec, model = load_mjb(mjb)
        else:
            spec, model = load_mjcf(path=self.xml_path) if xml is None else load_mjcf(xml=xml)
        task_spec = parse_task_spec(spec, model, settings_by_prefix())
        return self.task_class()(model, task_spec)


@lru_cache(maxsize=1)
def _builtin() -> dict[str, TaskDefinition]:
    root = resources.files("recede.tasks")
    out = {}
    for entry in sorted(root.iterdir(), key=lambda e: e.name):
        if entry.is_dir() and (entry / TASK_FILE).is_file() and (
            entry / f"{RESIDUAL_MODULE}.py"
        ).is_file():
            out[entry.name] = TaskDefinition(
                entry.name, Path(str(entry / TASK_FILE)),
                f"recede.tasks.{entry.name}.{RESIDUAL_MODULE}",
            )
    return out


def task_definitions() -> dict[str, TaskDefinition]:
    """All registered tasks by name."""
    return dict(_builtin())


def task_definition(name: str) -> TaskDefinition:
    """A task by name, matched case-insensitively (as MJPC's task ids).

    Raises:
        NotFoundError: listing the available tasks.
    """
    tasks = _builtin()
    for key, definition in tasks.items():
        if key.lower() == name.lower():
            return definition
    raise NotFoundError("task", name, tasks)


def load_task(name: str) -> Task:
    """Builds a registered task by name."""
    return task_definition(name).load()
