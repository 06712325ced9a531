"""Background planning: a fixed set of threads that run the iterations of every planning agent.

Each agent that plans in the background hands :class:`PlanningScheduler` a job; the scheduler's
threads take the jobs in turn, one planner iteration at a time. So however many agents plan, at
most ``threads`` iterations run at once, and the CPUs the scheduler reserves stay free for
request handling and the plant.

Why not a thread per agent: on the project's 2-core machine, N planning threads made a
GetAction from a client wait for the CPU behind all of them (cartpole, p99 5 ms with one agent
planning, 52 ms with eight), whether the threads shared one process or not: eight busy processes
at the lowest priority (``nice 19``) still pushed an idle server's GetAction p99 from 2 to 19 ms.
The number of runnable planners is what counts, so the scheduler bounds it.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable

from recede.server.engine.rollout import available_cpus

log = logging.getLogger("recede.server")

# CPUs background planning leaves to request handling by default. Kept at one on the project's
# 2-core machine even though plants now call once per control step: a full `recede bench live`
# with none kept ran fewer iterations/s on 8 of 11 tasks (particle 436 -> 321, quadrotor
# 143 -> 122, walker 21 -> 18 over gRPC: the rollouts then compete with the plant and the
# server's own threads) for no more successes. `recede serve --reserve-cpus 0` gives the planners
# every CPU where the plant runs elsewhere.
BACKGROUND_RESERVED_CPUS = 1


class BackgroundPlanner:
    """One agent's background planning: a job the scheduler's threads run until it stops.

    ``rate()`` counts the iterations that ended within the last second. An iteration that raises
    ends the job: the error is logged and kept in ``error``, and the agent stops reporting that
    it plans. Made by :meth:`PlanningScheduler.submit`.

    Args:
        step: runs one planner iteration; called with the CPUs the rollouts should leave to
            others during it (see :meth:`PlanningScheduler.submit`).
        scheduler: the scheduler whose threads run it.
    """

    def __init__(self, step: Callable[[int], object], scheduler: PlanningScheduler):
        self._step = step
        self._scheduler = scheduler
        self._stopped = False
        self._running: threading.Thread | None = None  # the thread running an iteration
        self._times: collections.deque[float] = collections.deque()  # ends of recent iterations
        self.error: BaseException | None = None

    @property
    def alive(self) -> bool:
        """Whether the job still plans (not stopped, no iteration failed)."""
        return not self._stopped and self.error is None

    def _finished(self, now: float) -> None:
        # Holding the scheduler's lock.
        self._times.append(now)
        while now - self._times[0] > 1.0:
            self._times.popleft()

    def rate(self) -> float:
        """Iterations that ended within the last second."""
        now = time.perf_counter()
        with self._scheduler._cond:
            return float(sum(1 for t in self._times if now - t <= 1.0))

    def join(self, timeout: float | None = None) -> bool:
        """Waits until the job has ended (stopped or failed) and runs no iteration.

        Returns:
            Whether it has ended.
        """
        with self._scheduler._cond:
            return self._scheduler._cond.wait_for(
                lambda: not self.alive and self._running is None, timeout)

    def stop(self) -> None:
        """Ends the job and waits for its running iteration (unless called from within it)."""
        cond = self._scheduler._cond
        with cond:
            self._stopped = True
            self._scheduler._drop(self)
            cond.wait_for(lambda: self._running in (None, threading.current_thread()))


class PlanningScheduler:
    """A fixed set of planning threads shared by every agent that plans in the background.

    Jobs are taken in turn (round robin), one iteration each, so agents planning together share
    the threads fairly by iterations. During an iteration, the agent's rollouts may use the
    scheduler's CPUs (the machine's, less ``reserve_cpus``) divided among the jobs that can run
    at once.

    Args:
        reserve_cpus: CPUs left to other work (requests, a plant on the same machine).
        threads: planning threads; by default one per CPU not reserved (at least one).
    """

    def __init__(self, reserve_cpus: int = BACKGROUND_RESERVED_CPUS, threads: int | None = None):
        self.reserve_cpus = reserve_cpus
        self._machine = available_cpus()  # read once: not a system call per iteration
        self.cpus = max(1, self._machine - reserve_cpus)
        self.threads = self.cpus if threads is None else max(1, threads)
        self._cond = threading.Condition()
        self._ready: collections.deque[BackgroundPlanner] = collections.deque()
        self._jobs: set[BackgroundPlanner] = set()
        self._workers: list[threading.Thread] = []

    def submit(self, step: Callable[[int], object]) -> BackgroundPlanner:
        """Plans ``step`` back to back (with the other jobs) until the returned job stops.

        Args:
            step: one iteration; called with the number of CPUs its rollouts should leave to
                others (the machine's CPUs less this iteration's share).
        """
        job = BackgroundPlanner(step, self)
        with self._cond:
            self._jobs.add(job)
            self._ready.append(job)
            if len(self._workers) < min(self.threads, len(self._jobs)):
                worker = threading.Thread(target=self._work, daemon=True,
                                          name=f"recede-planner-{len(self._workers)}")
                self._workers.append(worker)
                worker.start()
            self._cond.notify_all()
        return job

    @property
    def jobs(self) -> int:
        """Jobs planning now."""
        with self._cond:
            return len(self._jobs)

    def _drop(self, job: BackgroundPlanner) -> None:
        # Holding the lock.
        self._jobs.discard(job)
        if job in self._ready:
            self._ready.remove(job)
        self._cond.notify_all()

    def _work(self) -> None:
        me = threading.current_thread()
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._ready)
                job = self._ready.popleft()
                job._running = me
                share = max(1, self.cpus // max(1, min(len(self._jobs), self.threads)))
            try:
                job._step(max(0, self._machine - share))
                failure = None
            except BaseException as e:  # the server keeps running; the agent stops planning
                log.exception("background planning stopped: an iteration failed")
                failure = e
            with self._cond:
                job._running = None
                if failure is None:
                    job._finished(time.perf_counter())
                else:
                    job.error = failure
                if job.alive:
                    self._ready.append(job)
                else:
                    self._drop(job)
                self._cond.notify_all()


_shared: dict[int, PlanningScheduler] = {}
_shared_lock = threading.Lock()


def shared_scheduler(reserve_cpus: int = BACKGROUND_RESERVED_CPUS) -> PlanningScheduler:
    """The process's scheduler for agents that leave ``reserve_cpus`` CPUs (made when first used).

    Agents with the same reserve share it, so however many plan in one server, their iterations
    run on one bounded set of threads.
    """
    with _shared_lock:
        if reserve_cpus not in _shared:
            _shared[reserve_cpus] = PlanningScheduler(reserve_cpus)
        return _shared[reserve_cpus]
