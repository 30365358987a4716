"""Dynamic micro-batching: concurrent recognize requests share one backbone call.

Each API request runs in a threadpool thread (``run_in_threadpool``) and calls
:meth:`MicroBatcher.embed` with its own (n, 3, S, S) views. One batching thread takes the queued
requests, concatenates up to ``max_size`` triplets, runs the backbone once and hands every caller
its own rows. A CNN forward pass over 8 triplets costs far less than 8 single passes on CPU
(weights stay in cache, wider GEMMs), so 8 robots cost less than 8x one robot.

A request that finds the batcher idle (nothing queued, no batch running) runs its backbone call
inline, in its own thread: a lone client pays no hand-over to the batching thread and back (two
condition wake-ups each way, ~5 % of the API process's CPU in a profile). Requests that
arrive while such a call (or a batch) runs queue for the batching thread, which starts when it
ends; under steady concurrency the batching thread runs batch after batch, as before. (Letting
callers lead batches in turn, with no batching thread, was measured too: it lost 5-15 % of the
throughput at 8 clients, because the next leader had to win the GIL from the threads just
answered before the next backbone call could start.)

How long the batching thread waits for company is adaptive, so one client pays nothing:

* it never waits longer than ``max_wait_ms`` after the first queued request;
* it waits only while fewer requests are queued than were in flight together during the previous
  batch (a lone client, the usual case for one robot, is served at once; 8 closed-loop clients
  are gathered into batches of ~8);
* requests that arrive while a batch is running are taken together as the next batch.

Errors stay per request: when a batched call fails (one request's views are invalid, say), each
request of that batch is re-run alone, so only the faulty one sees the exception. :meth:`close`
finishes the queued work and stops the thread; calls after it run inline, so shutdown never
deadlocks a caller.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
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


@dataclass
class _Request:
    views: torch.Tensor
    submitted: float = field(default_factory=time.perf_counter)
    future: Future[tuple[np.ndarray, BatchStats]] = field(default_factory=Future)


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
        self._queue: list[_Request] = []
        self._cond = threading.Condition()
        self._closed = False
        self._in_flight = 0  # submitted and not yet answered
        self._peak_in_flight = 0  # the most in flight at once since the last batch started
        self._expected = 1  # how many requests the next batch waits for (adaptive)
        self._busy = False  # a backbone call (inline or a batch) is running
        self._thread: threading.Thread | None = None
        if self.enabled:
            self._thread = threading.Thread(
                target=self._run, name="den3d-micro-batcher", daemon=True
            )
            self._thread.start()

    @property
    def enabled(self) -> bool:
        return self.max_size > 1

    def embed(self, views: torch.Tensor) -> tuple[np.ndarray, BatchStats]:
        """Features of ``views`` (n, 3, S, S), possibly computed together with other callers'.

        Blocks until they are ready; raises what ``embed_fn`` raised for these views alone.
        """
        if not self._accepting():
            return self._direct(views)
        request = _Request(views)
        with self._cond:
            closed = self._closed  # it may have closed since the check above
            if not closed:
                self._in_flight += 1
                self._peak_in_flight = max(self._peak_in_flight, self._in_flight)
                inline = not self._busy and not self._queue
                if inline:
                    self._busy = True  # the batching thread waits for this call
                else:
                    self._queue.append(request)
                    self._cond.notify_all()
        if closed:
            return self._direct(views)
        try:
            if inline:
                try:
                    return self._direct(views)
                finally:
                    with self._cond:
                        self._busy = False
                        if self._queue:
                            self._cond.notify_all()  # company arrived meanwhile: its turn
            return request.future.result()
        finally:
            with self._cond:
                self._in_flight -= 1

    def close(self, timeout_s: float = 30.0) -> None:
        """Run what is queued, then stop the batching thread (idempotent)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("micro-batcher thread did not stop within %.0f s", timeout_s)

    # ------------------------------------------------------------------ internals
    def _accepting(self) -> bool:
        return self.enabled and not self._closed

    def _direct(self, views: torch.Tensor) -> tuple[np.ndarray, BatchStats]:
        t0 = time.perf_counter()
        out = self._embed_fn(views)
        return out, BatchStats(int(views.shape[0]), 0.0, (time.perf_counter() - t0) * 1000)

    def _run(self) -> None:
        try:
            while True:
                batch = self._next_batch()
                if batch is None:
                    return
                try:
                    self._execute(batch)
                finally:
                    with self._cond:
                        self._busy = False
        finally:
            # Whatever stopped the thread, nobody may be left waiting on it.
            with self._cond:
                self._closed = True
                stranded, self._queue = self._queue, []
            for request in stranded:
                if not request.future.done():
                    request.future.set_exception(RuntimeError("the micro-batcher stopped"))

    def _next_batch(self) -> list[_Request] | None:
        """Wait for work; gather a batch; None once closed and drained."""
        with self._cond:
            while not self._queue or self._busy:
                if self._closed and not self._queue:
                    return None
                self._cond.wait()
            # Only wait for company that the recent past says is coming, and never past the
            # first request's deadline.
            deadline = self._queue[0].submitted + self.max_wait_s
            while (
                not self._closed
                and self._rows(self._queue) < self.max_size
                and len(self._queue) < self._expected
            ):
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            batch: list[_Request] = []
            rows = 0
            while self._queue:
                n = int(self._queue[0].views.shape[0])
                if batch and rows + n > self.max_size:
                    break
                batch.append(self._queue.pop(0))
                rows += n
            self._expected = max(1, min(self.max_size, self._peak_in_flight))
            self._peak_in_flight = self._in_flight
            self._busy = True  # no inline call starts while this batch runs
            return batch

    @staticmethod
    def _rows(requests: list[_Request]) -> int:
        return sum(int(r.views.shape[0]) for r in requests)

    def _execute(self, batch: list[_Request]) -> None:
        started = time.perf_counter()
        try:
            views = batch[0].views if len(batch) == 1 else torch.cat([r.views for r in batch])
            features = self._embed_fn(views)
        except Exception as exc:
            if len(batch) == 1:
                batch[0].future.set_exception(exc)
                return
            # Isolate the error: each request alone, so only the faulty one fails.
            for request in batch:
                self._execute([request])
            return
        embed_ms = (time.perf_counter() - started) * 1000
        offset = 0
        for request in batch:
            n = int(request.views.shape[0])
            stats = BatchStats(
                int(features.shape[0]), (started - request.submitted) * 1000, embed_ms
            )
            request.future.set_result((features[offset : offset + n], stats))
            offset += n
