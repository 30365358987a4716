"""``den3d serve``'s HTTP server: uvicorn with connection-level limits.

uvicorn bounds none of what a client does before the app sees a request: httptools accepts
headers of any size (a 100 MB header was parsed, then answered 200), a fresh connection that
sends nothing is never timed out (uvicorn's keep-alive timer is only armed after a response),
half-sent headers and trickled bodies stay open forever, and ``limit_concurrency`` answers 503
only once a request's headers are complete, so idle connections still pile up until the file
descriptor table is full. The protocol classes here add, for either parser:

- ``max_header_bytes``: the request line plus headers, counted on the raw bytes before the
  parser sees them; past it, 431 and the connection is closed;
- ``header_timeout_s``: from the connection's first byte (or from its accept, for a fresh one)
  to the end of the headers; past it, 408 (or a silent close when nothing was sent) and close;
- ``body_timeout_s``: from the end of the headers to the end of the body (a whole-body
  deadline, so a trickled body is bounded too); past it, 408 and close;
- ``body_idle_timeout_s``: the longest wait for the next byte of a body; past it, 408 and
  close (a body announced and then not sent is cut in seconds, not at the whole-body deadline);
- ``max_connections``: the accepted connection over it is answered 503 and closed at once,
  before anything is read, so it holds a descriptor for microseconds only.

A response that completes before its request's body has arrived (a 401, 403, 413 or 429
answered without reading the body) closes the connection: uvicorn would otherwise read and
drop the rest of the body to keep the connection alive, without any bound (6 GB of a chunked
upload after a 401). The close lingers as for every refusal (below), reading at most
``LINGER_MAX_BYTES`` more.

Idle keep-alive connections are closed by uvicorn after ``keep_alive_timeout_s``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import re
import resource
import sys
import time
from typing import Any, ClassVar

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.observability.logs import UVICORN_LOG_CONFIG
from service.settings import Settings

log = logging.getLogger("den3d.http")

#: Descriptors kept for everything that is not a client connection (database, model files,
#: logs, the worker's pipes, the listening socket).
FD_RESERVE = 128

#: How long a refused connection is drained after its answer before it is closed.
LINGER_S = 1.0

#: The most bytes read and dropped while a refused connection lingers; past it, close now.
LINGER_MAX_BYTES = 1024 * 1024

#: End of a request's header block: a blank line (h11 also accepts bare LF line ends).
_HEADERS_END = re.compile(rb"\n\r?\n")

_IDLE, _HEADERS, _BODY, _RECEIVED = range(4)


@dataclasses.dataclass(frozen=True)
class ConnectionLimits:
    """The limits one server's connections run under (see the module docstring)."""

    max_header_bytes: int
    header_timeout_s: float
    body_timeout_s: float
    max_connections: int
    body_idle_timeout_s: float = 10.0

    @classmethod
    def from_settings(cls, settings: Settings) -> ConnectionLimits:
        return cls(
            max_header_bytes=settings.max_header_bytes,
            header_timeout_s=settings.header_timeout_s,
            body_timeout_s=settings.body_timeout_s,
            max_connections=settings.max_connections,
            body_idle_timeout_s=settings.body_idle_timeout_s,
        )


class _RefusalLog:
    """Logs refused connections at most once per ``every_s``: a flood must not flood the log."""

    every_s = 10.0

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.last = 0.0

    def note(self, reason: str) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1
        now = time.monotonic()
        if now - self.last >= self.every_s:
            self.last = now
            summary = ", ".join(f"{n} {why}" for why, n in sorted(self.counts.items()))
            log.warning("refused connections since the last report: %s", summary)
            self.counts.clear()


def _response(status: int, reason: str, detail: str, extra: bytes = b"") -> bytes:
    body = detail.encode("ascii")
    return (
        f"HTTP/1.1 {status} {reason}\r\n".encode("ascii")
        + b"content-type: text/plain; charset=utf-8\r\n"
        + b"content-length: "
        + str(len(body)).encode("ascii")
        + b"\r\n"
        + extra
        + b"connection: close\r\n\r\n"
        + body
    )


class _ConnectionGuard:
    """Mixed in front of a uvicorn HTTP protocol class; the limits are a class attribute.

    What differs between parsers is only how to tell where the request stands: httptools says
    it through callbacks, h11 through ``their_state`` (see the two subclasses below).
    """

    limits: ClassVar[ConnectionLimits]
    refusals: ClassVar[_RefusalLog]

    # Provided by the uvicorn protocol class this is mixed into.
    transport: asyncio.Transport
    connections: set[Any]
    loop: asyncio.AbstractEventLoop
    cycle: Any

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._phase = _IDLE
        self._header_bytes = 0
        self._tail = b""
        self._timer: asyncio.TimerHandle | None = None
        self._refused = False
        self._lingered = 0  # bytes read and dropped since the refusal
        self._body_started = 0.0  # loop time at the end of the headers
        self._body_seen = 0.0  # loop time of the body's latest byte
        self._cycle_at_headers: Any = None
        super().__init__(*args, **kwargs)

    # -- asyncio.Protocol / uvicorn hooks ------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)  # type: ignore[misc]
        if len(self.connections) > self.limits.max_connections:
            self._refuse(
                "over max_connections",
                _response(
                    503,
                    "Service Unavailable",
                    "too many connections; retry shortly",
                    b"retry-after: 1\r\n",
                ),
            )
            return
        # A fresh connection that sends nothing is bounded by the header timeout too.
        self._enter(_HEADERS)

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timer()
        super().connection_lost(exc)  # type: ignore[misc]

    def data_received(self, data: bytes) -> None:
        if self._refused:
            self._lingered += len(data)
            if self._lingered > LINGER_MAX_BYTES:
                self.transport.close()
            return
        if self._phase == _BODY:
            self._body_seen = self.loop.time()
        if self._phase in (_IDLE, _RECEIVED):
            # The first byte of the next request on a kept-alive (or pipelined) connection.
            self._enter(_HEADERS)
        if self._phase == _HEADERS and not self._headers_fit(data):
            self._refuse(
                "header block over max_header_bytes",
                _response(
                    431,
                    "Request Header Fields Too Large",
                    f"request line and headers exceed {self.limits.max_header_bytes} bytes",
                ),
            )
            return
        super().data_received(data)  # type: ignore[misc]
        self._sync_phase()
        self._arm_body_timer()

    def on_response_complete(self) -> None:
        unread = self._phase == _BODY and not self._refused
        super().on_response_complete()  # type: ignore[misc]
        self._sync_phase()
        if unread and self._phase == _BODY and not self.transport.is_closing():
            # Answered without reading the body: do not read the rest of it to keep the
            # connection alive; nothing bounds how much a client may still send.
            self._refuse("answered before the body arrived", b"", answered=True)
            return
        self._arm_body_timer()

    def _sync_phase(self) -> None:
        """Follow the parser to the phase the request is in (parser-specific)."""

    # -- internals ---------------------------------------------------------------------------
    def _headers_fit(self, data: bytes) -> bool:
        """Count ``data`` against the header budget; False once the headers cannot fit.

        Only a chunk that would cross the budget is searched for the blank line ending the
        headers; the block fits when that line ends within the budget. Counting raw bytes
        before the parser sees them works the same for every parser.
        """
        seen = self._header_bytes + len(data)
        budget = self.limits.max_header_bytes
        if seen > budget:
            if self._header_bytes >= budget:
                return False
            # The tail of the previous chunk finds a blank line split across two chunks.
            window = self._tail + data[: max(0, budget - self._header_bytes)]
            end = _HEADERS_END.search(window)
            if end is None:
                return False
        self._header_bytes = seen
        self._tail = data[-2:]
        return True

    def _enter(self, phase: int) -> None:
        if phase == self._phase:
            return
        self._phase = phase
        self._cancel_timer()
        if phase == _HEADERS:
            self._header_bytes = 0
            self._tail = b""
            self._cycle_at_headers = self.cycle
            self._timer = self.loop.call_later(self.limits.header_timeout_s, self._timed_out)

    def _arm_body_timer(self) -> None:
        # Armed after the parser has run, so a request without a body (headers and end of
        # message in one chunk) never costs a timer.
        if self._phase == _BODY and self._timer is None and not self._refused:
            self._body_started = self._body_seen = self.loop.time()
            self._timer = self.loop.call_later(self._body_wait_s(), self._timed_out)

    def _body_due(self) -> tuple[float, str]:
        """When the body in progress times out, and which limit that is."""
        total = self._body_started + self.limits.body_timeout_s
        idle = self._body_seen + self.limits.body_idle_timeout_s
        if idle < total:
            return idle, "no body byte within body_idle_timeout_s"
        return total, "body not complete within body_timeout_s"

    def _body_wait_s(self) -> float:
        return max(0.0, self._body_due()[0] - self.loop.time())

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _timed_out(self) -> None:
        self._timer = None
        if self.transport.is_closing():
            return
        cycle = self.cycle
        if self._phase == _HEADERS:
            if cycle is not None and not cycle.response_complete:
                # A pipelined request is late while the one before it is still answered:
                # close after that answer instead of cutting it.
                cycle.keep_alive = False
                return
            if self._header_bytes == 0:
                self._refuse("idle past header_timeout_s", b"")  # nothing sent: just close
            else:
                self._refuse(
                    "headers not complete within header_timeout_s",
                    _response(408, "Request Timeout", "request headers not received in time"),
                )
        elif self._phase == _BODY:
            due, why = self._body_due()
            if due > self.loop.time() + 0.001:
                # Bytes arrived since the timer was armed: wait for the deadline that is due
                # now (the timer is re-armed here rather than on every chunk of the body).
                self._timer = self.loop.call_later(due - self.loop.time(), self._timed_out)
                return
            answer = b""
            if cycle is not None and not cycle.response_started:
                answer = _response(408, "Request Timeout", "request body not received in time")
            if cycle is not None:
                # The app waiting for the body sees a disconnect; its answer goes nowhere.
                cycle.disconnected = True
                cycle.message_event.set()
            self._refuse(why, answer)

    def _refuse(self, reason: str, answer: bytes, *, answered: bool = False) -> None:
        """Stop reading requests; send ``answer`` (if any) and close, lingering after an
        answer (``answered``: the app's own response was just sent) so the client reads it."""
        self._refused = True
        self._cancel_timer()
        self.refusals.note(reason)
        if not (answer or answered):
            self.transport.close()
            return
        if answer:
            self.transport.write(answer)
        if self.transport.can_write_eof():
            # Lingering close (as nginx does): FIN now, then read and drop what the client is
            # still sending for a moment. Closing with unread bytes would send an RST, and the
            # client's stack could discard the answer before the client reads it.
            self.transport.write_eof()
            self._timer = self.loop.call_later(LINGER_S, self.transport.close)
        else:  # TLS cannot half-close
            self.transport.close()


class GuardedH11Protocol(_ConnectionGuard, H11Protocol):
    """uvicorn's h11 protocol under :class:`ConnectionLimits`."""

    def _sync_phase(self) -> None:
        state = self.conn.their_state
        if self._phase == _HEADERS and self.cycle is not self._cycle_at_headers:
            self._enter(_BODY)  # h11 parsed a request: a new cycle
        if self._phase == _BODY and state is not h11.SEND_BODY:
            self._enter(_RECEIVED)
        if self._phase == _RECEIVED and state is h11.IDLE and self.conn.trailing_data[0]:
            self._enter(_HEADERS)  # part of a pipelined request waits in h11's buffer


def _httptools_protocol() -> type[asyncio.Protocol]:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class GuardedHttpToolsProtocol(_ConnectionGuard, HttpToolsProtocol):
        """uvicorn's httptools protocol under :class:`ConnectionLimits`."""

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._enter(_HEADERS)  # no-op unless a pipelined request begins in this chunk

        def on_headers_complete(self) -> None:
            super().on_headers_complete()
            self._enter(_BODY)

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._enter(_RECEIVED)

    return GuardedHttpToolsProtocol


def protocol_class(http_impl: str, limits: ConnectionLimits) -> type[asyncio.Protocol]:
    """The guarded protocol class for ``http_impl`` (auto: httptools where installed)."""
    base: type[asyncio.Protocol]
    if http_impl == "h11":
        base = GuardedH11Protocol
    else:
        try:
            base = _httptools_protocol()
        except ImportError:
            if http_impl == "httptools":
                raise
            base = GuardedH11Protocol
    # One subclass per server: the limits (and the refusal log) belong to it, not to a global.
    return type(base.__name__, (base,), {"limits": limits, "refusals": _RefusalLog()})


def raise_open_files_limit() -> int:
    """Raise RLIMIT_NOFILE's soft limit to the hard one; return the soft limit now in force."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and (soft == resource.RLIM_INFINITY or soft < hard):
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
        except (ValueError, OSError) as exc:
            log.warning("could not raise the open-files limit from %s to %s: %s", soft, hard, exc)
    return resource.getrlimit(resource.RLIMIT_NOFILE)[0]


def fit_to_open_files(limits: ConnectionLimits, open_files: int) -> ConnectionLimits:
    """Lower ``max_connections`` when the descriptor table could not hold that many.

    The connection bound, not ``EMFILE``, must be what a flood runs into: past the table's
    size new clients fail in ``accept`` with no answer at all.
    """
    if open_files == resource.RLIM_INFINITY or limits.max_connections + FD_RESERVE <= open_files:
        return limits
    fitted = max(1, open_files - FD_RESERVE)
    log.warning(
        "max_connections=%s does not fit the open-files limit %s (%s kept for files): using %s",
        limits.max_connections,
        open_files,
        FD_RESERVE,
        fitted,
    )
    return dataclasses.replace(limits, max_connections=fitted)


def trusted_proxy_list(settings: Settings) -> list[str]:
    return [p.strip() for p in settings.trusted_proxies.split(",") if p.strip()]


def build_config(app: Any, settings: Settings) -> uvicorn.Config:
    """uvicorn's configuration for ``den3d serve`` (no socket is opened here)."""
    limits = fit_to_open_files(ConnectionLimits.from_settings(settings), raise_open_files_limit())
    proxies = trusted_proxy_list(settings)
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=UVICORN_LOG_CONFIG,  # the request id in uvicorn's lines too
        http=protocol_class(settings.http_impl, limits),
        loop=settings.event_loop,
        ws="none",  # no WebSocket routes; an upgrade would leave the guarded protocol
        timeout_graceful_shutdown=10,
        timeout_keep_alive=settings.keep_alive_timeout_s,
        # h11's own buffer bound, behind ours (which answers 431 where h11 would say 400).
        h11_max_incomplete_event_size=settings.max_header_bytes,
        # X-Forwarded-For / -Proto are believed only from the listed proxies; none by default
        # (uvicorn would trust 127.0.0.1, so anything local could forge the client address).
        proxy_headers=bool(proxies),
        forwarded_allow_ips=proxies,
        ssl_certfile=settings.tls_certfile,
        ssl_keyfile=settings.tls_keyfile,
    )


def run(app: Any, settings: Settings) -> None:
    """Serve ``app`` until SIGTERM/SIGINT (uvicorn then re-raises the signal to the caller)."""
    for path in (settings.tls_certfile, settings.tls_keyfile):
        if path is not None and not os.access(path, os.R_OK):
            raise SystemExit(f"den3d: TLS file {path!r} does not exist or is not readable")
    server = uvicorn.Server(build_config(app, settings))
    server.run()
    if not server.started:
        sys.exit(3)  # uvicorn's STARTUP_FAILURE: it has logged why
