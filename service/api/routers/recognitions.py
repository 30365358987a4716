"""Recognize a view triplet, a batch of them or a point cloud; the recognitions kept for
``correct``, their views, and forgetting a correction."""

from __future__ import annotations

import time

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from models.views import ViewTriplet, decoded_pixels
from service.api.cloud_input import cloud_body, read_cloud
from service.api.deps import AdminRole, ReadRole, ServiceDep, requested_by
from service.api.http_input import (
    decode_b64_views,
    int_field,
    parse_json,
    points_from_json,
    read_json,
    read_multipart,
    require_media,
)
from service.api.problems import item_problem
from service.api.routers.common import (
    ACCEPTED,
    CHANGE_ERRORS,
    ERRORS,
    JSON,
    MULTIPART,
    NOT_FOUND,
    IdPath,
    Purge,
    Wait,
    answer_change,
    as_schema,
    recognition_body,
    views_body,
    with_json,
)
from service.api.schemas import (
    BatchItemOut,
    ChangeAccepted,
    CloudIn,
    Problem,
    RecentRecognition,
    Recognition,
    RecognitionList,
    RecognizeBatchIn,
    RecognizeBatchOut,
    RecognizeIn,
)
from service.errors import Unprocessable
from service.runtime.core import RecognitionResult

router = APIRouter(prefix="/v1")


@router.post(
    "/recognize",
    operation_id="recognize",
    response_model=Recognition,
    responses=ERRORS,
    openapi_extra=with_json(
        views_body({"top_k": {"type": "integer", "minimum": 1}}, []), "RecognizeIn"
    ),
    summary="Recognize one object from a view triplet",
    tags=["objects"],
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
    tags=["objects"],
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
    "/recognize/cloud",
    operation_id="recognizeCloud",
    response_model=Recognition,
    responses=ERRORS,
    openapi_extra=cloud_body(CloudIn.model_json_schema()),
    summary="Recognize one object from its segmented point cloud",
    tags=["objects"],
)
async def recognize_cloud(
    request: Request,
    service: ServiceDep,
    _role: ReadRole,
    top_k: int | None = Query(None, ge=1, description="overrides the body's top_k (default 3)"),
) -> Recognition:
    t0 = time.perf_counter()
    # The body first, then the slot: a trickled body holds a connection, never a slot.
    cloud = await read_cloud(request, service.settings, CloudIn)
    k = top_k if top_k is not None else cloud.top_k or 3

    def work() -> RecognitionResult:
        triplet = service.triplet_from_points(cloud.points)
        decode_ms = (time.perf_counter() - t0) * 1000  # parsing + projection
        return service.recognize(triplet, top_k=k, decode_ms=decode_ms)

    with service.admission.slot():  # 503 at once when too many are in flight
        return recognition_body(await run_in_threadpool(work))


@router.get(
    "/recognitions",
    operation_id="listRecognitions",
    response_model=RecognitionList,
    responses=ERRORS,
    summary="The newest kept recognitions (to review and correct them)",
    tags=["ops"],
)
async def list_recognitions(
    service: ServiceDep, _role: ReadRole, limit: int = Query(50, ge=1, le=500)
) -> RecognitionList:
    def read() -> RecognitionList:
        service.recognition_log.flush()  # what this process answered is listed
        recent = service.catalog.recent_recognitions(limit)
        return RecognitionList(recognitions=[as_schema(RecentRecognition, r) for r in recent])

    return await run_in_threadpool(read)


@router.get(
    "/recognitions/{recognition_id}/views.png",
    operation_id="getRecognitionViews",
    responses={**NOT_FOUND, 200: {"content": {"image/png": {}}, "description": "the 3 views"}},
    response_class=Response,
    tags=["ops"],
)
async def recognition_views(
    service: ServiceDep, _role: ReadRole, recognition_id: IdPath
) -> Response:
    png = await run_in_threadpool(service.recognition_png, recognition_id)
    return Response(png, media_type="image/png")


@router.delete(
    "/recognitions/{recognition_id}/correction",
    operation_id="forgetCorrection",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Forget the example a wrong correct of this recognition stored (admin)",
    tags=["lifecycle"],
)
async def forget_correction(
    request: Request,
    service: ServiceDep,
    role: AdminRole,
    recognition_id: IdPath,
    purge: Purge = False,
    wait: Wait = False,
) -> Response:
    by = requested_by(request, role)
    return await answer_change(
        service,
        lambda: service.changes.forget_correction(recognition_id, by=by, purge=purge),
        wait,
    )
