"""The wake pipe between ``den3d serve`` and the worker it supervises (service/learning/wake.py)."""

from __future__ import annotations

import os
import sys
import time

from service.learning.supervisor import RestartPolicy, SupervisorState, WorkerSupervisor
from service.learning.wake import WAKE_FD_ENV, WakeListener, WakePipe


def test_a_wake_ends_the_wait_and_is_consumed() -> None:
    pipe = WakePipe()
    listener = WakeListener(pipe.read_fd)
    try:
        t0 = time.monotonic()
        assert listener.wait(0.05) is False  # nobody woke it: the whole timeout
        assert time.monotonic() - t0 >= 0.04
        pipe.wake()
        pipe.wake()
        assert listener.wait(5.0) is True
        assert listener.wait(0.01) is False  # both wakes were read in one go
    finally:
        pipe.close()


def test_wakes_never_block_even_when_nobody_reads() -> None:
    pipe = WakePipe()
    listener = WakeListener(pipe.read_fd)
    try:
        t0 = time.monotonic()
        for _ in range(200_000):  # far more than a pipe buffer holds
            pipe.wake()
        assert time.monotonic() - t0 < 30
        assert listener.wait(1.0) is True  # drained to the end
        assert listener.wait(0.01) is False
    finally:
        pipe.close()
    pipe.wake()  # after close: a quiet no-op


def test_a_closed_write_end_is_eof_not_a_busy_loop() -> None:
    read_fd, write_fd = os.pipe()
    listener = WakeListener(read_fd)
    os.close(write_fd)
    try:
        assert listener.wait(1.0) is False and listener.eof
        assert listener.wait(1.0) is False  # at once: the worker falls back to its own sleep
    finally:
        os.close(read_fd)


def test_from_env_needs_an_open_descriptor() -> None:
    assert WakeListener.from_env({}) is None
    assert WakeListener.from_env({WAKE_FD_ENV: "not-a-number"}) is None
    read_fd, write_fd = os.pipe()
    os.close(read_fd)
    os.close(write_fd)
    assert WakeListener.from_env({WAKE_FD_ENV: str(read_fd)}) is None


def test_the_supervised_child_inherits_the_pipe_and_is_woken() -> None:
    # A child that exits 0 only when woken within 60 s (7 when it has no pipe, 8 on timeout).
    child = (
        "import sys; from service.learning.wake import WakeListener; w = WakeListener.from_env(); "
        "sys.exit(7 if w is None else (0 if w.wait(60) else 8))"
    )
    policy = RestartPolicy(backoff_s=0.05, max_crashes=1, window_s=60)
    sup = WorkerSupervisor.for_command([sys.executable, "-c", child], dict(os.environ), policy)
    sup.start()
    try:
        sup.wake()
        assert sup.wait_for(SupervisorState.GIVEN_UP, 60)
        assert sup.status().last_exit_code == 0
    finally:
        sup.stop()
