"""Categories: the list, forget / rename / merge (undo as new versions), learning one again and
its stored examples. Destructive operations need the admin role."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from service.api.deps import AdminRole, ReadRole, ServiceDep, requested_by
from service.api.http_input import read_json, require_media
from service.api.routers.common import (
    ACCEPTED,
    CHANGE_ERRORS,
    ERRORS,
    JSON,
    Purge,
    Wait,
    answer_change,
    as_schema,
    await_job,
)
from service.api.schemas import (
    MAX_LABEL_LENGTH,
    Category,
    CategoryList,
    ChangeAccepted,
    ExampleList,
    LearnAccepted,
    MergeIn,
    Problem,
    RenameIn,
)
from service.runtime.core import validate_label

router = APIRouter(prefix="/v1")


#: A category name in the path (URL-encoded by the client); looked up NFC-normalised.
NamePath = Annotated[str, Path(min_length=1, max_length=MAX_LABEL_LENGTH)]


async def category_name(name: NamePath) -> str:
    """A category name from the path, validated exactly as a label is (422 for a NUL or any
    other character no label may hold: never a database error), NFC-normalised."""
    return validate_label(name)


CategoryName = Annotated[str, Depends(category_name)]


@router.get(
    "/categories",
    operation_id="listCategories",
    response_model=CategoryList,
    responses=ERRORS,
    tags=["ops"],
)
async def list_categories(service: ServiceDep, _role: ReadRole) -> CategoryList:
    categories = await run_in_threadpool(service.categories)
    return CategoryList(categories=[as_schema(Category, c) for c in categories])


@router.delete(
    "/categories/{name:path}",
    operation_id="forgetCategory",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Forget a category (admin): a new version without it",
    tags=["lifecycle"],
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
    return await answer_change(
        service, lambda: service.changes.forget_category(name, by=by, purge=purge), wait
    )


@router.patch(
    "/categories/{name:path}",
    operation_id="renameCategory",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Rename a category (admin): a new version with the new name",
    tags=["lifecycle"],
)
async def rename_category(
    request: Request, service: ServiceDep, role: AdminRole, name: CategoryName, wait: Wait = False
) -> Response:
    require_media(request, (JSON,))
    body: RenameIn = await read_json(request, RenameIn)
    by = requested_by(request, role)
    return await answer_change(
        service, lambda: service.changes.rename(name, body.name, by=by), wait
    )


@router.post(
    "/categories/{name:path}/merge",
    operation_id="mergeCategory",
    status_code=202,
    response_model=ChangeAccepted,
    responses={**CHANGE_ERRORS, **ACCEPTED},
    summary="Merge a category into another (admin): one object heard under two names",
    tags=["lifecycle"],
)
async def merge_category(
    request: Request, service: ServiceDep, role: AdminRole, name: CategoryName, wait: Wait = False
) -> Response:
    require_media(request, (JSON,))
    body: MergeIn = await read_json(request, MergeIn)
    by = requested_by(request, role)
    into = validate_label(body.into)  # as the path's name: 422, never a database error
    return await answer_change(service, lambda: service.changes.merge(name, into, by=by), wait)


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
    tags=["lifecycle"],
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
    tags=["lifecycle"],
)
async def category_examples(
    service: ServiceDep,
    _role: ReadRole,
    name: CategoryName,
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0, le=2**31 - 1),
) -> ExampleList:
    page = await run_in_threadpool(
        lambda: service.changes.examples(name, limit=limit, offset=offset)
    )
    return as_schema(ExampleList, page)
