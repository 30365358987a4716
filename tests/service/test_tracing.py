"""Optional OpenTelemetry tracing (service/observability/tracing.py): off by default and then
inert; on, a
span per request (continuing the client's trace), per SQL statement and per worker job."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from opentelemetry.sdk.trace import ReadableSpan, TracerProvider
from opentelemetry.sdk.trace.export import SimpleSpanProcessor
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
from sqlalchemy import make_url, text

from service.api.state import app_state
from service.observability import tracing
from service.settings import Settings
from storage.db import make_engine
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import (
    READ,
    TEACH,
    multipart,
    run_worker,
    service_of,
    teach_synthetic,
)
from tests.support.db import pg_admin_url, pg_required, pg_unavailable_reason
from tests.support.server import Server

TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"


@pytest.fixture
def exported(monkeypatch: pytest.MonkeyPatch) -> Iterator[InMemorySpanExporter]:
    memory = InMemorySpanExporter()
    monkeypatch.setattr(tracing, "_exporter", lambda settings: memory)
    yield memory


def spans_of(client: TestClient, memory: InMemorySpanExporter) -> list[ReadableSpan]:
    provider = app_state(client.app).tracing.provider  # type: ignore[arg-type]
    assert provider is not None
    provider.force_flush()
    return list(memory.get_finished_spans())


def test_off_by_default_and_neither_sdk_nor_exporter_is_loaded() -> None:
    assert tracing.configure(Settings(database_url="sqlite://"), "api") is tracing.OFF
    # (FastAPI >= 0.168 imports the OpenTelemetry *API* for its native telemetry, which follows
    # the global provider: den3d never sets one, so that stays a no-op too.)
    probe = (
        "import sys\n"
        "from opentelemetry import trace\n"
        "from service.api.app import create_app\n"
        "from service.settings import Settings\n"
        "import service.learning.worker\n"
        "create_app(Settings(database_url='sqlite://'))\n"
        "heavy = ('opentelemetry.sdk', 'opentelemetry.exporter', 'opentelemetry.instrumentation')\n"
        "print(sorted(m for m in sys.modules if m.startswith(heavy)))\n"
        "print(type(trace.get_tracer_provider()).__name__)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120
    )
    loaded, provider = out.stdout.strip().splitlines()
    assert loaded == "[]" and provider == "ProxyTracerProvider"
    with tracing.OFF.span("den3d.job") as span:  # the no-op answers like a span would
        span.set_attribute("den3d.outcome", "ok")  # and records nothing
    assert tracing.OFF.provider is None and not tracing.OFF.enabled


def test_a_request_is_one_server_span_continuing_the_callers_trace_with_its_sql(
    make_client: Callable[..., TestClient], exported: InMemorySpanExporter
) -> None:
    client = make_client(otel_enabled=True)
    parent = f"00-{TRACE_ID}-00f067aa0ba902b7-01"
    r = client.get(
        "/v1/models", headers={**READ, "traceparent": parent, "X-Request-ID": "robot-7.42"}
    )
    assert r.status_code == 200
    spans = spans_of(client, exported)
    server = [s for s in spans if s.kind.name == "SERVER"]
    assert len(server) == 1
    span = server[0]
    assert span.context is not None and f"{span.context.trace_id:032x}" == TRACE_ID
    assert span.attributes is not None
    assert span.attributes["den3d.request_id"] == "robot-7.42"
    assert span.attributes.get("http.route") == "/v1/models"
    # Its SQL (in the thread pool) is inside its trace; start-up's and pollers' are their own.
    sql = [
        s
        for s in spans
        if s.kind.name == "CLIENT"
        and s.context is not None
        and s.context.trace_id == int(TRACE_ID, 16)
    ]
    assert any(s.name.startswith("SELECT") for s in sql), [s.name for s in spans]
    # A teach request's span names the job it queued (the worker's job span carries it too).
    r = client.post(
        "/v1/teach", data={"label": "mug"}, files=multipart(synthetic_triplet(0)), headers=TEACH
    )
    assert r.status_code == 202
    spans = spans_of(client, exported)
    teach = [s for s in spans if s.kind.name == "SERVER" and s.name.startswith("POST /v1/teach")]
    assert len(teach) == 1 and teach[0].attributes is not None
    assert teach[0].attributes["den3d.job_id"] == r.json()["job_id"]
    # No key, and no bound value, in any attribute.
    text = repr([dict(s.attributes or {}) for s in spans])
    assert "read-key" not in text and "teach-key" not in text and "Bearer" not in text
    assert "mug" not in text  # bodies are not recorded


def test_a_worker_job_is_a_span_with_its_stages_and_outcome(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    teach_synthetic(client, 0)
    teach_synthetic(client, 1)  # a first model needs two categories
    memory = InMemorySpanExporter()
    provider = TracerProvider()
    provider.add_span_processor(SimpleSpanProcessor(memory))
    traced = tracing.Tracing(provider)
    svc = service_of(client)
    traced.instrument_engine(svc.sessions.kw["bind"])
    assert run_worker(client, refresh=False, tracing=traced) == 1
    spans = memory.get_finished_spans()
    jobs = [s for s in spans if s.name == "den3d.job"]
    assert len(jobs) == 1 and jobs[0].attributes is not None
    job = jobs[0]
    assert job.attributes["den3d.job_kind"] == "learn"
    assert str(job.attributes["den3d.outcome"]).startswith("version 1")
    assert len(str(job.attributes["den3d.job_id"])) == 36
    assert job.context is not None
    stages = {
        s.name for s in spans if s.parent is not None and s.parent.span_id == job.context.span_id
    }
    assert {
        "den3d.job.learn",
        "den3d.job.novelty",
        "den3d.job.evaluate",
        "den3d.job.persist",
    } <= stages
    in_job = [
        s for s in spans if s.context is not None and s.context.trace_id == job.context.trace_id
    ]
    assert any(s.kind.name == "CLIENT" for s in in_job)  # its SQL is inside the job's trace
    traced.shutdown()


def test_turning_it_on_without_the_packages_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "opentelemetry.sdk.trace", None)
    with pytest.raises(RuntimeError, match=r"den3d\[otel\]"):
        tracing.configure(Settings(database_url="sqlite://", otel_enabled=True), "api")


def test_a_real_server_and_its_worker_print_their_spans_with_the_console_exporter(
    tmp_path: Path,
) -> None:
    # den3d serve with its worker child, tracing to standard output: no collector, no network.
    env = {"DEN3D_OTEL_ENABLED": "true", "DEN3D_OTEL_EXPORTER": "console"}
    srv = Server(tmp_path / "den3d.db", tmp_path / "server.log", env=env)
    srv.start()
    try:
        teach = {"Authorization": "Bearer e2e-teach-key-00001"}
        for category in (0, 1):
            r = httpx.post(
                f"{srv.url}/v1/teach?wait=true",
                data={"label": f"cat{category}"},
                files=multipart(synthetic_triplet(category)),
                headers={**teach, "X-Request-ID": f"traced-{category}"},
                timeout=120,
            )
            assert r.status_code in (200, 202), r.text
        job_id = r.json()["job_id"]
        assert r.json()["job"]["status"] == "succeeded"
    finally:
        srv.stop()  # a clean stop flushes what is batched
    log = srv.log.read_text()
    assert '"den3d.request_id": "traced-1"' in log
    assert f'"den3d.job_id": "{job_id}"' in log  # the request's span and the worker's job span
    assert '"name": "den3d.job"' in log and '"service.name": "den3d-worker"' in log
    assert "e2e-teach-key-00001" not in log


def test_sql_spans_never_carry_the_database_password() -> None:
    admin = make_url(pg_admin_url())
    reason = pg_unavailable_reason(pg_admin_url())
    if reason is not None:
        if pg_required():  # DEN3D_TEST_REQUIRE_PG=1 (CI): a missing PostgreSQL fails
            pytest.fail(reason, pytrace=False)
        pytest.skip(reason)
    secret = "s3cret-db-pass-7781"  # trust auth accepts it, and it must not be shown
    engine = make_engine(admin.set(password=secret))
    memory = InMemorySpanExporter()
    provider = TracerProvider()
    provider.add_span_processor(SimpleSpanProcessor(memory))
    traced = tracing.Tracing(provider)
    try:
        traced.instrument_engine(engine)
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    finally:
        engine.dispose()
        traced.shutdown()
    spans = memory.get_finished_spans()
    assert any(s.kind.name == "CLIENT" for s in spans)
    shown = repr([(s.name, dict(s.attributes or {})) for s in spans])
    assert secret not in shown
