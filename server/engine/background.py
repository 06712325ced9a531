"""Background planning: a thread that runs an agent's planner iterations back to back."""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger("recede.server")

# CPUs background planning leaves to request handling by default (see Agent.start_planning).
# Kept at one on the project's 2-core machine even though plants now call once per control step:
# a full `recede bench live` with none kept ran fewer iterations/s on 8 of 11 tasks (particle
# 436 -> 321, quadrotor 143 -> 122, walker 21 -> 18 over gRPC: the rollouts then compete with
# the plant and the server's own threads) for no more successes. `recede serve --reserve-cpus 0`
# gives the planner every CPU where the plant runs elsewhere.
BACKGROUND_RESERVED_CPUS = 1


class BackgroundPlanner:
    """A thread that runs planner iterations back to back until stopped (or an iteration fails).

    ``rate()`` counts the iterations that ended within the last second. An iteration that raises
    ends the thread: the error is logged and kept in ``error``, and the agent stops reporting
    that it plans.

    Args:
        step: runs one planner iteration (the agent's ``planner_step``).
    """

    def __init__(self, step: Callable[[], object]):
        self._step = step
        self._stop = threading.Event()
        self._times: collections.deque[float] = collections.deque()  # ends of recent iterations
        self._times_lock = threading.Lock()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="recede-planner", daemon=True)
        self._thread.start()

    @property
    def alive(self) -> bool:
        """Whether the planning thread still runs."""
        return self._thread.is_alive()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._step()
                now = time.perf_counter()
                with self._times_lock:
                    self._times.append(now)
                    while now - self._times[0] > 1.0:
                        self._times.popleft()
        except BaseException as e:  # the server keeps running; the agent stops planning
            log.exception("background planning stopped: an iteration failed")
            self.error = e

    def rate(self) -> float:
        """Iterations that ended within the last second."""
        now = time.perf_counter()
        with self._times_lock:
            return float(sum(1 for t in self._times if now - t <= 1.0))

    def stop(self) -> None:
        """Asks the thread to stop and waits for its running iteration."""
        self._stop.set()
        self._thread.join()
