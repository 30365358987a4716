"""Typed dependency aliases for routers."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.runtime.core import Den3dService


async def get_service(request: Request) -> Den3dService:
    """The app's service. ``async``: FastAPI runs a plain ``def`` dependency in the threadpool,
    which would cost every request a round trip to a worker thread and back."""
    service: Den3dService = request.app.state.service
    return service


ServiceDep = Annotated[Den3dService, Depends(get_service)]
