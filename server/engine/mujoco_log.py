"""MuJoCo's warnings into the server's log, rate-limited, and nothing into the working directory.

By default MuJoCo prints each warning and appends it to ``MUJOCO_LOG.TXT`` in the current
directory. A client can trigger warnings at will (an unstable model, a damaged mjb): about twenty
requests wrote 1,178 lines to stderr and 978 KB to that file. :func:`route_mujoco_warnings`
installs a handler (process-wide: MuJoCo has one) that logs them instead, at most
``per_kind`` of each kind per ``window_s``, then one line saying how many were left out.

A warning's kind is its text with the numbers taken out, so "Nan ... at DOF 3 ... Time = 1.2" and
the same at DOF 5 count together. The handler may run on MuJoCo's own threads (rollouts); it only
takes a lock and logs.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable

import mujoco

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")
# Kinds remembered at once: a flood of distinct texts must not grow the table without bound.
_MAX_KINDS = 1000


class WarningRouter:
    """A MuJoCo warning handler that logs each kind of warning at most so often.

    Args:
        logger: where warnings go (at WARNING level, prefixed ``MuJoCo:``).
        per_kind: warnings of one kind logged per window.
        window_s: the window (s).
        clock: seconds, monotonic (a parameter so tests need no real time).
    """

    def __init__(self, logger: logging.Logger, per_kind: int = 5, window_s: float = 60.0,
                 clock: Callable[[], float] = time.monotonic):
        self.logger, self.per_kind, self.window_s, self.clock = logger, per_kind, window_s, clock
        self._lock = threading.Lock()
        self._kinds: dict[str, list] = {}  # kind -> [window start, count, suppressed]

    def __call__(self, message: str) -> None:
        """Logs one MuJoCo warning, unless its kind was logged ``per_kind`` times already."""
        text = str(message).strip()
        kind = _NUMBER.sub("#", text)[:200]
        with self._lock:
            now = self.clock()
            entry = self._kinds.get(kind)
            if entry is not None and now - entry[0] > self.window_s:
                self._flush(kind, entry)
                entry = None
            if entry is None:
                if len(self._kinds) >= _MAX_KINDS:
                    for old, e in list(self._kinds.items()):
                        self._flush(old, e)
                    self._kinds.clear()
                entry = self._kinds[kind] = [now, 0, 0]
            entry[1] += 1
            if entry[1] <= self.per_kind:
                self.logger.warning("MuJoCo: %s", text[:1000])
            else:
                entry[2] += 1

    def _flush(self, kind: str, entry: list) -> None:
        if entry[2]:
            self.logger.warning("MuJoCo: %d more warning(s) like %r left out in %g s", entry[2],
                                kind, self.window_s)

    def flush(self) -> None:
        """Logs what was left out so far, and starts every window over."""
        with self._lock:
            for kind, entry in self._kinds.items():
                self._flush(kind, entry)
            self._kinds.clear()


def route_mujoco_warnings(logger: logging.Logger | None = None, **options) -> WarningRouter:
    """Sends MuJoCo's warnings (process-wide) to ``logger`` (default ``recede.server``).

    Args:
        logger: the logger.
        **options: :class:`WarningRouter` options.

    Returns:
        The installed handler.
    """
    router = WarningRouter(logger or logging.getLogger("recede.server"), **options)
    mujoco.set_mju_user_warning(router)
    return router
