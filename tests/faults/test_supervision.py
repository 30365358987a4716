"""``den3d serve`` supervises its worker: ``kill -9`` it mid-job and nobody has to do anything.

Real processes and a real SIGKILL, on SQLite and PostgreSQL: the job the dead worker held is
re-claimed by the restarted worker after its lease and succeeds once, the next teach is learned,
recognize answers throughout, and ``/readyz`` and ``/metrics`` show the worker count going to
0 and back to 1.
"""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import httpx
import pytest

from models.backbone import Backbone
from service.faults import FAULTS_ENV
from storage import worker_repository
from tests.faults.conftest import Fleet, Seeder, db_state
from tests.faults.processes import ApiProcess, multipart, synthetic_triplet, wait_until
from tests.service.conftest import READ, TEACH

pytestmark = [pytest.mark.faults, pytest.mark.timeout(300)]

#: Lab mode with fast liveness: beats every 0.5 s, dead after 2 s, the API re-reads every 0.2 s.
#: The restart backoff (3 s) is longer than the stale window, so "0 workers alive" is seen.
LAB_ENV = {
    "DEN3D_START_WORKER": "true",
    "DEN3D_WORKER_HEARTBEAT_S": "0.5",
    "DEN3D_WORKER_STALE_S": "2",
    "DEN3D_LEARNING_REFRESH_S": "0.2",
    "DEN3D_WORKER_RESTART_BACKOFF_S": "3",
    FAULTS_ENV: "worker.learned=sleep:4",  # every job stalls a little: time to kill mid-job
}


def _alive_in_metrics(text: str) -> float | None:
    found = re.search(r"^den3d_learning_workers_alive ([0-9.e+-]+)$", text, re.M)
    return float(found[1]) if found else None


@contextmanager
def _recognizing_throughout(api: ApiProcess) -> Iterator[list[int]]:
    """Recognize in a thread while the block runs; the list gets each status (-1: no answer)."""
    recognized: list[int] = []
    stop = threading.Event()

    def recognize_throughout() -> None:
        with api.client() as reader:
            while not stop.is_set():
                try:
                    r = reader.post(
                        "/v1/recognize", files=multipart(synthetic_triplet(0, 5)), headers=READ
                    )
                    recognized.append(r.status_code)
                except httpx.HTTPError:
                    recognized.append(-1)
                time.sleep(0.05)

    traffic = threading.Thread(target=recognize_throughout)
    traffic.start()
    try:
        yield recognized
    finally:
        stop.set()
        traffic.join(timeout=30)


def _kill_the_worker_mid_job(api: ApiProcess, client: httpx.Client) -> tuple[str, int]:
    """Teach one example and SIGKILL the learning worker inside its job: (job id, worker pid)."""
    r = client.post(
        "/v1/teach",
        data={"label": "cat2"},
        files=multipart(synthetic_triplet(2)),
        headers=TEACH,
    )
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    at = api.wait_log("TEST FAULT worker.learned reached")
    pid = int(re.search(r"\(pid (\d+)\)", api.log()[at:])[1])  # type: ignore[index]

    # /readyz reads a cache refreshed every 0.2 s; on a fast CPU the job reaches the fault
    # point before the cache has seen it running, so wait (inside the 4 s stall).
    def busy() -> bool:
        ready = client.get("/readyz").json()["learning"]
        return bool(ready["workers_busy"] == 1 and ready["supervisor"] == "running")

    wait_until(busy, 3, "readyz to show the supervised worker busy")
    os.kill(pid, signal.SIGKILL)  # the learning worker dies mid-job; no operator acts
    return job_id, pid


def _workers_alive_go_to_0_and_back_to_1(
    api: ApiProcess,
    client: httpx.Client,
    sample: Callable[[], tuple[int | None, float | None]],
    pid: int,
) -> None:
    # Workers alive goes to 0 (the dead worker's heartbeat goes stale) and back to 1.
    wait_until(lambda: sample() == (0, 0.0), 30, "readyz/metrics to show 0 workers alive")
    ready = client.get("/readyz")
    assert ready.status_code == 200  # learning degraded; recognize still ready
    learning = ready.json()["learning"]
    assert learning["status"] == "degraded", learning
    assert "no learning worker alive" in learning["detail"]
    assert learning["supervisor"] in ("restarting", "running")
    wait_until(lambda: sample() == (1, 1.0), 120, "the restarted worker's heartbeat")
    api.wait_log(f"learning worker pid {pid} killed by signal 9; restarting it in 3.0 s")
    api.wait_log("restarted learning worker: pid")


def _the_held_job_succeeds_once_then_the_next_teach_is_learned(
    client: httpx.Client, job_id: str, v1: int
) -> None:
    # The job the dead worker held is re-claimed after its lease and succeeds, once.
    def finished() -> dict[str, object] | None:
        job = client.get(f"/v1/jobs/{job_id}", headers=READ).json()
        return job if job["status"] in ("succeeded", "failed") else None

    job = wait_until(finished, 120, f"job {job_id} to finish", every=0.3)
    assert job["status"] == "succeeded", job
    assert job["outcome"] == "learned" and job["attempts"] == 2
    v2 = job["result_version"]
    assert isinstance(v2, int) and v2 > v1

    # The next teach is learned by the restarted worker.
    r = client.post(
        "/v1/teach?wait=true",
        data={"label": "cat3"},
        files=multipart(synthetic_triplet(3)),
        headers=TEACH,
    )
    assert r.status_code == 200, r.text
    nxt = r.json()["job"]
    assert nxt["status"] == "succeeded" and nxt["outcome"] == "learned", nxt
    assert nxt["result_version"] > v2
    wait_until(
        lambda: client.get("/readyz").json()["active_version"] == nxt["result_version"],
        10,
        "the API to serve the new version",
    )


def test_kill9_of_the_supervised_worker_mid_job_recovers_without_an_operator(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    api = fleet.api("serve", env=LAB_ENV)
    client = api.client()
    seen: list[tuple[float, int | None, int | None]] = []  # (t, readyz alive, metrics alive)

    def sample() -> tuple[int | None, float | None]:
        ready = client.get("/readyz").json()["learning"]
        alive = _alive_in_metrics(client.get("/metrics").text)
        seen.append((time.monotonic(), ready["workers_alive"], alive))  # type: ignore[arg-type]
        return ready["workers_alive"], alive

    wait_until(lambda: sample() == (1, 1.0), 120, "the supervised worker's first heartbeat")

    with _recognizing_throughout(api) as recognized:
        job_id, pid = _kill_the_worker_mid_job(api, client)
        _workers_alive_go_to_0_and_back_to_1(api, client, sample, pid)
        _the_held_job_succeeds_once_then_the_next_teach_is_learned(client, job_id, v1)

    assert recognized and set(recognized) == {200}, sorted(set(recognized))
    final = client.get("/readyz").json()
    learning = final["learning"]
    assert (learning["status"], learning["supervisor"], learning["worker_restarts"]) == (
        "ok",
        "running",
        1,
    )
    metrics = client.get("/metrics").text
    assert "den3d_worker_supervisor_restarts_total 1.0" in metrics
    assert "den3d_worker_supervisor_given_up 0.0" in metrics
    client.close()

    state = db_state(seeder.sessions(), backbone.identity)
    assert state.pending == 0 and state.learned == state.stored  # every example learned once
    assert [v.job_id for v in state.versions].count(job_id) == 1
    assert all(j.status == "succeeded" for j in state.jobs)
    # A clean stop removes the worker's heartbeat; only the killed worker's stale row is left.
    assert api.terminate(timeout=90) == 0
    with seeder.sessions()() as s:
        assert [w.pid for w in worker_repository.list_workers(s)] == [pid]
