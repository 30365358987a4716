"""Per-key request rate limit: a token bucket per API key, answered 429 + Retry-After.

Load shedding (:mod:`service.security.admission`) protects the process from everyone together; this
protects every client from one: a robot stuck in a loop, or a fleet that shares one key, gets
429 for its own excess while the other keys keep their share. ``DEN3D_RATE_LIMIT_PER_KEY``
requests per second refill a bucket of ``DEN3D_RATE_LIMIT_BURST`` (default: one second of
requests, at least 1), so short bursts pass and a sustained rate above the limit does not.

It is checked in the key check (:func:`service.api.deps.require`), on the event loop, before
the
route reads a byte of the body, so a refused request costs the same under load as idle. Every
request that checks a key counts one, whatever its route or body (a batch recognize counts one,
its items are bounded by ``DEN3D_MAX_BATCH_ITEMS``); health probes and ``/metrics`` check no key
and are never limited. In open mode (no keys, loopback only) all local clients share one bucket.

In memory and per API process, like the failed-key limiter: N replicas behind a balancer allow
up to N times the rate. The table holds at most ``max_keys`` buckets, least recently used
first, so each request costs O(1) whatever its size: buckets that have refilled (idle for a
burst's worth of time) are dropped from the front, and past ``max_keys`` the least recently
used one goes (it is the fullest; a key dropped that way starts again from a full bucket).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict


class KeyRateLimiter:
    """Token buckets by key: :meth:`wait_s` takes a token or says how long until one is due."""

    def __init__(self, per_s: float, burst: int = 0, max_keys: int = 10_000) -> None:
        self.per_s = per_s  # 0: no limit
        self.burst = float(burst if burst > 0 else max(1, math.ceil(per_s)))
        self.max_keys = max_keys
        self._lock = threading.Lock()
        # key -> (tokens, at), least recently used first.
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    @property
    def enabled(self) -> bool:
        return self.per_s > 0

    def wait_s(self, key: str, now: float | None = None) -> float:
        """Take one token for ``key`` and return 0, or return the seconds until one is due."""
        if not self.enabled:
            return 0.0
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens, at = self._buckets.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - at) * self.per_s)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._buckets[key] = (tokens, now)
                wait = (1.0 - tokens) / self.per_s
            self._drop_oldest(now)
        return wait

    def _drop_oldest(self, now: float) -> None:
        """Drop refilled buckets from the front, and the oldest past ``max_keys``. Locked."""
        refill_s = self.burst / self.per_s
        buckets = self._buckets
        while buckets:
            oldest, (_, at) = next(iter(buckets.items()))
            if now - at < refill_s and len(buckets) <= self.max_keys:
                break
            del buckets[oldest]

    def __len__(self) -> int:
        return len(self._buckets)


def retry_after_s(wait_s: float) -> int:
    """``Retry-After`` is whole seconds: round a wait up, never below 1."""
    return max(1, math.ceil(wait_s))
