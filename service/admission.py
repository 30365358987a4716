"""Load shedding for recognize (issue 13): a bounded number of recognitions in flight per API
process; the next one is refused at once with 503 and ``Retry-After`` instead of queueing.

Without a bound, recognize arriving faster than the backbone answers queues in the thread pool
and the micro-batcher, and every request's latency grows with the queue. With it, accepted
requests wait at most for ``recognize_max_in_flight`` others (a few batches), and the rest learn
within a millisecond that they should retry (the typed client honours ``Retry-After``). A batch
request takes one slot per item. Checked after the key check and before the body is read.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from service.errors import Unavailable


class Admission:
    """Counts recognitions in flight; :meth:`slot` admits or refuses one request."""

    def __init__(self, limit: int, retry_after_s: int = 1) -> None:
        self.limit = limit  # 0: no limit
        self.retry_after_s = retry_after_s
        self._in_flight = 0
        self._lock = threading.Lock()
        self.refused = 0
        self.on_refuse: list[object] = []  # a metrics counter's inc, set by the app

    @property
    def in_flight(self) -> int:
        return self._in_flight

    @contextmanager
    def slot(self, weight: int = 1) -> Iterator[None]:
        """Hold ``weight`` slots while the block runs; 503 now when they are not free."""
        with self._lock:
            if self.limit and self._in_flight + weight > max(self.limit, weight):
                self.refused += 1
                refused = True
            else:
                self._in_flight += weight
                refused = False
        if refused:
            for inc in self.on_refuse:
                inc()  # type: ignore[operator]
            raise Unavailable(
                f"overloaded: {self._in_flight} recognitions in flight (the limit is "
                f"{self.limit}, DEN3D_RECOGNIZE_MAX_IN_FLIGHT); retry in {self.retry_after_s} s",
                retry_after=self.retry_after_s,
            )
        try:
            yield
        finally:
            with self._lock:
                self._in_flight -= weight
