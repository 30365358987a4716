"""ASGI guards that run before routing: the body-size limit, the open-mode loopback guard, and
the security headers every response carries.

All are plain ASGI (not ``BaseHTTPMiddleware``), answer with the same problem bodies as every
other error, and cost a dict lookup on the request path.
"""

from __future__ import annotations

import ipaddress
from urllib.parse import urlsplit

from fastapi import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import PayloadTooLarge, problem

#: Methods a browser may send cross-site; everything else changes state.
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class BodyLimit:
    """Refuse bodies over ``limit`` bytes with 413, by Content-Length and while streaming.

    A chunked body that grows past the limit raises :class:`PayloadTooLarge` from ``receive``;
    the route's error handler answers it (413 with the reason), or this guard does when it
    escapes before a response started.
    """

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = _header(scope, b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await self._reject(scope, receive, send)
            return
        seen = 0
        started = False

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise PayloadTooLarge(self._reason())
            return message

        async def tracked(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited, tracked)
        except PayloadTooLarge:
            if started:
                raise
            await self._reject(scope, receive, send)

    def _reason(self) -> str:
        return f"request body exceeds {self.limit} bytes (DEN3D_MAX_BODY_BYTES)"

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem(413, "Payload too large", self._reason(), Request(scope, receive))
        # The rest of the body is not read: close rather than leave it in the connection.
        response.headers["Connection"] = "close"
        await response(scope, receive, send)


class SecurityHeaders:
    """``X-Content-Type-Options: nosniff`` on every response: a browser must take an image, a
    problem body or a JSON answer for the type it is declared as, never sniff it into HTML."""

    HEADERS = ((b"x-content-type-options", b"nosniff"),)

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", ()), *self.HEADERS]}
            await send(message)

        await self.app(scope, receive, with_headers)


class LoopbackGuard:
    """With no API keys (open mode), answer only requests a local client meant for us.

    * The ``Host`` must be a loopback name (``localhost``, ``*.localhost``, ``127.0.0.0/8``,
      ``[::1]``): a DNS-rebinding page reaches 127.0.0.1 under its own name and is refused.
    * A state-changing request (anything but GET/HEAD/OPTIONS) whose ``Origin`` is not this
      server's own (scheme, host and port, as the request addressed it) or with
      ``Sec-Fetch-Site: cross-site`` is refused: a multipart or body-less POST is a "simple"
      request that any web page can make a browser send without a CORS preflight, and a page
      of another local web app (``http://localhost:9999``) is as foreign as any other.

    Off in keyed mode: there a request needs ``Authorization``, which no page can add to a
    cross-site request without a preflight, and den3d answers no preflight.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        reason = refusal(scope)
        if reason is None:
            await self.app(scope, receive, send)
            return
        response = problem(403, "Forbidden", reason, Request(scope, receive))
        await response(scope, receive, send)


def refusal(scope: Scope) -> str | None:
    """Why open mode refuses this request, or None."""
    host = _header(scope, b"host")
    if host is not None and not is_loopback_name(_hostname(host.decode("latin-1"))):
        return (
            "this den3d runs without API keys and only answers requests addressed to localhost "
            "or a loopback address (DNS-rebinding guard); configure DEN3D_API_KEYS to serve "
            "other names"
        )
    if scope["method"] in SAFE_METHODS:
        return None
    origin = _header(scope, b"origin")
    if origin is not None and not _is_own_origin(origin.decode("latin-1"), scope, host):
        return (
            "cross-origin request refused: this den3d runs without API keys, so it accepts "
            "state-changing requests only from its own pages and non-browser clients"
        )
    if _header(scope, b"sec-fetch-site") == b"cross-site":
        return "cross-site request refused (Sec-Fetch-Site: cross-site) in open mode"
    return None


_DEFAULT_PORTS = {"http": 80, "https": 443}


def _is_own_origin(origin: str, scope: Scope, host: bytes | None) -> bool:
    """``origin`` is the origin the request was addressed to: same scheme, host and port."""
    if origin == "null":
        return False
    try:
        parts = urlsplit(origin)
        origin_port = parts.port or _DEFAULT_PORTS.get(parts.scheme)
    except ValueError:  # a port that is not a number
        return False
    scheme = str(scope.get("scheme", "http"))
    if host is not None:
        own = urlsplit(f"{scheme}://{host.decode('latin-1')}")
        try:
            own_name, own_port = own.hostname, own.port or _DEFAULT_PORTS.get(scheme)
        except ValueError:
            return False
    else:  # HTTP/1.0 without Host: the address the connection reached
        server = scope.get("server") or ("", None)
        own_name, own_port = str(server[0]).lower(), server[1]
    return parts.scheme == scheme and parts.hostname == own_name and origin_port == own_port


def is_loopback_name(name: str) -> bool:
    """``localhost``, a ``.localhost`` name (RFC 6761: never resolved by DNS), or a loopback IP."""
    name = name.strip().rstrip(".").lower()
    if name == "localhost" or name.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(name.strip("[]")).is_loopback
    except ValueError:
        return False


def _hostname(host: str) -> str:
    """The name part of a Host header: ``[::1]:8000`` -> ``::1``, ``a:80`` -> ``a``."""
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def _header(scope: Scope, name: bytes) -> bytes | None:
    for key, value in scope.get("headers") or ():
        if key == name:
            return bytes(value)
    return None
