"""Dynamic micro-batching: concurrent recognize requests share one backbone call.

Each API request runs in a threadpool thread (``run_in_threadpool``) and calls
:meth:`MicroBatcher.embed` with its own (n, ...) views. Requests queue; one of the calling
threads at a time is the *leader*: it takes the queued requests, concatenates up to
``max_size`` triplets, runs the backbone once and hands every caller its own rows. A CNN forward
pass over 8 triplets costs less than 8 single passes on CPU (weights stay in cache, wider GEMMs),
and 8 concurrent requests never run 8 backbones on 2 cores at once.

There is no batching thread: a request that finds no leader leads its own batch in its own
thread, so a lone client pays no thread hand-over (two context switches and a condition wake-up
each way, ~5 % of the API process's CPU in the issue-14 profile). When a leader's batch is done
and more requests are queued, it hands the lead to the oldest of them (one wake-up per batch, not
per request) and returns its own answer.

How long a leader waits for company is adaptive, so one client pays nothing:

* it never waits longer than ``max_wait_ms`` after the first queued request;
* it waits only while fewer requests are queued than were in flight together during the previous
  batch (a lone client, the usual case for one robot, is served at once; 8 closed-loop clients
  are gathered into batches of up to 8);
* requests that arrive while a batch is running are taken together as the next batch.

Errors stay per request: when a batched call fails (one request's views are invalid, say), each
request of that batch is re-run alone, so only the faulty one sees the exception. :meth:`close`
waits until the queued work is done; calls after it run inline, so shutdown never deadlocks a
caller.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

log = logging.getLogger("den3d.batching")

EmbedFn = Callable[[torch.Tensor], np.ndarray]


@dataclass
class BatchStats:
    """What the last call of one request saw: how it was batched and where its time went."""

    batch_size: int
    """Triplets in the backbone call this request's views went through."""
    queue_ms: float
    """From submission until its batch started (waiting for company or for the previous batch)."""
    embed_ms: float
    """The backbone call itself (shared by the whole batch)."""


@dataclass(eq=False)
class _Request:
    views: torch.Tensor
    submitted: float = field(default_factory=time.perf_counter)
    result: tuple[np.ndarray, BatchStats] | None = None
    error: BaseException | None = None
    # Set when the request is answered, or when it is handed the lead (answer still None).
    wake: threading.Event = field(default_factory=threading.Event)

    @property
    def rows(self) -> int:
        return int(self.views.shape[0])

    @property
    def answered(self) -> bool:
        return self.result is not None or self.error is not None

    def answer(self) -> tuple[np.ndarray, BatchStats]:
        if self.error is not None:
            raise self.error
        assert self.result is not None
        return self.result


class MicroBatcher:
    """Coalesce concurrent :meth:`embed` calls into one call of ``embed_fn``.

    ``max_size`` <= 1 disables batching (every call goes straight to ``embed_fn``);
    ``max_wait_ms`` bounds how long the first request of a batch waits for others (0: never wait,
    still batching whatever queued up while the previous batch ran).
    """

    def __init__(self, embed_fn: EmbedFn, *, max_size: int, max_wait_ms: float) -> None:
        if max_wait_ms < 0:
            raise ValueError(f"max_wait_ms must be >= 0, got {max_wait_ms}")
        self._embed_fn = embed_fn
        self.max_size = max(1, int(max_size))
        self.max_wait_s = max_wait_ms / 1000.0
        self._queue: deque[_Request] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._leading = False  # a caller's thread is gathering or running a batch
        self._gathering = False  # ... and waiting for company (arrivals notify it)
        self._in_flight = 0  # submitted and not yet answered
        self._peak_in_flight = 0  # the most in flight at once since the last batch started
        self._expected = 1  # how many requests the next batch waits for (adaptive)

    @property
    def enabled(self) -> bool:
        return self.max_size > 1

    @property
    def idle(self) -> bool:
        """Nothing queued and no batch running."""
        with self._cond:
            return not self._queue and not self._leading

    def embed(self, views: torch.Tensor) -> tuple[np.ndarray, BatchStats]:
        """Features of ``views`` (n, ...), possibly computed together with other callers'.

        Blocks until they are ready (the calling thread may run the batch itself); raises what
        ``embed_fn`` raised for these views alone.
        """
        if not self.enabled or self._closed:
            return self._direct(views)
        request = _Request(views)
        with self._cond:
            closed = self._closed  # it may have closed since the check above
            lead = False
            if not closed:
                self._queue.append(request)
                self._in_flight += 1
                self._peak_in_flight = max(self._peak_in_flight, self._in_flight)
                lead = not self._leading
                if lead:
                    self._leading = True
                elif self._gathering:
                    self._cond.notify()  # the leader may be waiting for this company
        if closed:
            return self._direct(views)
        try:
            if not lead:
                request.wake.wait()
            if not request.answered:  # led from the start, or handed the lead
                self._lead()
            return request.answer()
        finally:
            with self._cond:
                self._in_flight -= 1

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop taking work (later calls run inline) and wait for what is queued (idempotent)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._closed = True
            self._cond.notify_all()
            while self._queue or self._leading:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    log.warning("micro-batcher work did not finish within %.0f s", timeout_s)
                    return
                self._cond.wait(remaining)

    # ------------------------------------------------------------------ internals
    def _direct(self, views: torch.Tensor) -> tuple[np.ndarray, BatchStats]:
        t0 = time.perf_counter()
        out = self._embed_fn(views)
        return out, BatchStats(int(views.shape[0]), 0.0, (time.perf_counter() - t0) * 1000)

    def _lead(self) -> None:
        """Gather a batch from the front of the queue (the leader's own request is its head),
        run it, then hand the lead to the oldest request still queued, if any."""
        batch: list[_Request] = []
        try:
            batch = self._gather()
            self._execute(batch)
        finally:
            for request in batch:  # whatever went wrong, nobody in it is left waiting
                if not request.answered:
                    request.error = RuntimeError("the micro-batch stopped")
                    request.wake.set()
            successor = None
            with self._cond:
                if self._queue:
                    successor = self._queue[0]
                else:
                    self._leading = False
                    self._cond.notify_all()  # close() may be waiting for this
            if successor is not None:
                successor.wake.set()

    def _gather(self) -> list[_Request]:
        with self._cond:
            # Only wait for company that the recent past says is coming, and never past the
            # first request's deadline.
            deadline = self._queue[0].submitted + self.max_wait_s
            self._gathering = True
            try:
                while (
                    not self._closed
                    and self._rows() < self.max_size
                    and len(self._queue) < self._expected
                ):
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
            finally:
                self._gathering = False
            batch: list[_Request] = []
            rows = 0
            while self._queue:
                n = self._queue[0].rows
                if batch and rows + n > self.max_size:
                    break
                batch.append(self._queue.popleft())
                rows += n
            self._expected = max(1, min(self.max_size, self._peak_in_flight))
            self._peak_in_flight = self._in_flight
            return batch

    def _rows(self) -> int:
        return sum(r.rows for r in self._queue)

    def _execute(self, batch: list[_Request]) -> None:
        started = time.perf_counter()
        try:
            views = batch[0].views if len(batch) == 1 else torch.cat([r.views for r in batch])
            features = self._embed_fn(views)
        except Exception as exc:
            if len(batch) == 1:
                batch[0].error = exc
                batch[0].wake.set()
                return
            # Isolate the error: each request alone, so only the faulty one fails.
            for request in batch:
                self._execute([request])
            return
        embed_ms = (time.perf_counter() - started) * 1000
        offset = 0
        for request in batch:
            n = request.rows
            request.result = (
                features[offset : offset + n],
                BatchStats(int(features.shape[0]), (started - request.submitted) * 1000, embed_ms),
            )
            request.wake.set()
            offset += n
