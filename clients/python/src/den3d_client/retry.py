"""When to retry: 429 / 503 answers and connection failures, honouring ``Retry-After``."""

from __future__ import annotations

import email.utils
import random
from dataclasses import dataclass, field
from datetime import UTC, datetime

import httpx


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently to retry 429 / 503 answers and connection failures."""

    attempts: int = 4
    """Tries in all, the first included (1 = never retry)."""
    backoff_s: float = 0.25
    """Wait before the first retry when the server gives no Retry-After; doubles each time."""
    max_backoff_s: float = 8.0
    """Longest computed backoff."""
    max_wait_s: float = 60.0
    """A Retry-After longer than this is not waited for: the error is raised at once."""
    statuses: frozenset[int] = field(default_factory=lambda: frozenset({429, 503}))
    """Answers worth retrying: rate limited, or temporarily unavailable."""

    def backoff(self, retry: int) -> float:
        """The ``retry``-th (0-based) computed wait: exponential with 50-100 % jitter."""
        base = min(self.max_backoff_s, self.backoff_s * 2**retry)
        return base * random.uniform(0.5, 1.0)

    def after_response(self, response: httpx.Response, retry: int) -> float | None:
        """What to wait before try ``retry + 2`` after this error answer, or None: give up."""
        if response.status_code not in self.statuses or retry + 1 >= self.attempts:
            return None
        asked = retry_after_s(response.headers.get("Retry-After"))
        if asked is None:
            return self.backoff(retry)
        return asked if asked <= self.max_wait_s else None

    def after_error(self, retry: int) -> float | None:
        """What to wait after a connection failure, or None: give up."""
        return self.backoff(retry) if retry + 1 < self.attempts else None


def retry_after_s(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds a ``Retry-After`` header asks for (delta-seconds or an HTTP date), else None."""
    if value is None or not value.strip():
        return None
    text = value.strip()
    if text.isdigit():
        return float(text)
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - (now or datetime.now(UTC))).total_seconds())
