"""Learning jobs: one, or the newest."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool

from service.api.deps import ReadRole, ServiceDep
from service.api.routers.common import (
    ERRORS,
    NOT_FOUND,
    IdPath,
    as_schema,
)
from service.api.schemas import (
    Job,
    JobList,
)

router = APIRouter(prefix="/v1")


def _shown_to(job: Job, role: str) -> Job:
    """A failed job's traceback is for admins (and the server log); others get its first line."""
    if role != "admin" and job.error:
        return job.model_copy(update={"error": job.error.split("\n", 1)[0]})
    return job


@router.get(
    "/jobs/{job_id}", operation_id="getJob", response_model=Job, responses=NOT_FOUND, tags=["ops"]
)
async def get_job(service: ServiceDep, role: ReadRole, job_id: IdPath) -> Job:
    job = await run_in_threadpool(service.catalog.job, job_id)
    return _shown_to(as_schema(Job, job), role)


@router.get(
    "/jobs", operation_id="listJobs", response_model=JobList, responses=ERRORS, tags=["ops"]
)
async def list_jobs(
    service: ServiceDep,
    role: ReadRole,
    limit: int = Query(50, ge=1, le=500),
    status: Literal["queued", "running", "succeeded", "failed"] | None = None,
) -> JobList:
    jobs = await run_in_threadpool(service.catalog.jobs, limit, status)
    return JobList(jobs=[_shown_to(as_schema(Job, j), role) for j in jobs])
