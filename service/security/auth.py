"""API keys with roles. Keys are kept only as SHA-256 digests and compared in constant time.

:func:`grant` is the whole check; the API's ``async`` role dependencies
(:mod:`service.api.deps`) call it on the event loop before the route reads a byte of the body,
so a 401 costs the same under load as idle.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from service.errors import AuthError, ForbiddenError, TooManyRequests
from service.security.rate_limit import KeyRateLimiter, retry_after_s
from service.settings import ROLES, Settings

_RANK = {role: i for i, role in enumerate(ROLES)}

#: Query parameters a client may have put a key in; never read, and redacted from log lines
#: (:func:`service.observability.logs.redact_query_secrets`).
KEY_QUERY_NAMES = frozenset({"api_key", "apikey", "key", "token", "access_token"})


@dataclass(frozen=True)
class Grant:
    """A request's admitted role, and the id of the key that proved it (None in open mode)."""

    role: str
    key_id: str | None


class KeyRing:
    """Digests of the configured keys and their roles; never holds a key in clear."""

    def __init__(
        self, settings: Settings, on_rate_limited: Callable[[], None] | None = None
    ) -> None:
        self.on_rate_limited = on_rate_limited  # a metrics counter (the app's)
        self.open = settings.open_access
        self._digests = [(_digest(key), role) for key, role in settings.keys.items()]
        self.failures = FailureLimiter(settings.auth_failures_per_minute)
        self.rate = KeyRateLimiter(settings.rate_limit_per_key, settings.rate_limit_burst)

    def role_of(self, key: str) -> str | None:
        """The role of ``key``, checking every entry so timing does not reveal which matched."""
        probe = _digest(key)
        found: str | None = None
        for digest, role in self._digests:
            if hmac.compare_digest(probe, digest):
                found = role
        return found


class FailureLimiter:
    """At most ``per_minute`` failed key checks per client address in a fixed one-minute window.

    In memory and per process: it slows online guessing against one replica; a fleet behind a
    proxy should rate-limit there too (docs/security.md). The table holds at most
    ``max_clients`` addresses, ordered by when their window started, so every failure costs
    O(1) whatever the table's size: windows that ended are dropped from the front, and when
    the table is full of live windows the oldest one goes (an attacker with more addresses
    than that is a proxy's to limit).
    """

    WINDOW_S = 60.0

    def __init__(self, per_minute: int, max_clients: int = 10_000) -> None:
        self.per_minute = per_minute
        self.max_clients = max_clients
        self._lock = threading.Lock()
        # client -> (window start, failures); oldest window first.
        self._windows: OrderedDict[str, tuple[float, int]] = OrderedDict()

    def blocked_for(self, client: str, now: float | None = None) -> float:
        """Seconds until ``client`` may try again (0: it may try now)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            start, count = self._windows.get(client, (now, 0))
            if now - start >= self.WINDOW_S or count < self.per_minute:
                return 0.0
            return self.WINDOW_S - (now - start)

    def record_failure(self, client: str, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            start, count = self._windows.get(client, (now, 0))
            if now - start >= self.WINDOW_S or count == 0:
                start, count = now, 0
                self._windows.pop(client, None)  # a new window goes to the back
            self._windows[client] = (start, count + 1)
            windows = self._windows
            while windows:
                oldest, (began, _) = next(iter(windows.items()))
                if now - began < self.WINDOW_S and len(windows) <= self.max_clients:
                    break
                del windows[oldest]

    def __len__(self) -> int:
        return len(self._windows)


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


def key_id(key: str) -> str:
    """A name for a key that is safe to store and show: 8 hex digits of its SHA-256."""
    return _digest(key)[:4].hex()


def grant(ring: KeyRing, header: str, client: str, query_names: list[str], needed: str) -> Grant:
    """Check a request's ``Authorization`` header against ``ring`` for the role ``needed``.

    Raises 401 (no or unknown key; the failure counts against ``client``'s address), 403 (a key
    of a lower role) or 429 (an address guessing keys, or a key over its rate).
    ``query_names``: the request's query parameter names, to say why a key there is not read.
    """
    if ring.open:
        _limit_rate(ring, "open-mode")
        return Grant("admin", None)
    wait = ring.failures.blocked_for(client)
    if wait > 0:
        after = retry_after_s(wait)
        raise TooManyRequests(
            "too many requests with a missing or unknown API key from this address; "
            f"retry in {after} s",
            retry_after=after,
        )
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        ring.failures.record_failure(client)
        if any(name.lower() in KEY_QUERY_NAMES for name in query_names):
            raise AuthError(
                "missing API key: keys are read only from the 'Authorization: Bearer <key>' "
                "header, never from the URL's query string (which lands in access logs)"
            )
        raise AuthError("missing API key: send 'Authorization: Bearer <key>'")
    have = ring.role_of(key.strip())
    if have is None:
        ring.failures.record_failure(client)
        raise AuthError("unknown API key")
    kid = key_id(key.strip())
    _limit_rate(ring, f"key-{kid}")
    if _RANK[have] < _RANK[needed]:
        raise ForbiddenError(f"this operation needs the '{needed}' role; the key has '{have}'")
    return Grant(have, kid)


def _limit_rate(ring: KeyRing, who: str) -> None:
    """429 with Retry-After when ``who`` (a key's id, or open mode) is over its rate."""
    if not ring.rate.enabled:
        return
    wait = ring.rate.wait_s(who)
    if wait > 0:
        if ring.on_rate_limited is not None:
            ring.on_rate_limited()
        after = retry_after_s(wait)
        raise TooManyRequests(
            f"rate limit: this key may make {ring.rate.per_s:g} requests per second "
            f"(DEN3D_RATE_LIMIT_PER_KEY, burst {ring.rate.burst:g}); retry in {after} s",
            retry_after=after,
        )
