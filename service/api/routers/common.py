"""What the routers share: the error table, headers, the 202/200/replay answer, ``?wait``, and
the CSP hashes of the HTML pages (``/ui``, ``/docs``). No router imports from another router."""

from __future__ import annotations

import base64
import hashlib
import re
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import Depends, FastAPI, Header, Path, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from service.api.deps import ServiceDep
from service.api.schemas import (
    ID_PATTERN,
    MAX_ID_LENGTH,
    Change,
    ChangeAccepted,
    CorrectIn,
    Job,
    Problem,
    Recognition,
    RecognizeBatchIn,
    RecognizeIn,
    ScoredLabel,
    TeachAccepted,
    TeachIn,
)
from service.observability import tracing
from service.runtime.changes import ChangeResult
from service.runtime.core import (
    Den3dService,
    RecognitionResult,
    TeachResult,
)
from service.security.auth import key_id

ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": Problem, "description": why}
    for code, why in {
        400: "malformed body (cannot be parsed as its Content-Type)",
        401: "missing or unknown API key",
        403: "the key's role is too low",
        409: "no model yet / conflict",
        413: "body or image too large",
        415: "unsupported Content-Type",
        422: "invalid input (with the reason)",
        429: "too many failed key checks from this address, or the key is over its rate "
        "(DEN3D_RATE_LIMIT_PER_KEY); Retry-After",
        503: "database unavailable or busy (Retry-After)",
    }.items()
}

MULTIPART = "multipart/form-data"
JSON = "application/json"

#: Printable ASCII, 1-200 characters: an empty or control-character key is refused (422), never
#: used as a real key that unrelated requests would then collide on.
ClientIdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=200,
        pattern=r"^[\x21-\x7e]+$",
        description="retry-safe key (printable ASCII, no spaces): a retry replays the answer; "
        "keys are scoped to the API key that sent them",
    ),
]


async def scoped_idempotency_key(request: Request, key: ClientIdempotencyKey = None) -> str | None:
    """The client's Idempotency-Key as stored: scoped to the API key that sent it.

    Another API key's request with the same Idempotency-Key is a different request: it never
    replays this key's answer, and it cannot learn by a 409 that this key used it. Stored as
    ``key-<id>:<sha256 of the client's key>`` (77 characters whatever the client sent, within
    the 200 the column holds); the key check has already passed when this runs, so the
    ``Authorization`` header holds a configured key (or none, in open mode).
    """
    if key is None:
        return None
    _scheme, _, bearer = request.headers.get("authorization", "").partition(" ")
    owner = f"key-{key_id(bearer.strip())}" if bearer.strip() else "open-mode"
    return f"{owner}:{hashlib.sha256(key.encode('ascii')).hexdigest()}"


IdempotencyKey = Annotated[str | None, Depends(scoped_idempotency_key)]
Wait = Annotated[bool, Query(description="block until the learning job has finished")]

#: First and longest pause between two looks at a job that ``?wait=true`` waits for.


def recognition_body(r: RecognitionResult) -> Recognition:
    return Recognition(
        label=r.label,
        confidence=r.confidence,
        known=r.known,
        novelty=r.novelty,
        novelty_threshold=r.novelty_threshold,
        top_k=[ScoredLabel(label=s.label, score=s.score) for s in r.top_k],
        model_version=r.model_version,
        recognition_id=r.recognition_id,
        timings_ms=r.timings_ms,
    )


M = TypeVar("M", bound=BaseModel)


def as_schema(schema: type[M], record: object) -> M:
    """A runtime record (:mod:`service.runtime.records`) as the API's response schema."""
    return schema.model_validate(record, from_attributes=True)


async def await_job(service: Den3dService, job_id: str, timeout_s: float) -> Job:
    """Wait for a job on the event loop: the service's :class:`~service.runtime.job_watch.JobWatch`
    looks up every waited job in one query every 50 ms, so no thread is held while waiting
    and a thousand waiting teaches cannot starve recognize or the key check."""
    await service.job_watch.wait(job_id, timeout_s)
    job = as_schema(Job, await run_in_threadpool(service.catalog.job, job_id))
    if job.status == "succeeded" and job.result_version is not None:
        # Swap now rather than at the next poll: a client that waited for its version must
        # be able to recognize with it on the very next request.
        await run_in_threadpool(service.registry.refresh)
    return job


async def answer_teach(service: Den3dService, result: TeachResult, wait: bool) -> JSONResponse:
    """202 with the job (200 once it has ended, under ``?wait=true``); a replay says so."""
    tracing.tag("den3d.job_id", result.job_id)  # the worker's job span carries it too
    job = None
    if wait:
        job = await await_job(service, result.job_id, service.settings.teach_wait_timeout_s)
    body = result.body()
    if job is not None:
        body["job"] = job
    status = 200 if job is not None and job.status in ("succeeded", "failed") else 202
    if result.replayed:
        status = result.status_code if job is None else status
    headers = {"Location": f"/v1/jobs/{result.job_id}"}
    if result.replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(
        TeachAccepted.model_validate(body).model_dump(mode="json"), status, headers=headers
    )


def inline_hashes(html: str, tag: str) -> list[str]:
    """CSP sources (``'sha256-...'``) pinning each inline ``<tag>`` block of ``html``."""
    return [
        "'sha256-" + base64.b64encode(hashlib.sha256(block.encode()).digest()).decode() + "'"
        for block in re.findall(rf"<{tag}>(.*?)</{tag}>", html, re.S)
    ]


IdPath = Annotated[str, Path(max_length=MAX_ID_LENGTH, pattern=ID_PATTERN)]


Purge = Annotated[
    bool,
    Query(description="delete the examples outright (views and features), not tombstone them"),
]


NOT_FOUND = {**ERRORS, 404: {"model": Problem, "description": "not found"}}


CHANGE_ERRORS: dict[int | str, dict[str, Any]] = {
    **ERRORS,
    404: {"model": Problem, "description": "no such category or example"},
    409: {"model": Problem, "description": "would leave fewer than two categories / name taken"},
}


ACCEPTED: dict[int | str, dict[str, Any]] = {
    200: {"model": ChangeAccepted, "description": "applied (?wait=true), or already made"},
    202: {"model": ChangeAccepted, "description": "recorded; the new version is being made"},
}


async def answer_change(
    service: ServiceDep, run: Callable[[], ChangeResult], wait: bool
) -> Response:
    result = await run_in_threadpool(run)
    job = None
    if wait and result.job_id is not None and not result.replayed:
        job = await await_job(service, result.job_id, service.settings.teach_wait_timeout_s)
    done = result.replayed or (job is not None and job.status in ("succeeded", "failed"))
    body = ChangeAccepted(
        change=as_schema(Change, result.change), job=job, replayed=result.replayed
    )
    headers = {"Location": f"/v1/jobs/{result.job_id}"} if result.job_id else {}
    if result.replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(body.model_dump(mode="json"), 200 if done else 202, headers=headers)


def views_body(extra: dict[str, Any], required: list[str]) -> dict[str, Any]:
    view = {"type": "string", "format": "binary"}
    props = {"view_0": view, "view_1": view, "view_2": view, **extra}
    return {
        "requestBody": {
            "required": True,
            "content": {
                MULTIPART: {
                    "schema": {
                        "type": "object",
                        "properties": props,
                        "required": ["view_0", "view_1", "view_2", *required],
                    }
                },
            },
        }
    }


def with_json(openapi: dict[str, Any], schema_ref: str) -> dict[str, Any]:
    openapi["requestBody"]["content"][JSON] = {
        "schema": {"$ref": f"#/components/schemas/{schema_ref}"}
    }
    return openapi


def document_json_bodies(app: FastAPI) -> None:
    """Put the JSON request models that ``with_json`` refers to into ``components``.

    The routes read their bodies by hand (multipart or JSON), so FastAPI never sees these
    models; without this the contract had dangling ``$ref``s to them.
    """
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in (RecognizeIn, TeachIn, CorrectIn, RecognizeBatchIn):
            body = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in body.pop("$defs", {}).items():
                components.setdefault(name, sub)
            components[model.__name__] = body
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
