"""The task registry: built-in tasks, installed plugins and the user's own, found on first use.

Three sources, one namespace (names must not clash):

* built-in: the folders shipped in ``recede.tasks``;
* plugins: entry points in the group ``recede.tasks`` of installed distributions, each naming a
  module (``"mytasks"``) or a ``Task`` subclass (``"mytasks.arm:Arm"``);
* the user's: :func:`add_tasks` with a path (``recede serve --tasks PATH``): a task folder, a
  folder of task folders, a Python file, or an importable module's name.

A task folder ``<name>/`` holds ``task.xml`` and ``residual.py`` defining exactly one
:class:`~recede.server.engine.task.Task` subclass whose ``name`` is the folder's name. A module (a
plugin's, or a ``.py`` file) may define several ``Task`` subclasses; each names its MJCF with the
class attribute ``task_file``, relative to the module's file. Nothing is imported until a task is
asked for, except that modules are imported when added (to learn their tasks' names).
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import logging
import re
import sys
import threading
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType

from recede.server.engine.errors import NotFoundError
from recede.server.engine.planners import settings_by_prefix
from recede.server.engine.spec import TaskSpecError, load_mjb, load_mjcf, parse_task_spec
from recede.server.engine.task import Task

log = logging.getLogger("recede.server")

TASK_FILE = "task.xml"
RESIDUAL_MODULE = "residual"
ENTRY_POINT_GROUP = "recede.tasks"
# Held while a task's residual module is imported (see TaskDefinition._module).
_IMPORT_LOCK = threading.RLock()
_MODULE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


def _task_classes(module: ModuleType) -> list[type[Task]]:
    return [c for _, c in inspect.getmembers(module, inspect.isclass)
            if issubclass(c, Task) and c is not Task and c.__module__ == module.__name__]


def _import_file(path: Path, name: str) -> ModuleType:
    """Imports a Python file under a private module name.

    Its folder joins ``sys.path`` first, so it may import its neighbours.
    """
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise TaskSpecError(f"{path}: not an importable Python file")
    module = importlib.util.module_from_spec(spec)
    folder = str(path.parent)
    if folder not in sys.path:
        sys.path.append(folder)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as e:
        del sys.modules[name]
        raise TaskSpecError(f"{path}: importing it failed: {type(e).__name__}: {e}") from e
    return module


@dataclass(frozen=True)
class TaskDefinition:
    """Where a task lives.

    Attributes:
        name: registry name.
        xml_path: the task file.
        module: the residual module's import name.
        source: where it came from: ``"built-in"``, ``"plugin <entry point>"`` or a path.
        file: the module's file, when it is imported by path rather than by name.
        class_name: the Task subclass, when the module may define several.
    """

    name: str
    xml_path: Path
    module: str
    source: str = "built-in"
    file: Path | None = None
    class_name: str | None = None

    def _module(self) -> ModuleType:
        # Under the lock: a module another thread is still executing is already in sys.modules,
        # and read from there half-made it has no Task subclass yet (two agents of a task created
        # at once, on the server's threads).
        with _IMPORT_LOCK:
            if self.module in sys.modules:
                return sys.modules[self.module]
            if self.file is not None:
                return _import_file(self.file, self.module)
            return importlib.import_module(self.module)

    def task_class(self) -> type[Task]:
        """Imports the residual module and returns the task's ``Task`` subclass."""
        module = self._module()
        if self.class_name is not None:
            return getattr(module, self.class_name)
        classes = _task_classes(module)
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
            xml: a replacement task MJCF as a string (defaults to the task's file).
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


def _folder_definition(folder: Path, module: str, source: str, file: bool) -> TaskDefinition:
    return TaskDefinition(folder.name, folder / TASK_FILE, module, source,
                          file=folder / f"{RESIDUAL_MODULE}.py" if file else None)


def _is_task_folder(path) -> bool:
    return path.is_dir() and (path / TASK_FILE).is_file() and (
        path / f"{RESIDUAL_MODULE}.py").is_file()


def _module_definitions(module: ModuleType, source: str,
                        only: type[Task] | None = None) -> list[TaskDefinition]:
    """The tasks a module defines: Task subclasses with a ``task_file``."""
    if module.__file__ is None:
        raise TaskSpecError(f"{source}: module {module.__name__} has no file")
    base = Path(module.__file__).parent
    out = []
    for cls in [only] if only is not None else _task_classes(module):
        task_file = getattr(cls, "task_file", None)
        if not task_file:
            raise TaskSpecError(
                f"{source}: {cls.__name__} needs a class attribute task_file (its MJCF, relative "
                f"to {Path(module.__file__).name})")
        if not getattr(cls, "name", None):
            raise TaskSpecError(f"{source}: {cls.__name__} needs a class attribute name")
        xml = base / task_file
        if not xml.is_file():
            raise TaskSpecError(f"{source}: {cls.__name__}.task_file: no such file: {xml}")
        out.append(TaskDefinition(cls.name, xml, module.__name__, source,
                                  class_name=cls.__name__))
    if not out:
        raise TaskSpecError(f"{source}: module {module.__name__} defines no Task subclass")
    return out


@lru_cache(maxsize=1)
def _builtin() -> dict[str, TaskDefinition]:
    root = resources.files("recede.tasks")
    out = {}
    for entry in sorted(root.iterdir(), key=lambda e: e.name):
        if _is_task_folder(entry):
            out[entry.name] = _folder_definition(
                Path(str(entry)), f"recede.tasks.{entry.name}.{RESIDUAL_MODULE}", "built-in",
                file=False)
    return out


@lru_cache(maxsize=1)
def _plugins() -> dict[str, TaskDefinition]:
    """Tasks of installed distributions (entry points ``recede.tasks``).

    A broken one is logged and skipped, so one bad plugin cannot take the server down.
    """
    out: dict[str, TaskDefinition] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        source = f"plugin {ep.name} = {ep.value}"
        try:
            target = ep.load()
            if inspect.isclass(target) and issubclass(target, Task):
                found = _module_definitions(sys.modules[target.__module__], source, target)
            elif inspect.ismodule(target):
                found = _module_definitions(target, source)
            else:
                raise TaskSpecError(f"{source}: names neither a module nor a Task subclass")
        except Exception as e:
            log.warning("skipping task plugin %s: %s", ep.name, e)
            continue
        for definition in found:
            out.setdefault(definition.name, definition)
    return out


_user: dict[str, TaskDefinition] = {}
_user_lock = threading.Lock()


def _all() -> dict[str, TaskDefinition]:
    out = dict(_builtin())
    for name, definition in _plugins().items():
        if name in out:
            log.warning("task plugin '%s' (%s) clashes with a built-in task; ignored",
                        name, definition.source)
            continue
        out[name] = definition
    with _user_lock:
        out.update(_user)
    return out


def add_tasks(path: str | Path) -> list[str]:
    """Registers the user's tasks from a path.

    Args:
        path: a task folder (``task.xml`` + ``residual.py``), a folder of task folders, a
            Python file, or an importable module's name; in the last two, ``Task`` subclasses
            name their MJCF in ``task_file``.

    Returns:
        The names added.

    Raises:
        TaskSpecError: nothing usable at ``path``, a module that fails to import, or a name
            that clashes with a registered task.
    """
    text = str(path)
    path = Path(path).expanduser().resolve()
    source = str(path)
    if not path.exists() and _MODULE_NAME.fullmatch(text):
        try:  # an importable module's name, e.g. "mytasks.arm"
            module = importlib.import_module(text)
        except ImportError as e:
            raise TaskSpecError(f"--tasks {text}: no such path, and importing it as a module "
                                f"failed: {e}") from None
        found = _module_definitions(module, f"module {text}")
    elif _is_task_folder(path):
        found = [_folder_definition(path, f"recede_user_tasks.{path.name}.{RESIDUAL_MODULE}",
                                    source, file=True)]
    elif path.is_dir():
        found = [_folder_definition(p, f"recede_user_tasks.{p.name}.{RESIDUAL_MODULE}", source,
                                    file=True)
                 for p in sorted(path.iterdir()) if _is_task_folder(p)]
        if not found:
            raise TaskSpecError(f"--tasks {path}: no task folders in it (each needs {TASK_FILE} "
                                f"and {RESIDUAL_MODULE}.py)")
    elif path.is_file() and path.suffix == ".py":
        module = _import_file(path, f"recede_user_tasks.{path.stem}")
        found = _module_definitions(module, source)
    else:
        raise TaskSpecError(f"--tasks {path}: expected a task folder, a folder of task folders, "
                            "a .py file or an importable module name")
    existing = _all()
    for definition in found:
        other = existing.get(definition.name)
        if other is not None and other.xml_path != definition.xml_path:
            raise TaskSpecError(f"--tasks {path}: task '{definition.name}' clashes with the "
                                f"registered one from {other.source}")
    for definition in found:  # import now: a broken residual fails here, not on first use
        definition.task_class()
    with _user_lock:
        for definition in found:
            _user[definition.name] = definition
    return [d.name for d in found]


def task_definitions() -> dict[str, TaskDefinition]:
    """All registered tasks by name."""
    return _all()


def task_definition(name: str) -> TaskDefinition:
    """A task by name, matched case-insensitively, spaces as underscores.

    So MJPC's task ids name the same tasks: ``"Quadruped Flat"`` is ``quadruped_flat``,
    ``"Cartpole"`` is ``cartpole``.

    Raises:
        NotFoundError: listing the available tasks.
    """
    tasks = _all()
    wanted = "_".join(name.split()).lower()
    for key, definition in tasks.items():
        if key.lower() == wanted:
            return definition
    raise NotFoundError("task", name, tasks)


def load_task(name: str) -> Task:
    """Builds a registered task by name."""
    return task_definition(name).load()
