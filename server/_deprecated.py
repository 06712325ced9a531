"""Old module paths that still import, with a warning, for one release after they moved.

Each deprecated module is a file at its old path whose body is one call of :func:`moved`:
importing the old path warns, once, and the old module forwards every attribute to the new one,
so ``recede.server.task.Task is recede.server.engine.task.Task``. Importing
:mod:`recede.server` itself warns of nothing. The files go in the next release, and this module
with them (CHANGELOG.md lists them).
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import MutableMapping


def moved(namespace: MutableMapping[str, object], *new: str) -> None:
    """Makes the module whose globals are ``namespace`` a deprecated alias of ``new``.

    Warns with a :class:`DeprecationWarning` that names the new import, attributed to the code
    that imported the old path. Names are looked up in the ``new`` modules in order, so a module
    that was split forwards to each of its parts.

    Args:
        namespace: the old module's ``globals()``.
        *new: the import names of the modules that replace it.
    """
    old = namespace["__name__"]
    names = " or ".join(filter(None, (", ".join(new[:-1]), new[-1])))
    warnings.warn(f"{old} is deprecated and will be removed in the next release; "
                  f"import {names} instead", DeprecationWarning, stacklevel=3)
    modules = [importlib.import_module(name) for name in new]

    def __getattr__(name: str) -> object:
        for module in modules:
            if hasattr(module, name):
                return getattr(module, name)
        raise AttributeError(f"module {old!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | {name for module in modules for name in dir(module)})

    public = {name for module in modules for name in getattr(module, "__all__", None) or
              [n for n in vars(module) if not n.startswith("_")]}
    namespace.update(__getattr__=__getattr__, __dir__=__dir__, __all__=sorted(public))
