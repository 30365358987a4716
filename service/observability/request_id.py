"""A request id on every response and in every log line written while serving it.

A client (or a proxy, or the robot bridge) may send ``X-Request-ID``; a well-formed one (1-128
of ``A-Z a-z 0-9 . _ : -``) is kept, anything else is replaced by a fresh one, so a header
cannot smuggle text into the logs. The id is answered in ``X-Request-ID`` and held in a context
variable while the request runs: :func:`service.observability.logs.install` copies it onto each log
record as
``request_id`` (``-`` outside a request), and the log formats of ``den3d serve`` print it, so
one id follows a request through den3d's and uvicorn's lines, thread-pool work included
(Starlette copies the context into its threads).
"""

from __future__ import annotations

import re
import uuid
from contextvars import ContextVar

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.observability import tracing

HEADER = "x-request-id"
_VALID = re.compile(r"[A-Za-z0-9._:-]{1,128}")

#: The id of the request being served in this context; ``-`` outside one.
current: ContextVar[str] = ContextVar("den3d_request_id", default="-")


def accepted(value: str | None) -> str:
    """The client's id when well-formed, else a fresh one (32 hex digits)."""
    if value is not None and _VALID.fullmatch(value):
        return value
    return uuid.uuid4().hex


class RequestIdMiddleware:
    """Outermost ASGI middleware: sets the id for the request and answers it in a header."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        sent = None
        for name, value in scope.get("headers", ()):
            if name == b"x-request-id":
                sent = value.decode("latin-1")
                break
        rid = accepted(sent)
        token = current.set(rid)
        tracing.tag("den3d.request_id", rid)  # on the request's span, when tracing is on

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", ()) if k != b"x-request-id"]
                headers.append((b"x-request-id", rid.encode("ascii")))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            current.reset(token)
