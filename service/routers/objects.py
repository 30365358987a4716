"""recognize / teach / correct."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from models.views import ViewTriplet, decoded_pixels
from service.auth import ReadRole, TeachRole
from service.core import RecognitionResult, request_digest
from service.deps import ServiceDep
from service.errors import Unprocessable, item_problem
from service.http_input import (
    decode_b64_views,
    int_field,
    parse_json,
    points_from_json,
    read_json,
    read_multipart,
    require_media,
)
from service.routers.common import (
    ERRORS,
    JSON,
    MULTIPART,
    IdempotencyKey,
    Wait,
    answer_teach,
    recognition_body,
)
from service.schemas import (
    BatchItemOut,
    CorrectIn,
    Problem,
    Recognition,
    RecognizeBatchIn,
    RecognizeBatchOut,
    RecognizeIn,
    TeachAccepted,
    TeachIn,
)

router = APIRouter(prefix="/v1", tags=["objects"])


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
        for model in (RecognizeIn, TeachIn, CorrectIn, RecognizeBatchIn):
            body = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in body.pop("$defs", {}).items():
                components.setdefault(name, sub)
            components[model.__name__] = body
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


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
    images, k = await _read_recognize(request, service, top_k)

    def work() -> RecognitionResult:
        t0 = time.perf_counter()
        triplet = service.triplet_from_images(images)
        decode_ms = (time.perf_counter() - t0) * 1000
        return service.recognize(triplet, top_k=k, decode_ms=decode_ms, originals=images)

    # The slot is taken once the body is in: a client that trickles its body (or never sends
    # it) holds a connection, bounded by DEN3D_BODY_TIMEOUT_S, but no recognition slot.
    with service.admission.slot():  # 503 at once when too many are in flight
        return recognition_body(await run_in_threadpool(work))


async def _read_recognize(
    request: Request, service: ServiceDep, top_k: int | None
) -> tuple[list[bytes], int]:
    """The three encoded views and ``top_k`` of a recognize body (multipart or JSON)."""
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
    return images, top_k if top_k is not None else k


@router.post(
    "/recognize/batch",
    operation_id="recognizeBatch",
    response_model=RecognizeBatchOut,
    responses=ERRORS,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {JSON: {"schema": {"$ref": "#/components/schemas/RecognizeBatchIn"}}},
        }
    },
    summary="Recognize several objects of one frame in one call (views or point clouds)",
)
async def recognize_batch(
    request: Request, service: ServiceDep, _role: ReadRole
) -> RecognizeBatchOut:
    """Items go through the backbone together and are answered in order; a bad item gets its
    own ``error`` (a problem body) and the others are still recognized."""
    require_media(request, (JSON,))
    settings = service.settings
    raw = await request.body()
    # A cheap bound before parsing: every item holds "views" or "points".
    if raw.count(b'"views"') + raw.count(b'"points"') > settings.max_batch_items:
        raise Unprocessable(f"items: at most {settings.max_batch_items} items per request")
    body = await run_in_threadpool(parse_json, raw, RecognizeBatchIn)
    if len(body.items) > settings.max_batch_items:
        raise Unprocessable(f"items: at most {settings.max_batch_items} items per request")
    with service.admission.slot(len(body.items)):
        return await _recognize_batch(request, service, body)


async def _recognize_batch(
    request: Request, service: ServiceDep, body: RecognizeBatchIn
) -> RecognizeBatchOut:
    settings = service.settings

    def work() -> RecognizeBatchOut:
        t0 = time.perf_counter()
        triplets: list[ViewTriplet] = []
        originals: list[list[bytes] | None] = []
        where: list[int] = []
        errors: dict[int, Problem] = {}
        pixels = 0  # decoded so far, all views together (DEN3D_MAX_BATCH_PIXELS)
        for i, item in enumerate(body.items):
            at = f"items[{i}]"
            try:
                if (item.views is None) == (item.points is None):
                    raise Unprocessable("send exactly one of views or points")
                if item.views is not None:
                    images = decode_b64_views(item.views, settings.max_image_bytes, "views")
                    cost = sum(decoded_pixels(v, settings.max_image_pixels) for v in images)
                    if pixels + cost > settings.max_batch_pixels:
                        raise Unprocessable(
                            f"views: this item's views would decode to {cost} pixels, past "
                            f"the {settings.max_batch_pixels} one request may decode "
                            "(DEN3D_MAX_BATCH_PIXELS); send smaller views or fewer items"
                        )
                    pixels += cost
                    triplets.append(service.triplet_from_images(images))
                    originals.append(images)
                else:
                    assert item.points is not None
                    points = points_from_json(item.points, settings)
                    triplets.append(service.triplet_from_points(points))
                    originals.append(None)
                where.append(i)
            except Exception as exc:
                problem = item_problem(exc, at)
                if problem is None:
                    raise
                errors[i] = Problem.model_validate({**problem, "instance": request.url.path})
        decode_ms = (time.perf_counter() - t0) * 1000
        results = service.recognize_many(
            triplets, top_k=body.top_k, decode_ms=decode_ms, originals=originals
        )
        answered = dict(zip(where, results, strict=True))
        return RecognizeBatchOut(
            items=[
                BatchItemOut(result=recognition_body(answered[i]))
                if i in answered
                else BatchItemOut(error=errors[i])
                for i in range(len(body.items))
            ]
        )

    return await run_in_threadpool(work)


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
    wait: Wait = False,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    mt = require_media(request, (MULTIPART, JSON))
    max_bytes = service.settings.max_image_bytes
    if mt == JSON:
        limit = service.settings.max_examples_per_request
        raw = await request.body()
        # A cheap upper bound first (base64 and labels hold no quotes), so a body of a million
        # examples is refused at once rather than after seconds of validation.
        if raw.count(b'"views"') > limit:
            raise Unprocessable(f"examples: at most {limit} examples per request")
        body = await run_in_threadpool(parse_json, raw, TeachIn)
        if len(body.examples) > limit:
            raise Unprocessable(f"examples: at most {limit} examples per request")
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
    result = await run_in_threadpool(
        lambda: service.teach_views(
            label, examples, idempotency_key=idempotency_key, request_digest=digest
        )
    )
    return await answer_teach(service, result, wait)


@router.post(
    "/correct",
    operation_id="correct",
    status_code=202,
    response_model=TeachAccepted,
    responses={**ERRORS, 404: {"model": Problem, "description": "recognition unknown/expired"}},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {JSON: {"schema": {"$ref": "#/components/schemas/CorrectIn"}}},
        }
    },
    summary="Correct a recognition (by id, or by resending the views) with the right label",
)
async def correct(
    request: Request,
    service: ServiceDep,
    _role: TeachRole,
    wait: Wait = False,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    # Read by hand, after the key check: a FastAPI body parameter would be parsed first.
    require_media(request, (JSON,))
    body: CorrectIn = await read_json(request, CorrectIn)
    if (body.recognition_id is None) == (body.views is None):
        raise Unprocessable("send exactly one of recognition_id or views")
    if body.recognition_id is not None:
        rec_id = body.recognition_id
        digest = request_digest("correct", rec_id, body.label)
        result = await run_in_threadpool(
            lambda: service.correct(
                body.label,
                recognition_id=rec_id,
                idempotency_key=idempotency_key,
                request_digest=digest,
            )
        )
    else:
        assert body.views is not None
        images = decode_b64_views(body.views, service.settings.max_image_bytes)
        digest = request_digest("correct", body.label, *images)
        result = await run_in_threadpool(
            lambda: service.correct(
                body.label, views=images, idempotency_key=idempotency_key, request_digest=digest
            )
        )
    return await answer_teach(service, result, wait)
