"""Log lines that a client cannot forge or use to drive the operator's terminal.

Request paths, headers and labels end up in log messages (uvicorn's access log, error logs).
A decoded path can hold a NUL, an ANSI escape (``\\x1b[2J``) or a newline that starts a fake
log line. :func:`install` makes every log record escape control characters in its message and
string arguments, for every logger of the process (den3d's and uvicorn's alike), before any
handler formats it, and redact key-like query parameters (``?api_key=...``) there.
Tracebacks (``exc_info``) are left as they are: their newlines are real.
It also puts the id of the request being served on every record (``request_id``), which
:data:`FORMAT` and :data:`UVICORN_LOG_CONFIG` print.
"""

from __future__ import annotations

import logging
import re
from typing import Any

_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")

#: ``?api_key=...`` and its kin in a logged URL (uvicorn's access log prints the query string).
#: Keys are only read from the Authorization header, but a client may still send one this way.
_QUERY_SECRET = re.compile(
    r"([?&](?:api_key|apikey|key|token|access_token)=)[^&#\s\"]*", re.IGNORECASE
)

#: den3d's log line: time, level, logger, the request id (``-`` outside a request), message.
FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s"

#: uvicorn's loggers (errors and the access log) in the same format, request id included.
UVICORN_LOG_CONFIG: dict[str, Any] = {
    "version": 1,
    "disable_existing_loggers": False,
    "formatters": {"den3d": {"format": FORMAT}},
    "handlers": {
        "default": {
            "class": "logging.StreamHandler",
            "formatter": "den3d",
            "stream": "ext://sys.stderr",
        }
    },
    "loggers": {
        "uvicorn": {"handlers": ["default"], "level": "INFO", "propagate": False},
        "uvicorn.error": {"level": "INFO"},
        "uvicorn.access": {"handlers": ["default"], "level": "INFO", "propagate": False},
    },
}
_installed = False


def escape_controls(text: str) -> str:
    """``text`` with every C0/C1 control character written as ``\\xNN``."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", text)


def redact_query_secrets(text: str) -> str:
    """``text`` with the value of every key-like query parameter written as ``[redacted]``."""
    return _QUERY_SECRET.sub(r"\1[redacted]", text) if "=" in text else text


def _clean(value: Any) -> Any:
    if isinstance(value, str):
        return escape_controls(redact_query_secrets(value))
    if isinstance(value, bytes):
        return escape_controls(redact_query_secrets(value.decode("latin-1")))
    return value


def install() -> None:
    """Escape control characters in every log record created from now on (idempotent)."""
    global _installed
    if _installed:
        return
    make_record = logging.getLogRecordFactory()

    from service.observability.request_id import current as request_id

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = make_record(*args, **kwargs)
        record.request_id = (
            request_id.get()
        )  # service/observability/request_id.py; "-" outside a request
        if isinstance(record.msg, str):
            record.msg = escape_controls(redact_query_secrets(record.msg))
        if isinstance(record.args, tuple):
            record.args = tuple(_clean(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _clean(v) for k, v in record.args.items()}
        return record

    logging.setLogRecordFactory(factory)
    _installed = True
