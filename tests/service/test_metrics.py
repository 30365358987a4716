"""/metrics: process series, learning numbers from a background cache, a real job histogram."""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable

from fastapi.testclient import TestClient

from service.api.state import app_state
from service.learning.learning_monitor import LearningMonitor
from storage import job_repository
from tests.service.conftest import run_worker, service_of, teach_synthetic


def _monitor(client: TestClient) -> LearningMonitor:
    monitor: LearningMonitor = app_state(client.app).live.learning_monitor  # type: ignore[arg-type]
    return monitor


def test_process_and_platform_series_are_exported(client: TestClient) -> None:
    text = client.get("/metrics").text
    for name in (
        "process_resident_memory_bytes",
        "process_cpu_seconds_total",
        "process_open_fds",
        "python_info",
    ):
        assert f"\n{name}" in text, name


def test_learning_job_seconds_is_a_histogram_fed_from_the_jobs_table(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    text = client.get("/metrics").text
    assert "# TYPE den3d_learning_job_seconds histogram" in text
    assert "den3d_learning_job_seconds_count 0.0" in text
    for category in (0, 1):
        teach_synthetic(client, category)
    assert run_worker(client) == 1  # refreshes the learning monitor too
    with service_of(client).sessions() as session:
        (job,) = job_repository.list_jobs(session, 10, "succeeded")
        seconds = (job.finished_at - job.started_at).total_seconds()
    text = client.get("/metrics").text
    assert "den3d_learning_job_seconds_count 1.0" in text
    total = float(re.search(r"den3d_learning_job_seconds_sum ([0-9.e+-]+)", text)[1])  # type: ignore[index]
    assert abs(total - seconds) < 1e-6 and seconds > 0
    # Each finished job is observed once, however often the cache is refreshed.
    _monitor(client).refresh()
    _monitor(client).refresh()
    assert "den3d_learning_job_seconds_count 1.0" in client.get("/metrics").text
    # A second process (another replica) starting later counts the same history.
    other = make_client()
    assert "den3d_learning_job_seconds_count 1.0" in other.get("/metrics").text
    assert 'den3d_learning_jobs{status="succeeded"} 1.0' in text


def test_a_scrape_never_touches_the_database(make_client: Callable[..., TestClient]) -> None:
    client = make_client(learning_refresh_s=300)  # only the start-up read
    teach_synthetic(client, 0)  # one queued job, which the cache has not seen yet
    engine = app_state(client.app).live.database.engine  # type: ignore[arg-type]
    statements: list[str] = []
    lock = threading.Lock()

    from sqlalchemy import event

    def seen(*args: object) -> None:
        # The registry's own poll of the active version runs on its thread, whatever scrapes.
        if threading.current_thread().name != "den3d-registry":
            with lock:
                statements.append(f"{threading.current_thread().name}: {args[2]}")

    event.listen(engine, "before_cursor_execute", seen)
    try:
        for _ in range(20):
            assert client.get("/metrics").status_code == 200
        assert statements == []
        assert 'den3d_learning_jobs{status="queued"} 0.0' in client.get("/metrics").text
        _monitor(client).refresh()  # what the background thread does every learning_refresh_s
        assert 'den3d_learning_jobs{status="queued"} 1.0' in client.get("/metrics").text
    finally:
        event.remove(engine, "before_cursor_execute", seen)


def test_the_background_refresh_runs_on_its_own(make_client: Callable[..., TestClient]) -> None:
    client = make_client(learning_refresh_s=0.2)
    teach_synthetic(client, 0)
    deadline = time.monotonic() + 20
    while 'den3d_learning_jobs{status="queued"} 1.0' not in client.get("/metrics").text:
        assert time.monotonic() < deadline, "the learning monitor never refreshed"
        time.sleep(0.1)
    age = re.search(
        r"den3d_learning_oldest_queued_job_age_seconds ([0-9.e+-]+)", client.get("/metrics").text
    )
    assert age is not None and float(age[1]) >= 0.0


def test_every_request_label_comes_from_a_closed_set(client: TestClient) -> None:
    """Unknown methods (h11 passes any token on, up to the header limit) share ``other``; a
    path no route matches is ``unmatched``: no request can add a series."""
    import random
    import string

    from service.observability.metrics import METHODS

    rng = random.Random(0)
    for _ in range(40):
        method = "".join(rng.choices(string.ascii_uppercase, k=2000))
        client.request(method, "/v1/recognize")
        client.request(method, f"/v1/nowhere/{rng.random()}")
    client.get(f"/v1/jobs/{'0' * 32}")
    time.sleep(1.1)  # the page is rendered afresh after this (routers/health.py)
    text = client.get("/metrics").text
    series = re.findall(r"^den3d_http_requests_total\{(.*)\} ", text, flags=re.M)
    labels = [dict(re.findall(r'(\w+)="([^"]*)"', s)) for s in series]
    methods = {lab["method"] for lab in labels}
    assert methods <= METHODS | {"other"} and "other" in methods, methods
    routes = {lab["route"] for lab in labels}
    assert "unmatched" in routes and "/v1/jobs/{job_id}" in routes, routes
    assert all(r == "unmatched" or (r.startswith("/") and len(r) < 100) for r in routes), routes
    assert len(text) < 200_000
