"""Every dependency a route needs, as an ``Annotated`` alias: the runtime's parts from the app's
typed state (:mod:`service.api.state`) and the role a request's API key grants.

Adding an endpoint: copy a router under :mod:`service.api.routers`, take what it needs from
here (``service: ServiceDep, _role: ReadRole``) and include it in
:func:`service.api.app.create_app`.

Every dependency is ``async``: FastAPI runs a plain ``def`` dependency in the threadpool, which
would cost every request a round trip to a worker thread and back. The role check runs on the
event loop before the route reads a byte of the body (no route declares a FastAPI body
parameter; ``tests/security`` asserts it) and never waits for a thread-pool slot behind slow
work.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPBearer

from service.api.probes import ConnectivityCheck, MetricsPage
from service.api.state import app_state
from service.learning.learning_monitor import LearningMonitor
from service.runtime.core import Den3dService
from service.security.auth import grant
from service.settings import Settings

#: Declares the Bearer scheme on every operation that checks a key, so ``/docs`` has an
#: Authorize button and generated clients send the header. It never raises by itself.
BEARER = HTTPBearer(auto_error=False, description="Authorization: Bearer <key>")


async def get_service(request: Request) -> Den3dService:
    """The recognition runtime (503 while the app starts or stops)."""
    return app_state(request.app).live.service


async def get_settings(request: Request) -> Settings:
    return app_state(request.app).settings


async def get_learning_monitor(request: Request) -> LearningMonitor:
    return app_state(request.app).live.learning_monitor


async def get_db_check(request: Request) -> ConnectivityCheck:
    return app_state(request.app).live.db_check


async def get_metrics_page(request: Request) -> MetricsPage:
    return app_state(request.app).live.metrics_page


def require(role: str) -> Callable[..., Awaitable[str]]:
    """A dependency that admits a bearer key whose role is at least ``role`` and answers the
    role the key has (:func:`service.security.auth.grant`)."""

    async def check(request: Request, _scheme: object = Depends(BEARER)) -> str:
        granted = grant(
            app_state(request.app).keyring,
            request.headers.get("authorization", ""),
            request.client.host if request.client else "?",
            list(request.query_params),
            role,
        )
        if granted.key_id is not None:
            request.state.key_id = granted.key_id
        return granted.role

    return check


def requested_by(request: Request, role: str) -> str:
    """Who asked, as recorded on a change and its version: ``api:<role>:key-<id>`` (no key)."""
    kid = getattr(request.state, "key_id", None)
    return f"api:{role}:key-{kid}" if kid else f"api:{role}:open-mode"


ServiceDep = Annotated[Den3dService, Depends(get_service)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
LearningMonitorDep = Annotated[LearningMonitor, Depends(get_learning_monitor)]
DbCheckDep = Annotated[ConnectivityCheck, Depends(get_db_check)]
MetricsPageDep = Annotated[MetricsPage, Depends(get_metrics_page)]
ReadRole = Annotated[str, Depends(require("read"))]
TeachRole = Annotated[str, Depends(require("teach"))]
AdminRole = Annotated[str, Depends(require("admin"))]
