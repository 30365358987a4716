"""Undo as new versions: forget / rename / merge categories, forget examples (one, or one
teach's), the change log, a category's stored examples. Destructive operations need the admin
role."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from service.auth import AdminRole, ReadRole, requested_by
from service.changes import ChangeResult
from service.core import validate_label
from service.deps import ServiceDep
from service.http_input import read_json, require_media
from service.routers.common import ERRORS, JSON, Wait, await_job
from service.schemas import (
    ID_PATTERN,
    MAX_ID_LENGTH,
    MAX_LABEL_LENGTH,
    ChangeAccepted,
    ChangeList,
    ExampleList,
    LearnAccepted,
    MergeIn,
    Problem,
    RenameIn,
)

router = APIRouter(prefix="/v1", tags=["lifecycle"])

#: A category name in the path (URL-encoded by the client); looked up NFC-normalised.
NamePath = Annotated[str, Path(min_length=1, max_length=MAX_LABEL_LENGTH)]


async def category_name(name: NamePath) -> str:
    """A category name from the path, validated exactly as a label is (422 for a NUL or any
    other character no label may hold: never a database error), NFC-normalised."""
    return validate_label(name)


CategoryName = Annotated[str, Depends(category_name)]
IdPath = Annotated[str, Path(max_length=MAX_ID_LENGTH, pattern=ID_PATTERN)]
Purge = Annotated[
    bool,
    Query(description="delete the examples outright (views and features), not tombstone them"),
]
CHANGE_ERRORS: dict[int | str, dict[str, Any]] = {
    **ERRORS,
    404: {"model": Problem, "description": "no such category or example"},
    409: {"model": Problem, "description": "would leave fewer than two categories / name taken"},
}
ACCEPTED: dict[int | str, dict[str, Any]] = {
    200: {"model": ChangeAccepted, "description": "applied (?wait=true), or already made"},
    202: {"model": ChangeAccepted, "description": "recorded; the new version is being made"},
}


async def _answer(service: ServiceDep, run: Callable[[], ChangeResult], wait: bool) -> Response:
    result = await run_in_threadpool(run)
    job = None
    if wait and result.job_id is not None and not result.replayed:
        job = await await_job(service, result.job_id, service.settings.teach_wait_timeout_s)
    done = result.replayed or (job is not None and job.status in ("succeeded", "failed"))
    body = ChangeAccepted(change=result.change, job=job, replayed=result.replayed)
    headers = {"Location": f"/v1/jobs/{result.job_id}"} if result.job_id else {}
    if result.replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(body.model_dump(mode="json"), 200 if done else 202, headers=headers)


@router.delete(
    "/categories/{name:path}",
    operation_id="forgetCategory",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Forget a category (admin): a new version without it",
)
async def forget_category(
    request: Request,
    service: ServiceDep,
    role: AdminRole,
    name: CategoryName,
    purge: Purge = False,
    wait: Wait = False,
) -> Response:
    by = requested_by(request, role)
    return await _answer(
        service, lambda: service.changes.forget_category(name, by=by, purge=purge), wait
    )


@router.patch(
    "/categories/{name:path}",
    operation_id="renameCategory",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Rename a category (admin): a new version with the new name",
)
async def rename_category(
    request: Request, service: ServiceDep, role: AdminRole, name: CategoryName, wait: Wait = False
) -> Response:
    require_media(request, (JSON,))
    body: RenameIn = await read_json(request, RenameIn)
    by = requested_by(request, role)
    return await _answer(service, lambda: service.changes.rename(name, body.name, by=by), wait)


@router.post(
    "/categories/{name:path}/merge",
    operation_id="mergeCategory",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Merge a category into another (admin): one object heard under two names",
)
async def merge_category(
    request: Request, service: ServiceDep, role: AdminRole, name: CategoryName, wait: Wait = False
) -> Response:
    require_media(request, (JSON,))
    body: MergeIn = await read_json(request, MergeIn)
    by = requested_by(request, role)
    into = validate_label(body.into)  # as the path's name: 422, never a database error
    return await _answer(service, lambda: service.changes.merge(name, into, by=by), wait)


@router.post(
    "/categories/{name:path}/learn",
    operation_id="learnCategory",
    status_code=202,
    response_model=LearnAccepted,
    responses={
        **ERRORS,
        404: {"model": Problem, "description": "no such category"},
        409: {"model": Problem, "description": "already learned, or no example to learn"},
        200: {"model": LearnAccepted, "description": "learned (?wait=true)"},
    },
    summary="Learn a category the active version lacks (admin): after a rollback",
)
async def learn_category(
    service: ServiceDep, _role: AdminRole, name: NamePath, wait: Wait = False
) -> Response:
    """A category whose examples only versions that are not active learned (its ``state`` is
    ``not_learned``) is learned into the next version, gated as a teach is."""
    result = await run_in_threadpool(service.changes.learn, name)
    job = None
    if wait:
        job = await await_job(service, result.job_id, service.settings.teach_wait_timeout_s)
    body = LearnAccepted(
        category=result.category,
        examples_queued=result.examples_queued,
        job_id=result.job_id,
        job=job,
    )
    done = job is not None and job.status in ("succeeded", "failed")
    headers = {"Location": f"/v1/jobs/{result.job_id}"}
    return JSONResponse(body.model_dump(mode="json"), 200 if done else 202, headers=headers)


@router.get(
    "/categories/{name:path}/examples",
    operation_id="listCategoryExamples",
    response_model=ExampleList,
    responses=CHANGE_ERRORS,
    summary="A category's stored examples, newest first, with links to their views",
)
async def category_examples(
    service: ServiceDep,
    _role: ReadRole,
    name: CategoryName,
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0, le=2**31 - 1),
) -> ExampleList:
    return await run_in_threadpool(
        lambda: service.changes.examples(name, limit=limit, offset=offset)
    )


@router.get(
    "/examples/{example_id}/views.png",
    operation_id="getExampleViews",
    responses={**CHANGE_ERRORS, 200: {"content": {"image/png": {}}, "description": "3 views"}},
    response_class=Response,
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
    return await _answer(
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
    return await _answer(
        service, lambda: service.changes.forget_teach(teach_id, by=by, purge=purge), wait
    )


@router.delete(
    "/recognitions/{recognition_id}/correction",
    operation_id="forgetCorrection",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Forget the example a wrong correct of this recognition stored (admin)",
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
    return await _answer(
        service,
        lambda: service.changes.forget_correction(recognition_id, by=by, purge=purge),
        wait,
    )


@router.get("/changes", operation_id="listChanges", response_model=ChangeList, responses=ERRORS)
async def list_changes(
    service: ServiceDep, _role: ReadRole, limit: int = Query(50, ge=1, le=500)
) -> ChangeList:
    return ChangeList(changes=await run_in_threadpool(service.changes.changes, limit))
