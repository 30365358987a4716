"""``den3d serve`` keeps the learning worker it started alive.

The worker is a separate process (learning must not compete with recognize inside one
interpreter), so it can die on its own: ``kill -9``, the OOM killer, a crash in native code.
:class:`WorkerSupervisor` restarts it with exponential backoff and a log line each time; the job
the dead worker held is re-claimed by the new one when its lease runs out
(:mod:`storage.job_repository`), so nothing is learned twice. After ``max_crashes`` exits within
``window_s`` it gives up, loudly: an error in the log, ``/readyz`` reports learning as degraded
with the reason, and ``den3d_worker_supervisor_given_up`` is 1. Recognize is not affected.

One supervisor per process is registered (:func:`current_supervisor`) so that the health
router can report it: ``den3d serve`` creates the app inside ``uvicorn.run`` and has no other
handle to pass it through.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from service.learning.wake import WAKE_FD_ENV, WakePipe
from service.settings import Settings

log = logging.getLogger("den3d.supervisor")


class SupervisorState(StrEnum):
    """Where the supervised worker is in its life."""

    RUNNING = "running"
    RESTARTING = "restarting"  # waiting out the backoff after an exit
    GIVEN_UP = "given_up"  # too many crashes in the window: no more restarts
    STOPPED = "stopped"  # stopped on purpose (shutdown), or never started


class WorkerHandle(Protocol):
    """What the supervisor needs of a child process (``subprocess.Popen`` has it)."""

    pid: int

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def send_signal(self, sig: int) -> None: ...

    def kill(self) -> None: ...


@dataclass(frozen=True)
class RestartPolicy:
    """Backoff and give-up rule; defaults are the settings' defaults."""

    backoff_s: float = 1.0
    backoff_max_s: float = 30.0
    max_crashes: int = 5
    window_s: float = 300.0

    def delay(self, recent_crashes: int) -> float:
        """Backoff before the restart that follows the ``recent_crashes``-th crash (>= 1)."""
        return float(min(self.backoff_max_s, self.backoff_s * 2 ** max(0, recent_crashes - 1)))


@dataclass(frozen=True)
class SupervisorStatus:
    """A snapshot for ``/readyz`` and ``/metrics``."""

    state: SupervisorState
    pid: int | None
    restarts: int
    last_exit_code: int | None
    detail: str | None


_current: WorkerSupervisor | None = None
_current_lock = threading.Lock()


def current_supervisor() -> WorkerSupervisor | None:
    """The supervisor started in this process, if any (``den3d serve`` with its own worker)."""
    return _current


class WorkerSupervisor:
    """Starts a worker process and restarts it whenever it exits until :meth:`stop`.

    ``spawn`` starts one worker process (tests pass a fake); ``clock`` is ``time.monotonic``.
    Exits count as crashes whatever the exit code: nobody but this supervisor should stop a
    supervised worker, so even a clean exit means the worker is missing.
    """

    def __init__(
        self,
        spawn: Callable[[], WorkerHandle],
        policy: RestartPolicy | None = None,
        *,
        stop_timeout_s: float = 60.0,
        poll_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
        wake_pipe: WakePipe | None = None,
    ) -> None:
        self._spawn = spawn
        self._wake_pipe = wake_pipe
        self.policy = policy or RestartPolicy()
        self._stop_timeout_s = stop_timeout_s
        self._poll_s = poll_s
        self._clock = clock
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._proc: WorkerHandle | None = None
        self._crashes: deque[float] = deque()
        self._state = SupervisorState.STOPPED
        self._restarts = 0
        self._last_exit: int | None = None
        self._detail: str | None = None
        self._thread: threading.Thread | None = None
        #: Set each time the supervisor changes state (tests wait on it).
        self.changed = threading.Condition(self._lock)

    @classmethod
    def for_command(
        cls,
        argv: Sequence[str],
        env: dict[str, str],
        policy: RestartPolicy,
        *,
        stop_timeout_s: float = 60.0,
    ) -> WorkerSupervisor:
        """Supervise ``argv`` run with ``env`` (a real child process), each child handed the
        read end of one wake pipe (service/learning/wake.py) that :meth:`wake` writes to."""
        pipe = WakePipe()
        child_env = {**env, WAKE_FD_ENV: str(pipe.read_fd)}

        def spawn() -> WorkerHandle:
            return subprocess.Popen(list(argv), env=child_env, pass_fds=(pipe.read_fd,))

        return cls(spawn, policy, stop_timeout_s=stop_timeout_s, wake_pipe=pipe)

    def wake(self) -> None:
        """A job is queued: end the worker's idle wait now (no-op without a wake pipe)."""
        if self._wake_pipe is not None:
            self._wake_pipe.wake()

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        """Start the worker and the thread that watches it; register as this process's."""
        global _current
        with self._lock:
            self._proc = self._spawn()
            self._set(SupervisorState.RUNNING, None)
            pid = self._proc.pid
        log.info("started learning worker pid %s", pid)
        self._thread = threading.Thread(
            target=self._watch, name="den3d-worker-supervisor", daemon=True
        )
        self._thread.start()
        with _current_lock:
            _current = self

    def stop(self) -> int | None:
        """Stop supervising; SIGTERM the worker (it finishes its job), SIGKILL after the timeout.

        Returns the worker's exit code (None if none was running).
        """
        global _current
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=self._poll_s * 5 + 1)
        with self._lock:
            proc = self._proc
            self._set(SupervisorState.STOPPED, "stopped with den3d serve")
        with _current_lock:
            if _current is self:
                _current = None
        try:
            if proc is None or proc.poll() is not None:
                return None if proc is None else proc.poll()
            proc.send_signal(signal.SIGTERM)
            try:
                return proc.wait(timeout=self._stop_timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("learning worker pid %s did not stop in time; killing it", proc.pid)
                proc.kill()
                return proc.wait(timeout=10)
        finally:
            if self._wake_pipe is not None:
                self._wake_pipe.close()

    def status(self) -> SupervisorStatus:
        with self._lock:
            pid = self._proc.pid if self._proc is not None and self._proc.poll() is None else None
            return SupervisorStatus(self._state, pid, self._restarts, self._last_exit, self._detail)

    def wait_for(self, state: SupervisorState, timeout: float) -> bool:
        """Block until the supervisor is in ``state`` (True) or ``timeout`` passes (False)."""
        with self.changed:
            return self.changed.wait_for(lambda: self._state == state, timeout)

    # ------------------------------------------------------------------ watching
    def _set(self, state: SupervisorState, detail: str | None) -> None:
        # Caller holds self._lock.
        self._state, self._detail = state, detail
        self.changed.notify_all()

    def _watch(self) -> None:
        while not self._stopping.is_set():
            with self._lock:
                proc = self._proc
            if proc is None:
                return
            code = proc.poll()
            if code is None:
                self._stopping.wait(self._poll_s)
                continue
            if self._stopping.is_set():
                return
            if not self._restart_after(proc.pid, code):
                return

    def _restart_after(self, pid: int, code: int) -> bool:
        """Handle one exit: back off and restart (True), or give up (False)."""
        now = self._clock()
        policy = self.policy
        self._crashes.append(now)
        while self._crashes and self._crashes[0] < now - policy.window_s:
            self._crashes.popleft()
        recent = len(self._crashes)
        how = f"killed by signal {-code}" if code < 0 else f"exited with code {code}"
        with self._lock:
            self._last_exit = code
            if recent >= policy.max_crashes:
                reason = (
                    f"learning worker crashed {recent} times within {policy.window_s:g} s "
                    f"(last: pid {pid} {how}); not restarting it. Queued jobs wait until a "
                    "worker runs: fix the cause and restart den3d serve, or start den3d worker"
                )
                self._set(SupervisorState.GIVEN_UP, reason)
                self._proc = None
                log.error("GIVING UP: %s", reason)
                return False
            delay = policy.delay(recent)
            self._set(
                SupervisorState.RESTARTING,
                f"learning worker pid {pid} {how}; restarting in {delay:g} s",
            )
        log.warning(
            "learning worker pid %s %s; restarting it in %.1f s (%d crash(es) within %g s; "
            "gives up at %d)",
            pid,
            how,
            delay,
            recent,
            policy.window_s,
            policy.max_crashes,
        )
        if self._stopping.wait(delay):
            return False
        try:
            fresh = self._spawn()
        except OSError as exc:
            log.error("could not restart the learning worker: %s", exc)
            with self._lock:
                self._proc = _Exited(pid)
            return True  # counts as another crash on the next round
        with self._lock:
            self._proc = fresh
            self._restarts += 1
            self._set(SupervisorState.RUNNING, None)
        log.warning("restarted learning worker: pid %s (restart %d)", fresh.pid, self._restarts)
        return True


class _Exited:
    """Stands in for a worker that could not even be spawned (counts as an exit with 1)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid

    def poll(self) -> int | None:
        return 1

    def wait(self, timeout: float | None = None) -> int:
        return 1

    def send_signal(self, sig: int) -> None:
        return None

    def kill(self) -> None:
        return None


def restart_policy(settings: Settings) -> RestartPolicy:
    """The restart rule ``den3d serve`` applies, from the ``DEN3D_WORKER_RESTART_*`` settings."""
    return RestartPolicy(
        backoff_s=settings.worker_restart_backoff_s,
        backoff_max_s=settings.worker_restart_backoff_max_s,
        max_crashes=settings.worker_restart_max_crashes,
        window_s=settings.worker_restart_window_s,
    )
