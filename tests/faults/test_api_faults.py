"""The API process under real signals: killed between storing and answering, SIGTERM mid-request."""

from __future__ import annotations

import os
import signal
import threading
import time

import httpx
import pytest

from models.backbone import Backbone
from service.faults import FAULTS_ENV
from tests.faults.conftest import Fleet, Seeder, db_state
from tests.faults.processes import multipart, synthetic_triplet
from tests.service.conftest import READ, TEACH, b64

pytestmark = [pytest.mark.faults, pytest.mark.timeout(240)]


def teach_body(category: int, variants: tuple[int, ...]) -> dict[str, object]:
    return {
        "label": f"cat{category}",
        "examples": [{"views": b64(synthetic_triplet(category, v))} for v in variants],
    }


def test_kill9_after_commit_before_answer_then_retry_stores_nothing_twice(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    key = {"Idempotency-Key": "robot-7/teach/0001"}
    body = teach_body(0, (0, 1))
    doomed = fleet.api("api-1", env={FAULTS_ENV: "teach.committed=kill"})
    with doomed.client() as client, pytest.raises(httpx.TransportError):
        client.post("/v1/teach", json=body, headers={**TEACH, **key})
    assert doomed.wait_exit(timeout=30) == -9  # SIGKILL, after the commit
    state = db_state(seeder.sessions(), backbone.identity)
    assert state.stored == {"cat0": 2} and len(state.jobs) == 1
    stored_job = state.jobs[0].id

    # The client retries (same key, same body) against the restarted API.
    api = fleet.api("api-2")
    with api.client() as client:
        r = client.post("/v1/teach", json=body, headers={**TEACH, **key})
        assert r.status_code == 202, r.text
        assert r.headers.get("Idempotent-Replayed") == "true"
        answer = r.json()
        assert (answer["job_id"], answer["category"], answer["examples_stored"]) == (
            stored_job,
            "cat0",
            2,
        )
        again = client.post("/v1/teach", json=body, headers={**TEACH, **key})
        assert again.json()["job_id"] == stored_job
        # Reusing the key for another request is refused, not silently replayed.
        other = client.post("/v1/teach", json=teach_body(0, (2,)), headers={**TEACH, **key})
        assert other.status_code == 409, other.text
    state = db_state(seeder.sessions(), backbone.identity)
    assert state.stored == {"cat0": 2} and [j.id for j in state.jobs] == [stored_job]


def test_sigterm_lets_in_flight_requests_finish_and_the_worker_finish_its_job(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    """Lab mode: one ``den3d serve`` that starts its own worker, stopped with SIGTERM."""
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    api = fleet.api(
        "serve",
        env={"DEN3D_START_WORKER": "true", FAULTS_ENV: "worker.learned=sleep:3"},
    )
    answers: list[httpx.Response | BaseException] = []

    def teach_and_wait() -> None:
        with api.client() as client:
            try:
                answers.append(
                    client.post(
                        "/v1/teach?wait=true",
                        data={"label": "cat2"},
                        files=multipart(synthetic_triplet(2, 0)),
                        headers=TEACH,
                    )
                )
            except BaseException as exc:
                answers.append(exc)

    recognized: list[int] = []

    def recognize_until_refused() -> None:
        with api.client() as client:
            for _ in range(200):
                try:
                    r = client.post(
                        "/v1/recognize", files=multipart(synthetic_triplet(0, 5)), headers=READ
                    )
                except httpx.TransportError:
                    return  # the listener is gone: expected after the shutdown began
                recognized.append(r.status_code)
                time.sleep(0.05)

    waiter = threading.Thread(target=teach_and_wait)
    waiter.start()
    api.wait_log("TEST FAULT worker.learned reached")  # the job is mid-way, the teach waits
    reader = threading.Thread(target=recognize_until_refused)
    reader.start()
    time.sleep(0.5)
    os.kill(api.pid, signal.SIGTERM)
    assert api.wait_exit(timeout=90) == 0
    waiter.join(timeout=30)
    reader.join(timeout=30)
    assert len(answers) == 1 and isinstance(answers[0], httpx.Response), answers
    r = answers[0]
    assert r.status_code == 200, r.text  # the in-flight request got its full answer
    assert r.json()["job"]["status"] == "succeeded"
    assert recognized and set(recognized) == {200}
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{api.url}/healthz", timeout=2)
    worker_pid = int(api.log().split("started learning worker pid ")[1].split()[0])
    with pytest.raises(ProcessLookupError):
        os.kill(worker_pid, 0)  # reaped by `den3d serve` before it exited: stopped with it
    state = db_state(seeder.sessions(), backbone.identity)
    assert state.active is not None and state.active > v1 and state.pending == 0
    assert all(j.status == "succeeded" for j in state.jobs)
