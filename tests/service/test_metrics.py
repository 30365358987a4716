"""Learning-job durations reach /metrics of an API process (the worker is another process)."""

from __future__ import annotations

import re
from collections.abc import Callable

from fastapi.testclient import TestClient

from service.metrics import job_duration_stats
from storage import job_repository
from tests.faults.processes import multipart, synthetic_triplet
from tests.service.conftest import TEACH, run_worker, service_of


def test_job_duration_stats() -> None:
    assert job_duration_stats([]) == {}
    stats = job_duration_stats([3.0, 1.0, 2.0, 10.0, 4.0])
    assert stats == {"last": 3.0, "p50": 3.0, "p90": 10.0, "max": 10.0}


def test_learning_job_seconds_come_from_the_jobs_table(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    assert "den3d_learning_job_seconds{" not in client.get("/metrics").text  # no job yet
    for category in (0, 1):
        r = client.post(
            "/v1/teach",
            data={"label": f"cat{category}"},
            files=multipart(synthetic_triplet(category)),
            headers=TEACH,
        )
        assert r.status_code == 202, r.text
    assert run_worker(client) == 1
    with service_of(client).sessions() as session:
        (job,) = job_repository.list_jobs(session, 10, "succeeded")
        seconds = (job.finished_at - job.started_at).total_seconds()
    text = client.get("/metrics").text
    found = dict(re.findall(r'den3d_learning_job_seconds\{stat="(\w+)"\} ([0-9.e+-]+)', text))
    assert set(found) == {"last", "p50", "p90", "max"}
    assert abs(float(found["last"]) - seconds) < 1e-6 and seconds > 0
