"""recognize / teach / correct."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, FastAPI, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from service.auth import ReadRole, TeachRole
from service.core import RecognitionResult, TeachResult, request_digest
from service.deps import ServiceDep
from service.errors import Unprocessable
from service.http_input import (
    decode_b64_views,
    int_field,
    read_json,
    read_multipart,
    require_media,
)
from service.schemas import (
    CorrectIn,
    Problem,
    Recognition,
    RecognizeIn,
    ScoredLabel,
    TeachAccepted,
    TeachIn,
)

router = APIRouter(prefix="/v1", tags=["objects"])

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
        503: "database unavailable (Retry-After)",
    }.items()
}

MULTIPART = "multipart/form-data"
JSON = "application/json"


def _views_body(extra: dict[str, Any], required: list[str]) -> dict[str, Any]:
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


def _with_json(openapi: dict[str, Any], schema_ref: str) -> dict[str, Any]:
    openapi["requestBody"]["content"][JSON] = {
        "schema": {"$ref": f"#/components/schemas/{schema_ref}"}
    }
    return openapi


def document_json_bodies(app: FastAPI) -> None:
    """Put the JSON request models that ``_with_json`` refers to into ``components``.

    The routes read their bodies by hand (multipart or JSON), so FastAPI never sees these
    models; without this the contract had dangling ``$ref``s to them.
    """
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in (RecognizeIn, TeachIn):
            body = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in body.pop("$defs", {}).items():
                components.setdefault(name, sub)
            components[model.__name__] = body
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _recognition(r: RecognitionResult) -> Recognition:
    return Recognition(
        label=r.label,
        confidence=r.confidence,
        known=r.known,
        top_k=[ScoredLabel(label=s.label, score=s.score) for s in r.top_k],
        model_version=r.model_version,
        recognition_id=r.recognition_id,
        timings_ms=r.timings_ms,
    )


@router.post(
    "/recognize",
    operation_id="recognize",
    response_model=Recognition,
    responses=ERRORS,
    openapi_extra=_with_json(
        _views_body({"top_k": {"type": "integer", "minimum": 1}}, []), "RecognizeIn"
    ),
    summary="Recognize one object from a view triplet",
)
async def recognize(
    request: Request,
    service: ServiceDep,
    _role: ReadRole,
    top_k: int | None = Query(None, ge=1, description="overrides the body's top_k"),
) -> Recognition:
    mt = require_media(request, (MULTIPART, JSON))
    max_bytes = service.settings.max_image_bytes
    if mt == JSON:
        body: RecognizeIn = await read_json(request, RecognizeIn)
        images = decode_b64_views(body.views, max_bytes)
        k = body.top_k
    else:
        parsed = await read_multipart(request, max_bytes)
        images = parsed.examples[0]
        k = int_field(parsed.fields.get("top_k"), "top_k", 3)
        if k < 1:  # as the JSON body's schema says; checked even when ?top_k overrides it
            raise Unprocessable(f"top_k must be at least 1, got {k}")
    if top_k is not None:
        k = top_k

    def work() -> RecognitionResult:
        t0 = time.perf_counter()
        triplet = service.triplet_from_images(images)
        decode_ms = (time.perf_counter() - t0) * 1000
        return service.recognize(triplet, top_k=k, decode_ms=decode_ms)

    return _recognition(await run_in_threadpool(work))


def _accepted(result: TeachResult, job: dict[str, Any] | None = None) -> JSONResponse:
    body = result.body()
    if job is not None:
        body["job"] = job
    status = 200 if job is not None and job["status"] in ("succeeded", "failed") else 202
    if result.replayed:
        status = result.status_code if job is None else status
    headers = {"Location": f"/v1/jobs/{result.job_id}"}
    if result.replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(
        TeachAccepted.model_validate(body).model_dump(mode="json"), status, headers=headers
    )


@router.post(
    "/teach",
    operation_id="teach",
    status_code=202,
    response_model=TeachAccepted,
    responses={**ERRORS, 200: {"model": TeachAccepted, "description": "learned (?wait=true)"}},
    openapi_extra=_with_json(_views_body({"label": {"type": "string"}}, ["label"]), "TeachIn"),
    summary="Teach a label with one or more view triplets",
)
async def teach(
    request: Request,
    service: ServiceDep,
    _role: TeachRole,
    wait: bool = Query(False, description="block until the learning job has finished"),
    idempotency_key: str | None = Header(None, alias="Idempotency-Key", max_length=200),
) -> Response:
    mt = require_media(request, (MULTIPART, JSON))
    max_bytes = service.settings.max_image_bytes
    if mt == JSON:
        body: TeachIn = await read_json(request, TeachIn)
        if len(body.examples) > service.settings.max_examples_per_request:
            raise Unprocessable(
                f"at most {service.settings.max_examples_per_request} examples per request"
            )
        label = body.label
        examples = [
            decode_b64_views(e.views, max_bytes, f"examples[{i}].views")
            for i, e in enumerate(body.examples)
        ]
    else:
        parsed = await read_multipart(request, max_bytes)
        label = parsed.fields.get("label", "")
        if not label:
            raise Unprocessable("label: a text field 'label' is required")
        examples = parsed.examples
    digest = request_digest(label, *[v for ex in examples for v in ex])

    def work() -> TeachResult:
        triplets = [(service.triplet_from_images(ex), ex) for ex in examples]
        return service.teach(
            label, triplets, idempotency_key=idempotency_key, request_digest=digest
        )

    result = await run_in_threadpool(work)
    job = None
    if wait:
        job = await run_in_threadpool(
            service.wait_for_job, result.job_id, service.settings.teach_wait_timeout_s
        )
    return _accepted(result, job)


@router.post(
    "/correct",
    operation_id="correct",
    status_code=202,
    response_model=TeachAccepted,
    responses={**ERRORS, 404: {"model": Problem, "description": "recognition unknown/expired"}},
    summary="Correct a recognition (by id, or by resending the views) with the right label",
)
async def correct(
    body: CorrectIn,
    service: ServiceDep,
    _role: TeachRole,
    wait: bool = Query(False, description="block until the learning job has finished"),
    idempotency_key: str | None = Header(None, alias="Idempotency-Key", max_length=200),
) -> Response:
    if (body.recognition_id is None) == (body.views is None):
        raise Unprocessable("send exactly one of recognition_id or views")
    if body.recognition_id is not None:
        rec_id = body.recognition_id
        digest = request_digest("correct", rec_id, body.label)
        result = await run_in_threadpool(
            lambda: service.correct(
                rec_id, body.label, idempotency_key=idempotency_key, request_digest=digest
            )
        )
    else:
        assert body.views is not None
        images = decode_b64_views(body.views, service.settings.max_image_bytes)
        digest = request_digest("correct", body.label, *images)

        def work() -> TeachResult:
            triplet = service.triplet_from_images(images)
            return service.teach(
                body.label,
                [(triplet, images)],
                idempotency_key=idempotency_key,
                request_digest=digest,
                source="correct",
            )

        result = await run_in_threadpool(work)
    job = None
    if wait:
        job = await run_in_threadpool(
            service.wait_for_job, result.job_id, service.settings.teach_wait_timeout_s
        )
    return _accepted(result, job)
