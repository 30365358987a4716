"""Model versions: the list, one version, and activate / discard / pin (what ops gate and roll
back with)."""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query
from pydantic import BeforeValidator
from starlette.concurrency import run_in_threadpool

from service.api.deps import AdminRole, ReadRole, ServiceDep
from service.api.routers.common import (
    ERRORS,
    NOT_FOUND,
    as_schema,
)
from service.api.schemas import (
    ModelList,
    ModelVersionDetail,
    Problem,
)

router = APIRouter(prefix="/v1")


def _canonical_int(value: Any) -> Any:
    if isinstance(value, str) and not re.fullmatch(r"[1-9][0-9]{0,9}", value):
        raise ValueError("must be a positive integer written in plain digits, e.g. 3")
    return value


#: Canonical decimal integers only: "1.0", "+1", " 1", "01" and "1_0" (which int() reads as 10)
#: are refused, not resolved to a version the client did not name.
VersionPath = Annotated[
    int,
    BeforeValidator(_canonical_int),
    Path(ge=1, le=2**31 - 1, description="model version (a canonical decimal integer)"),
]


@router.get(
    "/models", operation_id="listModels", response_model=ModelList, responses=ERRORS, tags=["ops"]
)
async def list_models(
    service: ServiceDep,
    _role: ReadRole,
    limit: int = Query(100, ge=1, le=1000),
    offset: int = Query(0, ge=0, le=2**31 - 1),  # larger overflows SQLite's OFFSET
) -> ModelList:
    return as_schema(ModelList, await run_in_threadpool(service.catalog.models, limit, offset))


@router.get(
    "/models/{version}",
    operation_id="getModel",
    response_model=ModelVersionDetail,
    responses=NOT_FOUND,
    tags=["ops"],
)
async def get_model(
    service: ServiceDep, _role: ReadRole, version: VersionPath
) -> ModelVersionDetail:
    detail = await run_in_threadpool(service.model, version)
    return as_schema(ModelVersionDetail, detail)


@router.post(
    "/models/{version}/discard",
    operation_id="discardModel",
    response_model=ModelVersionDetail,
    responses={**NOT_FOUND, 409: {"model": Problem, "description": "the version is active"}},
    summary="Turn down a candidate or held version (admin); its head stays in history",
    tags=["ops"],
)
async def discard_model(
    service: ServiceDep, role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    detail = await run_in_threadpool(service.catalog.discard, version, f"api:{role}")
    return as_schema(ModelVersionDetail, detail)


_PIN_RESPONSES = {**NOT_FOUND, 409: {"model": Problem, "description": "its weights were pruned"}}


@router.post(
    "/models/{version}/pin",
    operation_id="pinModel",
    response_model=ModelVersionDetail,
    responses=_PIN_RESPONSES,
    summary="Keep a version's weights whatever the retention policy says (admin)",
    tags=["ops"],
)
async def pin_model(
    service: ServiceDep, _role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    detail = await run_in_threadpool(service.catalog.pin, version, True)
    return as_schema(ModelVersionDetail, detail)


@router.delete(
    "/models/{version}/pin",
    operation_id="unpinModel",
    response_model=ModelVersionDetail,
    responses=NOT_FOUND,
    summary="Let the retention policy prune a version's weights again (admin)",
    tags=["ops"],
)
async def unpin_model(
    service: ServiceDep, _role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    detail = await run_in_threadpool(service.catalog.pin, version, False)
    return as_schema(ModelVersionDetail, detail)


@router.post(
    "/models/{version}/activate",
    operation_id="activateModel",
    response_model=ModelVersionDetail,
    responses=NOT_FOUND,
    summary="Roll back or forward to a version (admin)",
    tags=["ops"],
)
async def activate_model(
    service: ServiceDep, role: AdminRole, version: VersionPath
) -> ModelVersionDetail:
    detail = await run_in_threadpool(service.activate, version, f"api:{role}")
    return as_schema(ModelVersionDetail, detail)
