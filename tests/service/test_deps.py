"""Route dependencies (service/api/deps.py, service/security/auth.py): none of them may be a plain
``def``.

FastAPI runs a synchronous dependency in the threadpool, so one such dependency costs every
request of its routes a round trip to a worker thread and back before the route starts; on the
recognize path that was the service lookup (issue 14).
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from collections.abc import Iterator
from typing import Any

from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute, APIRouter

import service.api.routers


def _calls(dependant: Dependant) -> Iterator[Any]:
    for sub in dependant.dependencies:
        if sub.call is not None:
            yield sub.call
        yield from _calls(sub)


def _is_async(call: Any) -> bool:
    if inspect.isroutine(call):
        return inspect.iscoroutinefunction(call)
    return inspect.iscoroutinefunction(type(call).__call__)


def test_no_route_dependency_runs_in_the_threadpool() -> None:
    routes = []
    for info in pkgutil.iter_modules(service.api.routers.__path__):
        module = importlib.import_module(f"service.api.routers.{info.name}")
        router = getattr(module, "router", None)
        if isinstance(router, APIRouter):
            routes += [r for r in router.routes if isinstance(r, APIRoute)]
    checked = {id(c): c for r in routes for c in _calls(r.dependant)}
    assert len(checked) >= 3  # the service lookup and the role checks at least
    sync = sorted(getattr(c, "__qualname__", repr(c)) for c in checked.values() if not _is_async(c))
    assert not sync, f"synchronous dependencies (each costs a threadpool hop): {sync}"
    recognize = next(r for r in routes if r.path.endswith("/recognize"))
    assert "get_service" in {getattr(c, "__name__", "") for c in _calls(recognize.dependant)}
