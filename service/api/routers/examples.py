"""Teach and correct (the examples they store), an example's views, and forgetting an example
or a whole teach."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from models.den import MAX_CATEGORY_NAME
from service.api.cloud_input import cloud_body, read_cloud
from service.api.deps import AdminRole, ReadRole, ServiceDep, TeachRole, requested_by
from service.api.http_input import (
    decode_b64_views,
    parse_json,
    read_json,
    read_multipart,
    require_media,
)
from service.api.routers.common import (
    ACCEPTED,
    CHANGE_ERRORS,
    ERRORS,
    JSON,
    MULTIPART,
    IdempotencyKey,
    IdPath,
    Purge,
    Wait,
    answer_change,
    answer_teach,
    views_body,
    with_json,
)
from service.api.schemas import (
    ChangeAccepted,
    CorrectIn,
    Problem,
    TeachAccepted,
    TeachCloudIn,
    TeachIn,
)
from service.errors import Unprocessable
from service.runtime.core import request_digest

router = APIRouter(prefix="/v1")


@router.post(
    "/teach",
    operation_id="teach",
    status_code=202,
    response_model=TeachAccepted,
    responses={**ERRORS, 200: {"model": TeachAccepted, "description": "learned (?wait=true)"}},
    openapi_extra=with_json(views_body({"label": {"type": "string"}}, ["label"]), "TeachIn"),
    summary="Teach a label with one or more view triplets",
    tags=["objects"],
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
    tags=["objects"],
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


@router.post(
    "/teach/cloud",
    operation_id="teachCloud",
    status_code=202,
    response_model=TeachAccepted,
    responses={**ERRORS, 200: {"model": TeachAccepted, "description": "learned (?wait=true)"}},
    openapi_extra=cloud_body(TeachCloudIn.model_json_schema()),
    summary="Teach a label with one object's segmented point cloud",
    tags=["objects"],
)
async def teach_cloud(
    request: Request,
    service: ServiceDep,
    _role: TeachRole,
    label: str | None = Query(
        None, min_length=1, max_length=MAX_CATEGORY_NAME, description="or JSON 'label'"
    ),
    wait: Wait = False,
    idempotency_key: IdempotencyKey = None,
) -> Response:
    cloud = await read_cloud(request, service.settings, TeachCloudIn)
    if label is not None and cloud.label is not None and label != cloud.label:
        raise Unprocessable(f"label given twice and differently: {label!r} and {cloud.label!r}")
    name = label if label is not None else cloud.label
    if name is None:
        raise Unprocessable("label: pass ?label=... (or a JSON field 'label')")
    points = cloud.points
    digest = request_digest("cloud", name, np.ascontiguousarray(points, dtype="<f8").tobytes())

    result = await run_in_threadpool(
        lambda: service.teach_cloud(
            name, points, idempotency_key=idempotency_key, request_digest=digest
        )
    )
    return await answer_teach(service, result, wait)


@router.get(
    "/examples/{example_id}/views.png",
    operation_id="getExampleViews",
    responses={**CHANGE_ERRORS, 200: {"content": {"image/png": {}}, "description": "3 views"}},
    response_class=Response,
    tags=["lifecycle"],
)
async def example_views(service: ServiceDep, _role: ReadRole, example_id: IdPath) -> Response:
    png = await run_in_threadpool(service.catalog.example_png, example_id)
    return Response(png, media_type="image/png", headers={"Cache-Control": "private, max-age=60"})


@router.delete(
    "/examples/{example_id}",
    operation_id="forgetExample",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Forget one example (admin): never replayed again; its category is re-fitted",
    tags=["lifecycle"],
)
async def forget_example(
    request: Request,
    service: ServiceDep,
    role: AdminRole,
    example_id: IdPath,
    purge: Purge = False,
    wait: Wait = False,
) -> Response:
    by = requested_by(request, role)
    return await answer_change(
        service,
        lambda: service.changes.forget_examples(
            [example_id], by=by, purge=purge, what=f"example {example_id}"
        ),
        wait,
    )


@router.delete(
    "/teaches/{teach_id}",
    operation_id="forgetTeach",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Forget every example one teach stored (admin): one change, one new version",
    tags=["lifecycle"],
)
async def forget_teach(
    request: Request,
    service: ServiceDep,
    role: AdminRole,
    teach_id: IdPath,
    purge: Purge = False,
    wait: Wait = False,
) -> Response:
    """``teach_id`` is in the teach's (or correct's) answer and on each stored example."""
    by = requested_by(request, role)
    return await answer_change(
        service, lambda: service.changes.forget_teach(teach_id, by=by, purge=purge), wait
    )
