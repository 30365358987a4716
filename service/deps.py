"""Typed dependency aliases for routers."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.core import Den3dService


def get_service(request: Request) -> Den3dService:
    service: Den3dService = request.app.state.service
    return service


ServiceDep = Annotated[Den3dService, Depends(get_service)]
