"""Load shedding for recognize: a bounded number of recognitions in flight per API
process, and optionally a latency budget; the next one is refused at once with 503 and
``Retry-After`` instead of queueing.

Without a bound, recognize arriving faster than the backbone answers queues in the thread pool
and the micro-batcher, and every request's latency grows with the queue. With it, accepted
requests wait at most for ``recognize_max_in_flight`` others (a few batches), and the rest learn
within a millisecond that they should retry (the typed client honours ``Retry-After``). A batch
request takes one slot per item. Taken after the key check and after the body has been read:
a client that announces a body and sends it slowly (or never) holds a connection, bounded by
``DEN3D_BODY_IDLE_TIMEOUT_S`` and ``DEN3D_BODY_TIMEOUT_S``, but never a recognition slot.

A count bounds the queue, not the wait: at 44 recognitions/s, 32 in flight is 0.7 s each. The
latency budget (``recognize_latency_budget_ms``) bounds the wait itself, whatever the machine:
the gate measures what one recognition costs while the server is busy (the busy time between
one completion and the next, averaged over the last ``WINDOW`` completions: 1 / throughput,
batches included) and refuses a request whose expected time, all the work in flight ahead of
it plus its own, exceeds the budget. A request that finds nothing in flight is
always admitted, so a lone robot is never refused and the estimate keeps learning.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from service.errors import Unavailable

#: Completions the cost of one recognition is averaged over.
WINDOW = 32


class Admission:
    """Counts recognitions in flight; :meth:`slot` admits or refuses one request."""

    def __init__(
        self,
        limit: int,
        retry_after_s: int = 1,
        latency_budget_ms: float = 0.0,
        clock: Callable[[], float] = time.perf_counter,
        on_refuse: Callable[[], None] | None = None,
    ) -> None:
        self.limit = limit  # 0: no limit
        self._clock = clock
        self.retry_after_s = retry_after_s
        self.latency_budget_s = latency_budget_ms / 1000.0  # 0: no budget
        self._in_flight = 0
        self._lock = threading.Lock()
        self._samples: deque[float] = deque(maxlen=WINDOW)  # busy seconds per completion
        self._busy_s = 0.0  # busy time since the last completion
        self._changed_at = clock()
        self.refused = 0
        self.on_refuse = on_refuse  # a metrics counter's inc (the composition root's)

    @property
    def in_flight(self) -> int:
        return self._in_flight

    @property
    def cost_s(self) -> float | None:
        """Busy seconds per completed recognition, lately (None before the first)."""
        samples = self._samples
        return sum(samples) / len(samples) if samples else None

    def expected_s(self, weight: int = 1) -> float | None:
        """Expected time in the server of a request of ``weight`` admitted now."""
        cost = self.cost_s
        return None if cost is None else (self._in_flight + weight) * cost

    def _advance(self) -> None:
        """Count the time since the last change as busy if anything was in flight. Locked."""
        now = self._clock()
        if self._in_flight:
            self._busy_s += now - self._changed_at
        self._changed_at = now

    @contextmanager
    def slot(self, weight: int = 1) -> Iterator[None]:
        """Hold ``weight`` slots while the block runs; 503 now when they are not free."""
        with self._lock:
            reason = self._refusal(weight)
            if reason is None:
                self._advance()
                self._in_flight += weight
            else:
                self.refused += 1
        if reason is not None:
            if self.on_refuse is not None:
                self.on_refuse()
            raise Unavailable(
                f"overloaded: {reason}; retry in {self.retry_after_s} s",
                retry_after=self.retry_after_s,
            )
        try:
            yield
        finally:
            with self._lock:
                self._advance()
                self._in_flight -= weight
                # ``weight`` recognitions completed in the busy time since the last completion.
                self._samples.extend([self._busy_s / weight] * min(weight, WINDOW))
                self._busy_s = 0.0

    def _refusal(self, weight: int) -> str | None:
        """Why a request of ``weight`` cannot be admitted now (None: it can). Under the lock."""
        if self.limit and self._in_flight + weight > max(self.limit, weight):
            return (
                f"{self._in_flight} recognitions in flight (the limit is {self.limit}, "
                "DEN3D_RECOGNIZE_MAX_IN_FLIGHT)"
            )
        if not (self.latency_budget_s and self._in_flight):
            return None  # no budget, or nothing ahead: a lone request is always served
        expected = self.expected_s(weight)
        if expected is None or expected <= self.latency_budget_s:
            return None
        return (
            f"{self._in_flight} recognitions in flight would make this one take about "
            f"{expected * 1000:.0f} ms (the budget is {self.latency_budget_s * 1000:g} ms, "
            "DEN3D_RECOGNIZE_LATENCY_BUDGET_MS)"
        )
