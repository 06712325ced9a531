"""The planning scheduler: bounded threads, jobs in turn, CPU shares, stopping and failures."""

from __future__ import annotations

import threading
import time

import pytest

from recede.server.engine import background
from recede.server.engine.background import PlanningScheduler, shared_scheduler

# A hang guard only: the jobs here take microseconds to milliseconds.
_DEADLINE_S = 30.0


class _Recorder:
    """Steps that record who ran, with which reserve, and how many ran at once."""

    def __init__(self, sleep_s: float = 0.0):
        self.lock = threading.Lock()
        self.calls: list[tuple[str, int]] = []
        self.running = 0
        self.most = 0
        self.sleep_s = sleep_s

    def step(self, name: str):
        def run(reserve: int) -> None:
            with self.lock:
                self.running += 1
                self.most = max(self.most, self.running)
                self.calls.append((name, reserve))
            time.sleep(self.sleep_s)
            with self.lock:
                self.running -= 1
        return run

    def wait_for(self, count: int) -> None:
        deadline = time.monotonic() + _DEADLINE_S
        while len(self.calls) < count:
            assert time.monotonic() < deadline, f"fewer than {count} iterations"
            time.sleep(0.001)


def test_one_thread_takes_the_jobs_in_turn():
    scheduler = PlanningScheduler(reserve_cpus=0, threads=1)
    recorder = _Recorder()
    gate = threading.Event()

    def first(reserve: int) -> None:  # holds the only thread until every job is queued
        gate.wait(_DEADLINE_S)
        recorder.step("a")(reserve)

    jobs = [scheduler.submit(first)]
    jobs += [scheduler.submit(recorder.step(name)) for name in "bc"]
    gate.set()
    recorder.wait_for(12)
    for job in jobs:
        job.stop()
    names = "".join(name for name, _ in recorder.calls[:12])
    assert names == "abc" * 4
    assert recorder.most == 1 and scheduler.jobs == 0


def test_at_most_threads_iterations_run_at_once():
    scheduler = PlanningScheduler(reserve_cpus=0, threads=2)
    recorder = _Recorder(sleep_s=0.002)
    jobs = [scheduler.submit(recorder.step(str(k))) for k in range(6)]
    recorder.wait_for(60)
    for job in jobs:
        job.stop()
    assert recorder.most <= 2
    assert len(scheduler._workers) == 2
    # Every job had its turns (round robin over six jobs, 60 iterations).
    counts = [sum(1 for name, _ in recorder.calls if name == str(k)) for k in range(6)]
    assert min(counts) >= 5


def test_the_cpus_are_shared_among_the_jobs_that_can_run(monkeypatch):
    # Four CPUs, none reserved, two threads: one job may use all four (its rollouts leave
    # none); with two or more jobs each iteration gets two and leaves two.
    monkeypatch.setattr(background, "available_cpus", lambda: 4)
    scheduler = PlanningScheduler(reserve_cpus=0, threads=2)
    assert (scheduler.cpus, scheduler.threads) == (4, 2)
    alone = _Recorder()
    job = scheduler.submit(alone.step("a"))
    alone.wait_for(3)
    together = _Recorder()
    others = [scheduler.submit(together.step(name)) for name in "bc"]
    together.wait_for(6)
    with together.lock:  # before any job stops: a job left alone gets all four again
        shared = list(together.calls)
    for j in [job, *others]:
        j.stop()
    assert {reserve for _, reserve in alone.calls[:3]} == {0}
    assert {reserve for _, reserve in shared} == {2}
    # A reserve comes off the machine's CPUs, and one CPU is always left to plan on.
    assert PlanningScheduler(reserve_cpus=1).cpus == 3
    assert PlanningScheduler(reserve_cpus=9).cpus == 1


def test_stop_waits_for_the_running_iteration():
    scheduler = PlanningScheduler(reserve_cpus=0, threads=1)
    entered, release, done = threading.Event(), threading.Event(), []

    def step(reserve: int) -> None:
        entered.set()
        release.wait(_DEADLINE_S)
        done.append(True)

    job = scheduler.submit(step)
    assert entered.wait(_DEADLINE_S)
    stopper = threading.Thread(target=job.stop)
    stopper.start()
    stopper.join(0.05)
    assert stopper.is_alive(), "stop returned while an iteration ran"
    release.set()
    stopper.join(_DEADLINE_S)
    assert not stopper.is_alive() and done == [True]
    assert not job.alive and job.join(0) and scheduler.jobs == 0


def test_a_failing_job_ends_alone(caplog):
    scheduler = PlanningScheduler(reserve_cpus=0, threads=1)
    recorder = _Recorder()
    failure = RuntimeError("planner failed")

    def bad(reserve: int) -> None:
        raise failure

    broken = scheduler.submit(bad)
    healthy = scheduler.submit(recorder.step("ok"))
    assert broken.join(_DEADLINE_S)
    recorder.wait_for(3)
    assert broken.error is failure and not broken.alive
    assert healthy.alive and healthy.error is None
    assert "background planning stopped: an iteration failed" in caplog.text
    healthy.stop()


def test_a_job_may_stop_itself_from_its_iteration():
    scheduler = PlanningScheduler(reserve_cpus=0, threads=1)
    calls = []

    def step(reserve: int) -> None:
        calls.append(reserve)
        job.stop()  # e.g. a listener that stops planning: must not wait for itself

    job = scheduler.submit(step)
    assert job.join(_DEADLINE_S)
    assert calls == [0] and job.error is None


@pytest.mark.parametrize("reserve", [0, 1])
def test_agents_with_the_same_reserve_share_a_scheduler(reserve):
    assert shared_scheduler(reserve) is shared_scheduler(reserve)
    assert shared_scheduler(reserve) is not shared_scheduler(reserve + 5)
    assert shared_scheduler(reserve).reserve_cpus == reserve
