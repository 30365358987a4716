"""WorkerSupervisor with fake processes: restart with exponential backoff, give up, stop."""

from __future__ import annotations

import itertools
import logging
import signal
import sys
import threading
import time

import pytest

from service.learning.learning_monitor import LearningSnapshot, assess
from service.learning.supervisor import (
    RestartPolicy,
    SupervisorState,
    WorkerSupervisor,
    current_supervisor,
)
from storage.tables import utcnow

_pids = itertools.count(1000)


class FakeWorker:
    """A process that runs until :meth:`die` (or a signal) and then reports an exit code."""

    def __init__(self) -> None:
        self.pid = next(_pids)
        self.code: int | None = None
        self.signals: list[int] = []
        self._exited = threading.Event()

    def die(self, code: int = -9) -> None:
        self.code = code
        self._exited.set()

    def poll(self) -> int | None:
        return self.code

    def wait(self, timeout: float | None = None) -> int:
        if not self._exited.wait(timeout):
            import subprocess

            raise subprocess.TimeoutExpired("fake", timeout or 0)
        assert self.code is not None
        return self.code

    def send_signal(self, sig: int) -> None:
        self.signals.append(sig)
        if sig == signal.SIGTERM:
            self.die(0)

    def kill(self) -> None:
        self.die(-9)


class Spawner:
    def __init__(self, *, fail: bool = False) -> None:
        self.spawned: list[FakeWorker] = []
        self.at: list[float] = []
        self.fail = fail

    def __call__(self) -> FakeWorker:
        worker = FakeWorker()
        self.spawned.append(worker)
        self.at.append(time.monotonic())
        if self.fail:
            worker.die(1)  # dies at once, like a worker with a bad configuration
        return worker


def wait_spawned(spawner: Spawner, n: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while len(spawner.spawned) < n:
        assert time.monotonic() < deadline, f"only {len(spawner.spawned)} of {n} spawns"
        time.sleep(0.01)


def test_backoff_doubles_and_is_capped() -> None:
    policy = RestartPolicy(backoff_s=1.0, backoff_max_s=5.0, max_crashes=10, window_s=60)
    assert [policy.delay(n) for n in range(1, 6)] == [1.0, 2.0, 4.0, 5.0, 5.0]


def test_a_killed_worker_is_restarted_with_a_log_line(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="den3d.supervisor")
    spawner = Spawner()
    sup = WorkerSupervisor(spawner, RestartPolicy(backoff_s=0.05, window_s=60), poll_s=0.01)
    sup.start()
    try:
        assert current_supervisor() is sup
        first = spawner.spawned[0]
        first.die(-9)
        wait_spawned(spawner, 2)
        assert sup.wait_for(SupervisorState.RUNNING, 5)
        status = sup.status()
        assert (status.state, status.restarts, status.last_exit_code) == ("running", 1, -9)
        assert status.pid == spawner.spawned[1].pid
        text = caplog.text
        assert f"learning worker pid {first.pid} killed by signal 9; restarting it in 0.1 s" in text
        assert f"restarted learning worker: pid {spawner.spawned[1].pid}" in text
    finally:
        sup.stop()
    assert current_supervisor() is None


def test_restarts_back_off_exponentially() -> None:
    spawner = Spawner(fail=True)
    policy = RestartPolicy(backoff_s=0.1, backoff_max_s=10, max_crashes=4, window_s=60)
    sup = WorkerSupervisor(spawner, policy, poll_s=0.005)
    sup.start()
    try:
        assert sup.wait_for(SupervisorState.GIVEN_UP, 10)
    finally:
        sup.stop()
    assert len(spawner.spawned) == 4  # the first start and 3 restarts, then it gave up
    gaps = [b - a for a, b in itertools.pairwise(spawner.at)]
    for gap, expected in zip(gaps, (0.1, 0.2, 0.4), strict=True):
        assert expected <= gap < expected + 0.25, gaps


def test_gives_up_loudly_after_max_crashes_in_the_window(
    caplog: pytest.LogCaptureFixture,
) -> None:
    spawner = Spawner(fail=True)
    policy = RestartPolicy(backoff_s=0.01, backoff_max_s=0.02, max_crashes=3, window_s=60)
    sup = WorkerSupervisor(spawner, policy, poll_s=0.005)
    sup.start()
    try:
        assert sup.wait_for(SupervisorState.GIVEN_UP, 10)
        time.sleep(0.1)
        assert len(spawner.spawned) == 3, "no restart after giving up"
        status = sup.status()
        assert status.state == SupervisorState.GIVEN_UP and status.pid is None
        assert status.detail and "crashed 3 times within 60 s" in status.detail
        errors = [r for r in caplog.records if r.levelno == logging.ERROR]
        assert errors and "GIVING UP" in errors[0].getMessage()
        # /readyz's learning field says so, even though a heartbeat might still look fresh.
        snap = LearningSnapshot(utcnow(), 1, 0, {"queued": 1}, utcnow(), 0)
        health = assess(snap, status)
        assert health.status == "degraded" and "not restarting" in (health.detail or "")
    finally:
        sup.stop()


def test_crashes_outside_the_window_do_not_count() -> None:
    clock = [0.0]
    spawner = Spawner()
    policy = RestartPolicy(backoff_s=0.01, backoff_max_s=0.01, max_crashes=2, window_s=10)
    sup = WorkerSupervisor(spawner, policy, poll_s=0.005, clock=lambda: clock[0])
    sup.start()
    try:
        for n in range(2, 6):  # one crash every 11 "seconds": never two within the window
            clock[0] += 11
            spawner.spawned[-1].die(1)
            wait_spawned(spawner, n)
            assert sup.wait_for(SupervisorState.RUNNING, 5)
        assert sup.status().restarts == 4
    finally:
        sup.stop()


def test_stop_terminates_the_worker_and_does_not_restart_it() -> None:
    spawner = Spawner()
    sup = WorkerSupervisor(spawner, RestartPolicy(backoff_s=0.01), poll_s=0.01)
    sup.start()
    worker = spawner.spawned[0]
    assert sup.stop() == 0
    assert worker.signals == [signal.SIGTERM]
    time.sleep(0.1)
    assert len(spawner.spawned) == 1 and sup.status().state == SupervisorState.STOPPED


def test_a_real_child_process_is_restarted() -> None:
    # The real Popen path: a child that exits at once is restarted and then given up on.
    policy = RestartPolicy(backoff_s=0.05, backoff_max_s=0.05, max_crashes=2, window_s=60)
    sup = WorkerSupervisor.for_command([sys.executable, "-c", "raise SystemExit(3)"], {}, policy)
    sup.start()
    try:
        assert sup.wait_for(SupervisorState.GIVEN_UP, 30)
        assert sup.status().restarts == 1 and sup.status().last_exit_code == 3
    finally:
        sup.stop()
