"""Waking the learning worker that ``den3d serve`` started as soon as a job is queued.

A worker finds queued jobs by polling the database every ``DEN3D_WORKER_POLL_S`` (0.25 s), so a
teach used to wait half a poll on average, and up to a whole one, before learning began. The
worker ``den3d serve`` supervises also gets the read end of a pipe (:class:`WakePipe`); the API
process writes one byte to it whenever a transaction that queued a job commits (a teach, a
correction, a change: :func:`storage.job_repository.on_job_queued`), and the worker's idle
wait (:class:`WakeListener`) returns at once. Bytes wait in the pipe until read, so a wake sent
while the worker starts or learns is not lost: its next idle wait returns at once, finds the job
and learns it.

The pipe only shortens the wait; the database stays the queue. Workers started on their own
(``den3d worker``, a fleet) have no pipe and keep polling, a worker that died leaves writes
failing quietly, and a full pipe means wakes are already pending.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select

log = logging.getLogger("den3d.wake")

WAKE_FD_ENV = "DEN3D_WORKER_WAKE_FD"
"""Names the inherited file descriptor a supervised worker waits on (set by ``den3d serve``)."""


class WakePipe:
    """Both ends of the pipe, held by the supervising process; the child inherits ``read_fd``."""

    def __init__(self) -> None:
        self.read_fd, self.write_fd = os.pipe()
        os.set_blocking(self.write_fd, False)  # a full pipe must never block a request
        os.set_inheritable(self.read_fd, True)
        self._closed = False

    def wake(self) -> None:
        """Tell the worker a job is queued (never blocks, never raises)."""
        if self._closed:
            return
        try:
            os.write(self.write_fd, b"!")
        except BlockingIOError:
            pass  # full: the worker has wakes it has not read yet
        except OSError as exc:
            log.debug("could not wake the learning worker: %s", exc)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self.read_fd, self.write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


class WakeListener:
    """The worker's end: :meth:`wait` returns early when woken."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)
        #: The write end is closed everywhere (``den3d serve`` is gone): wait by other means.
        self.eof = False

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> WakeListener | None:
        """The listener on the descriptor named by :data:`WAKE_FD_ENV`, if it names an open one."""
        raw = (os.environ if env is None else env).get(WAKE_FD_ENV, "")
        if not raw.isdigit():
            return None
        try:
            return cls(int(raw))
        except OSError as exc:
            log.warning("%s=%s is not an open descriptor (%s); polling only", WAKE_FD_ENV, raw, exc)
            return None

    def wait(self, timeout_s: float) -> bool:
        """Up to ``timeout_s``; True when woken (the pending wakes are read and dropped).

        Returns False at once after the write end has closed (:attr:`eof`)."""
        if self.eof:
            return False
        try:
            ready, _, _ = select.select([self.fd], [], [], timeout_s)
        except (OSError, ValueError):
            return False
        if not ready:
            return False
        try:
            while True:
                chunk = os.read(self.fd, 4096)
                if not chunk:
                    self.eof = True
                    return False
                if len(chunk) < 4096:
                    return True
        except BlockingIOError:
            return True
        except OSError:
            self.eof = True
            return False
