"""Jobs, model versions, categories, recognitions: what ops look at."""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query
from fastapi.responses import Response
from pydantic import BeforeValidator
from starlette.concurrency import run_in_threadpool

from service.auth import AdminRole, ReadRole
from service.deps import ServiceDep
from service.routers.common import ERRORS
from service.schemas import (
    ID_PATTERN,
    MAX_ID_LENGTH,
    CategoryList,
    Job,
    JobList,
    ModelList,
    ModelVersionDetail,
    Problem,
    RecognitionList,
)


def _canonical_int(value: Any) -> Any:
    if isinstance(value, str) and not re.fullmatch(r"[1-9][0-9]{0,9}", value):
        raise ValueError("must be a positive integer written in plain digits, e.g. 3")
    return value


router = APIRouter(prefix="/v1", tags=["ops"])

#: Canonical decimal integers only: "1.0", "+1", " 1", "01" and "1_0" (which int() reads as 10)
#: are refused, not resolved to a version the client did not name.
VersionPath = Annotated[
    int,
    BeforeValidator(_canonical_int),
    Path(ge=1, le=2**31 - 1, description="model version (a canonical decimal integer)"),
]
IdPath = Annotated[str, Path(max_length=MAX_ID_LENGTH, pattern=ID_PATTERN)]
NOT_FOUND = {**ERRORS, 404: {"model": Problem, "description": "not found"}}


def _shown_to(job: Job, role: str) -> Job:
    """A failed job's traceback is for admins (and the server log); others get its first line."""
    if role != "admin" and job.error:
        return job.model_copy(update={"error": job.error.split("\n", 1)[0]})
    return job


@router.get("/jobs/{job_id}", operation_id="getJob", response_model=Job, responses=NOT_FOUND)
async def get_job(service: ServiceDep, role: ReadRole, job_id: IdPath) -> Job:
    return _shown_to(await run_in_threadpool(service.catalog.job, job_id), role)


@router.get("/jobs", operation_id="listJobs", response_model=JobList, responses=ERRORS)
async def list_jobs(
    service: ServiceDep,
    role: ReadRole,
    limit: int = Query(50, ge=1, le=500),
    status: Literal["queued", "running", "succeeded", "failed"] | None = None,
) -> JobList:
    jobs = await run_in_threadpool(service.catalog.jobs, limit, status)
    return JobList(jobs=[_shown_to(j, role) for j in jobs])


@router.get("/models", operation_id="listModels", response_model=ModelList, responses=ERRORS)
async def list_models(
    service: ServiceDep,
    _role: ReadRole,
    limit: int = Query(100, ge=1, le=1000),
    offset: int = Query(0, ge=0, le=2**31 - 1),  # larger overflows SQLite's OFFSET
) -> ModelList:
    return await run_in_threadpool(service.catalog.models, limit, offset)


@router.get(
    "/models/{version}",
    operation_id="getModel",
    response_model=ModelVersionDetail,
    responses=NOT_FOUND,
)
async def get_model(
    service: ServiceDep, _role: ReadRole, version: VersionPath
) -> ModelVersionDetail:
    return await run_in_threadpool(service.model, version)


@router.post(
    "/models/{version}/discard",
    operation_id="discardModel",
    response_model=ModelVersionDetail,
    responses={**NOT_FOUND, 409: {"model": Problem, "description": "the version is active"}},
    summary="Turn down a candidate or held version (admin); its head stays in history",
)
async def discard_model(
    service: ServiceDep, role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    return await run_in_threadpool(service.catalog.discard, version, f"api:{role}")


_PIN_RESPONSES = {**NOT_FOUND, 409: {"model": Problem, "description": "its weights were pruned"}}


@router.post(
    "/models/{version}/pin",
    operation_id="pinModel",
    response_model=ModelVersionDetail,
    responses=_PIN_RESPONSES,
    summary="Keep a version's weights whatever the retention policy says (admin)",
)
async def pin_model(
    service: ServiceDep, _role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    return await run_in_threadpool(service.catalog.pin, version, True)


@router.delete(
    "/models/{version}/pin",
    operation_id="unpinModel",
    response_model=ModelVersionDetail,
    responses=NOT_FOUND,
    summary="Let the retention policy prune a version's weights again (admin)",
)
async def unpin_model(
    service: ServiceDep, _role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    return await run_in_threadpool(service.catalog.pin, version, False)


@router.get(
    "/recognitions",
    operation_id="listRecognitions",
    response_model=RecognitionList,
    responses=ERRORS,
    summary="The newest kept recognitions (to review and correct them)",
)
async def list_recognitions(
    service: ServiceDep, _role: ReadRole, limit: int = Query(50, ge=1, le=500)
) -> RecognitionList:
    def read() -> RecognitionList:
        service.recognition_log.flush()  # what this process answered is listed
        return RecognitionList(recognitions=service.catalog.recent_recognitions(limit))

    return await run_in_threadpool(read)


@router.post(
    "/models/{version}/activate",
    operation_id="activateModel",
    response_model=ModelVersionDetail,
    responses=NOT_FOUND,
    summary="Roll back or forward to a version (admin)",
)
async def activate_model(
    service: ServiceDep, role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    return await run_in_threadpool(service.activate, version, f"api:{role}")


@router.get(
    "/categories", operation_id="listCategories", response_model=CategoryList, responses=ERRORS
)
async def list_categories(service: ServiceDep, _role: ReadRole) -> CategoryList:
    return CategoryList(categories=await run_in_threadpool(service.categories))


@router.get(
    "/recognitions/{recognition_id}/views.png",
    operation_id="getRecognitionViews",
    responses={**NOT_FOUND, 200: {"content": {"image/png": {}}, "description": "the 3 views"}},
    response_class=Response,
)
async def recognition_views(
    service: ServiceDep, _role: ReadRole, recognition_id: IdPath
) -> Response:
    png = await run_in_threadpool(service.recognition_png, recognition_id)
    return Response(png, media_type="image/png")
