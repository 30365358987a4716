"""The one mapping of every domain error to an RFC 9457 problem response, and the OpenAPI
document saying so."""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from models.errors import (
    BackboneUnavailableError,
    Den3dError,
    HeadFormatError,
    ImageTooLargeError,
    InvalidInputError,
    LearningError,
)
from service.errors import PROBLEM, ServiceError, problem
from storage.errors import (
    ConflictError,
    NotFoundError,
    StorageBusyError,
    StorageError,
    StorageUnavailableError,
)

log = logging.getLogger("den3d.errors")


def _classify(exc: Exception) -> tuple[int, str, dict[str, str]]:
    if isinstance(exc, ServiceError):
        return exc.status, exc.title, exc.headers
    if isinstance(exc, ImageTooLargeError | InvalidInputError | LearningError):
        return 422, "Unprocessable input", {}
    if isinstance(exc, StorageBusyError):
        return 503, "Database busy", {"Retry-After": "1"}
    if isinstance(exc, StorageUnavailableError):
        return 503, "Database unavailable", {"Retry-After": "5"}
    if isinstance(exc, NotFoundError):
        return 404, "Not found", {}
    if isinstance(exc, ConflictError):
        return 409, "Conflict", {}
    if isinstance(exc, HeadFormatError):
        return 409, "Incompatible model version", {}
    if isinstance(exc, BackboneUnavailableError):
        return 503, "Backbone unavailable", {"Retry-After": "30"}
    if isinstance(exc, StorageError | Den3dError):
        return 400, "Bad request", {}
    return 500, "Internal server error", {}


def item_problem(exc: Exception, where: str) -> dict[str, Any] | None:
    """One batch item's error as a problem body, or None when it is no client error (a 5xx
    fails the whole request instead: the item was fine, the service was not)."""
    status, title, _ = _classify(exc)
    if status >= 500 or status in (401, 403, 409, 429):
        return None
    return {"type": "about:blank", "title": title, "status": status, "detail": f"{where}: {exc}"}


def install_handlers(app: FastAPI) -> None:
    """Map every domain error to a problem response, in this one place."""

    async def domain(request: Request, exc: Exception) -> JSONResponse:
        status, title, headers = _classify(exc)
        if status >= 500 and not isinstance(exc, StorageUnavailableError | ServiceError):
            log.exception("unhandled error on %s", request.url.path, exc_info=exc)
            return problem(500, title, "internal error; see the server log", request)
        if isinstance(exc, StorageBusyError):
            # A lock wait that ran out is contention, not an outage: no warning, short retry.
            log.info("database busy on %s: %s", request.url.path, exc)
            return problem(
                status,
                title,
                "the database is busy with other writes; retry in 1 s",
                request,
                headers,
            )
        if isinstance(exc, StorageUnavailableError):
            # Its message names the database's host, port and user: for the log, not clients.
            log.warning("database unavailable on %s: %s", request.url.path, exc)
            detail = f"the database is unavailable; retry in {headers.get('Retry-After', 5)} s"
            return problem(status, title, detail, request, headers)
        return problem(status, title, str(exc), request, headers)

    async def validation(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        errors = [
            {"loc": list(e.get("loc", [])), "msg": str(e.get("msg", "")), "type": e.get("type")}
            for e in exc.errors()
        ]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        where = ".".join(str(p) for p in first["loc"])
        return problem(422, "Invalid request", f"{where}: {first['msg']}", request, errors=errors)

    async def http(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        return problem(
            exc.status_code, str(exc.detail), str(exc.detail), request, dict(exc.headers or {})
        )

    async def disconnected(request: Request, exc: Exception) -> JSONResponse:
        # The client went away mid-body (or the body deadline cut it off): nobody will read an
        # answer, and it is not a server error worth a traceback.
        log.info("client disconnected before sending the whole body of %s", request.url.path)
        return problem(400, "Client disconnected", "the request body was not completed", request)

    app.add_exception_handler(ClientDisconnect, disconnected)
    app.add_exception_handler(RequestValidationError, validation)
    app.add_exception_handler(StarletteHTTPException, http)
    app.add_exception_handler(ServiceError, domain)
    app.add_exception_handler(Den3dError, domain)
    app.add_exception_handler(StorageError, domain)
    app.add_exception_handler(Exception, domain)


def document_problems(app: FastAPI) -> None:
    """Make ``app.openapi()`` say what the handlers above really send for errors.

    FastAPI documents every error response as ``application/json`` and adds its own 422
    ``HTTPValidationError`` body; this service answers every 4xx/5xx with an RFC 9457
    ``application/problem+json`` :class:`~service.api.schemas.Problem` (see
    :func:`install_handlers`).
    Found by schemathesis (``tests/faults/test_fuzz_api.py``) checking content types.
    """
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        ours = {f"#/components/schemas/{name}" for name in ("Problem", "HTTPValidationError")}
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                for code, response in operation.get("responses", {}).items():
                    body = response.get("content", {}).get("application/json", {})
                    ref = body.get("schema", {}).get("$ref")
                    # Only problem bodies: /readyz answers 503 with its own Ready model.
                    if str(code)[:1] in ("4", "5") and (ref in ours or not body):
                        response["content"] = {
                            PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}
                        }
        text = json.dumps(schema["paths"])
        components = schema.get("components", {}).get("schemas", {})
        for unused in ("HTTPValidationError", "ValidationError"):
            if f'/{unused}"' not in text:
                components.pop(unused, None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
