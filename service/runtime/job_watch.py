"""Waiting for jobs on the event loop: one database look for every waiting request.

``POST /v1/teach?wait=true`` (and the admin changes' ``?wait=true``) answer when the job the
request queued has ended. Each waiting request used to poll its own job with a back-off up to
0.5 s, so a job that ended just after a look was noticed up to half a second late, and many
waiters meant many looks. A :class:`JobWatch` looks up every waited job in one query every
``interval_s`` while anyone waits (no thread is held in between), and wakes the waiters of the
jobs that ended: the delay is at most ``interval_s`` whatever the number of waiters.
"""

from __future__ import annotations

import asyncio
import logging
import weakref
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

from starlette.concurrency import run_in_threadpool

log = logging.getLogger("den3d.jobs")

#: How often the waited jobs are looked up while any request waits.
DEFAULT_INTERVAL_S = 0.05


class JobWatch:
    """Wakes ``wait(job_id)`` callers when ``finished(ids)`` says their job has ended.

    Waiters are kept per event loop (uvicorn runs one; a test client may start one per
    request), each loop with its own poller, so a future is only ever resolved by its loop."""

    def __init__(
        self,
        finished: Callable[[Collection[str]], set[str]],
        *,
        interval_s: float = DEFAULT_INTERVAL_S,
    ) -> None:
        self._finished = finished
        self.interval_s = interval_s
        self._loops: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, _LoopWaiters] = (
            weakref.WeakKeyDictionary()
        )

    @property
    def waiting(self) -> int:
        """Requests waiting now, on every loop (for tests and metrics)."""
        return sum(len(w) for state in list(self._loops.values()) for w in state.waiters.values())

    async def wait(self, job_id: str, timeout_s: float) -> bool:
        """Until the job has ended (True) or ``timeout_s`` passed (False)."""
        loop = asyncio.get_running_loop()
        state = self._loops.get(loop)
        if state is None:
            state = self._loops[loop] = _LoopWaiters()
        future: asyncio.Future[None] = loop.create_future()
        state.waiters.setdefault(job_id, []).append(future)
        if state.poller is None or state.poller.done():
            state.poller = loop.create_task(self._poll(state), name="den3d-job-watch")
        try:
            await asyncio.wait_for(future, timeout=max(0.0, timeout_s))
            return True
        except TimeoutError:
            return False
        finally:
            waiters = state.waiters.get(job_id, [])
            if future in waiters:
                waiters.remove(future)
            if not waiters:
                state.waiters.pop(job_id, None)

    async def _poll(self, state: _LoopWaiters) -> None:
        while state.waiters:
            ids = list(state.waiters)
            try:
                ended = await run_in_threadpool(self._finished, ids)
            except Exception as exc:  # the database may be down: waiters time out, say why
                log.warning("could not look up the jobs requests wait for: %s", exc)
                ended = set()
            for job_id in ended:
                for future in state.waiters.pop(job_id, []):
                    if not future.done():
                        future.set_result(None)
            if state.waiters:
                await asyncio.sleep(self.interval_s)


@dataclass
class _LoopWaiters:
    """One event loop's waiting futures per job id, and the task that polls for them."""

    waiters: dict[str, list[asyncio.Future[None]]] = field(default_factory=dict)
    poller: asyncio.Task[None] | None = None
