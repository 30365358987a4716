"""Optional OpenTelemetry tracing: off by default, on with ``DEN3D_OTEL_ENABLED=true``.

When on, an API process traces every HTTP request (``opentelemetry-instrumentation-fastapi``:
one server span per request, W3C ``traceparent`` from the client continued, the request id as
``den3d.request_id``) and every SQL statement of its engine
(``opentelemetry-instrumentation-sqlalchemy``: statements with placeholders, never the bound
values, and the URL without its password); a worker traces each job it runs (``den3d.job``,
with its id, kind and outcome) and its stages, and its SQL. The teach or correct request that
queued a job carries the same ``den3d.job_id``, so one search finds both sides. Spans go to
an OTLP/HTTP collector (``DEN3D_OTEL_EXPORTER=otlp``; endpoint, headers and service name from
the standard ``OTEL_EXPORTER_OTLP_*`` and ``OTEL_SERVICE_NAME`` variables) or to standard
output (``console``), batched on a background thread, so a slow or absent collector never
delays a request.

When off, den3d imports nothing of OpenTelemetry and nothing touches the network: :data:`OFF`
answers every call with a no-op (FastAPI 0.168+ imports the OpenTelemetry API by itself).
The packages are the optional ``den3d[otel]`` extra; turning tracing on without them fails at
start-up with the command that installs them.

Every process has its own :class:`~opentelemetry.sdk.trace.TracerProvider` (none is installed
globally), so several apps in one process (tests) do not share or replace each other's, and
FastAPI's own native telemetry (0.168+), which follows the global provider, stays a no-op.
"""

from __future__ import annotations

import logging
import os
from contextlib import nullcontext
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fastapi import FastAPI
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import SpanExporter
    from sqlalchemy import Engine

    from service.settings import Settings

log = logging.getLogger(__name__)

#: The instrumentation scope of den3d's own spans (jobs and their stages).
SCOPE = "den3d"

_INSTALL = "pip install 'den3d[otel]'"


class _NoSpan:
    """What :meth:`Tracing.span` yields when tracing is off."""

    def set_attribute(self, key: str, value: object) -> None:
        pass


_NO_SPAN = _NoSpan()


class Tracing:
    """The tracing of one process: a provider and what it instrumented (or nothing, when off)."""

    def __init__(self, provider: TracerProvider | None = None) -> None:
        self.provider = provider
        self._tracer = provider.get_tracer(SCOPE) if provider is not None else None
        self._engine_tracers: list[Any] = []

    @property
    def enabled(self) -> bool:
        return self.provider is not None

    def instrument_app(self, app: FastAPI) -> None:
        """A server span per HTTP request of ``app``."""
        if self.provider is None:
            return
        from opentelemetry.instrumentation.fastapi import FastAPIInstrumentor

        FastAPIInstrumentor.instrument_app(app, tracer_provider=self.provider)

    def instrument_engine(self, engine: Engine) -> None:
        """A client span per SQL statement run on ``engine``."""
        if self.provider is None:
            return
        from opentelemetry.instrumentation.sqlalchemy import __version__
        from opentelemetry.instrumentation.sqlalchemy.engine import EngineTracer
        from opentelemetry.metrics import NoOpMeterProvider

        # The instrumentor is a process-wide singleton that instruments the first engine only
        # (and wraps create_engine globally); its EngineTracer instruments exactly this one.
        tracer = self.provider.get_tracer("opentelemetry.instrumentation.sqlalchemy", __version__)
        usage = (
            NoOpMeterProvider()
            .get_meter(SCOPE)
            .create_up_down_counter("db.client.connections.usage", unit="connections")
        )
        self._engine_tracers.append(EngineTracer(tracer, engine, usage))

    def span(self, name: str, **attributes: str | int | float | bool) -> Any:
        """A context manager yielding a span of den3d's own (a job, a stage); when off, a
        stand-in whose ``set_attribute`` does nothing, so callers never check."""
        if self._tracer is None:
            return nullcontext(_NO_SPAN)
        return self._tracer.start_as_current_span(name, attributes=attributes)

    def shutdown(self) -> None:
        """Flush what is batched and stop the exporter thread (bounded by the SDK's timeout)."""
        if self.provider is not None:
            self.provider.shutdown()


#: Tracing switched off: every method is a no-op and nothing of the SDK is imported.
OFF = Tracing()


def configure(settings: Settings, role: str, exporter: SpanExporter | None = None) -> Tracing:
    """The tracing ``settings`` ask for, for a process in ``role`` (``api`` or ``worker``).

    ``exporter`` replaces the configured one (tests pass an in-memory exporter).
    """
    if not settings.otel_enabled:
        return OFF
    try:
        from opentelemetry.sdk.resources import Resource
        from opentelemetry.sdk.trace import TracerProvider
        from opentelemetry.sdk.trace.export import BatchSpanProcessor
    except ImportError as exc:
        raise RuntimeError(
            f"DEN3D_OTEL_ENABLED=true needs the OpenTelemetry packages: {_INSTALL}"
        ) from exc
    attributes: dict[str, str] = {"den3d.role": role}
    if not os.environ.get("OTEL_SERVICE_NAME"):
        attributes["service.name"] = f"den3d-{role}"
    provider = TracerProvider(resource=Resource.create(attributes))
    provider.add_span_processor(BatchSpanProcessor(exporter or _exporter(settings)))
    global _active
    _active = True  # tag() may now import the API and find a span
    log.info("OpenTelemetry tracing on (%s exporter, role %s)", settings.otel_exporter, role)
    return Tracing(provider)


def _exporter(settings: Settings) -> SpanExporter:
    if settings.otel_exporter == "console":
        from opentelemetry.sdk.trace.export import ConsoleSpanExporter

        return ConsoleSpanExporter()
    try:
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
    except ImportError as exc:
        raise RuntimeError(f"DEN3D_OTEL_EXPORTER=otlp needs {_INSTALL}") from exc
    return OTLPSpanExporter()  # endpoint and headers from OTEL_EXPORTER_OTLP_* (SDK defaults)


#: Whether tracing was switched on in this process (so :func:`tag` has anything to do).
_active = False


def tag(key: str, value: str) -> None:
    """Set ``key`` on the current span (a request's server span in a route); a no-op unless
    tracing is on in this process."""
    if not _active:
        return
    from opentelemetry import trace

    trace.get_current_span().set_attribute(key, value)
