"""The change log: every forget, rename and merge asked for, and the version that applied it."""

from __future__ import annotations

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool

from service.api.deps import ReadRole, ServiceDep
from service.api.routers.common import (
    ERRORS,
    as_schema,
)
from service.api.schemas import (
    Change,
    ChangeList,
)

router = APIRouter(prefix="/v1")


@router.get(
    "/changes",
    operation_id="listChanges",
    response_model=ChangeList,
    responses=ERRORS,
    tags=["lifecycle"],
)
async def list_changes(
    service: ServiceDep, _role: ReadRole, limit: int = Query(50, ge=1, le=500)
) -> ChangeList:
    changes = await run_in_threadpool(service.changes.changes, limit)
    return ChangeList(changes=[as_schema(Change, c) for c in changes])
