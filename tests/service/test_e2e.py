"""End to end: a real `den3d serve` (uvicorn + worker process) on 127.0.0.1 and a temp SQLite."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.conftest import coil20_triplet
from tests.support.server import ADMIN, READ, TEACH, Server

OBJECTS = {"duck": 1, "block": 2, "car": 3, "cat": 4, "cup": 5}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    srv = Server(tmp_path / "den3d.db", tmp_path / "server.log")
    srv.start()
    yield srv
    srv.stop()


def files(views: list[bytes]) -> dict[str, tuple[str, bytes, str]]:
    return {f"view_{i}": (f"v{i}.png", v, "image/png") for i, v in enumerate(views)}


def recognize_all(client: httpx.Client, coil20: Path, labels: list[str]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for label in labels:
        obj = OBJECTS[label]
        out[label] = []
        for start in (12, 15, 18, 21):  # held-out triplets: view indices never taught
            r = client.post(
                "/v1/recognize", files=files(coil20_triplet(coil20, obj, start)), headers=READ
            )
            assert r.status_code == 200, r.text
            out[label].append(r.json()["label"])
    return out


NEVER_TAUGHT = [11, 12, 13, 14, 15, 16]


def _known(client: httpx.Client, coil20: Path, obj: int) -> list[bool]:
    out = []
    for start in (13, 16, 19, 22):
        r = client.post(
            "/v1/recognize", files=files(coil20_triplet(coil20, obj, start)), headers=READ
        )
        assert r.status_code == 200, r.text
        out.append(bool(r.json()["known"]))
    return out


def test_teach_recognize_restart_rollback(server: Server, coil20: Path) -> None:
    with httpx.Client(base_url=server.url, timeout=120) as client:
        versions = []
        for label, obj in OBJECTS.items():
            for start in range(0, 12, 3):  # training triplets: view indices 0..11
                r = client.post(
                    "/v1/teach",
                    data={"label": label},
                    files=files(coil20_triplet(coil20, obj, start)),
                    headers={**TEACH, "Idempotency-Key": f"{label}-{start}"},
                )
                assert r.status_code == 202, r.text
            r = client.post(
                "/v1/teach?wait=true",
                data={"label": label},
                files=files(coil20_triplet(coil20, obj, 11)),
                headers=TEACH,
            )
            assert r.status_code == 200, r.text
            job = r.json()["job"]
            assert job["status"] == "succeeded", job
            versions.append(job["result_version"])
        assert versions[0] is None  # one category: no head yet, and the job said why
        # Teaches that arrive while a job runs go into the next job, so a category may take
        # more than one version; the versions still only grow.
        assert all(v is not None for v in versions[1:])
        assert versions[1:] == sorted(versions[1:]) and len(set(versions[1:])) == 4
        time.sleep(1.5)  # the API follows the active pointer within version_poll_s
        before = recognize_all(client, coil20, list(OBJECTS))
        correct = sum(p == label for label, preds in before.items() for p in preds)
        assert correct >= 18, before  # 20 held-out triplets
        # Novelty (issue 11): objects never taught come back known: false; the taught ones at
        # their untaught angles mostly do not.
        known = {label: _known(client, coil20, obj) for label, obj in OBJECTS.items()}
        never = [_known(client, coil20, obj) for obj in NEVER_TAUGHT]
        known_rate = sum(map(sum, known.values())) / sum(map(len, known.values()))
        flagged = 1 - sum(map(sum, never)) / sum(map(len, never))
        print(
            f"novelty: taught objects at untaught angles known {known_rate:.2f}, "
            f"never-taught objects flagged {flagged:.2f}"
        )
        assert flagged >= 0.8, never
        assert known_rate >= 0.5, known
        models = client.get("/v1/models", headers=READ).json()
        assert models["active_version"] == versions[-1]
        assert sorted(models["versions"][0]["categories"]) == sorted(OBJECTS)
        without_cup = max(v["version"] for v in models["versions"] if "cup" not in v["categories"])

    server.stop()
    server.start()
    with httpx.Client(base_url=server.url, timeout=120) as client:
        after = recognize_all(client, coil20, list(OBJECTS))
        assert after == before  # the same head, loaded from the database
        cats = client.get("/v1/categories", headers=READ).json()["categories"]
        assert {c["name"]: c["example_count"] for c in cats} == {k: 5 for k in OBJECTS}
        # Roll back to the last version without "cup": cup is no longer recognized.
        r = client.post(f"/v1/models/{without_cup}/activate", headers=ADMIN)
        assert r.status_code == 200, r.text
        rolled = recognize_all(client, coil20, ["cup"])
        assert "cup" not in rolled["cup"]
        r = client.post("/v1/recognize", files=files(coil20_triplet(coil20, 5, 12)), headers=READ)
        assert r.json()["model_version"] == without_cup


def test_the_supervised_worker_starts_a_queued_job_without_waiting_for_its_poll(
    tmp_path: Path, coil20: Path
) -> None:
    """den3d serve wakes its worker when a teach commits (service/learning/wake.py): with a 10 s
    poll,
    a job queued just after the worker went idle would otherwise wait nearly 10 s."""
    from datetime import datetime

    srv = Server(tmp_path / "den3d.db", tmp_path / "server.log", env={"DEN3D_WORKER_POLL_S": "10"})
    srv.start()
    try:
        with httpx.Client(base_url=srv.url, timeout=120) as client:
            queued = []
            for label in ("duck", "block"):
                r = client.post(
                    "/v1/teach?wait=true",
                    data={"label": label},
                    files=files(coil20_triplet(coil20, OBJECTS[label], 0)),
                    headers=TEACH,
                )
                assert r.status_code == 200, r.text
                job = r.json()["job"]
                assert job["status"] == "succeeded", job
                created, started = (
                    datetime.fromisoformat(job[k]) for k in ("created_at", "started_at")
                )
                queued.append((started - created).total_seconds())
            # The second teach came right after the first job ended, when the worker had just
            # begun its 10 s idle wait.
            assert queued[1] < 5.0, queued
    finally:
        srv.stop()


#: The earlier release's stacked store (tests/service/fixtures/make_stacked_store.py): label ->
#: synthetic shape, variants 0-3 taught.
STACKED_STORE = Path(__file__).parent / "fixtures" / "stacked_store.sqlite"
STACKED_SHAPES = {"ellipse": 0, "rectangle": 1, "triangle": 2}


def test_a_store_of_the_stacked_release_upgrades_while_it_answers(tmp_path: Path) -> None:
    """``den3d serve`` (default per-view fusion) on the earlier release's stacked database: it
    migrates it in place, answers with version 2 on its own pipeline at once, its worker
    re-embeds the originals and promotes a head learned on them, and every answer on the way
    is a 200 with the right label."""
    from tests.faults.processes import synthetic_triplet

    db = tmp_path / "den3d.db"
    shutil.copyfile(STACKED_STORE, db)
    srv = Server(db, tmp_path / "server.log")
    srv.start()
    answers: list[tuple[str, str, int]] = []  # (expected, answered, version)
    states: list[str | None] = []
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as client:
            started = time.monotonic()
            deadline, took = started + 240, float("nan")
            while time.monotonic() < deadline:
                ready = client.get("/readyz")
                assert ready.status_code == 200, ready.text
                upgrade = ready.json()["upgrade"]
                states.append(upgrade["state"] if upgrade else None)
                for label, shape in STACKED_SHAPES.items():
                    r = client.post(
                        "/v1/recognize", files=files(synthetic_triplet(shape, 5)), headers=READ
                    )
                    assert r.status_code == 200, r.text
                    answers.append((label, r.json()["label"], r.json()["model_version"]))
                if answers[-1][2] != 2 and states[-1] is None:
                    took = time.monotonic() - started
                    break
                time.sleep(0.2)
            models = client.get("/v1/models", headers=READ).json()
    finally:
        srv.stop()
    assert all(expected == answered for expected, answered, _ in answers), answers
    versions = [v for _, _, v in answers]
    assert versions[0] == 2 and versions[-1] == 3, versions  # before and after
    assert versions == sorted(versions)  # never back to the old one
    assert states[0] in ("re-embedding", "learning"), states
    new = models["versions"][0]
    assert models["active_version"] == 3 and new["decision"] == "promoted", new
    assert [v["version"] for v in models["versions"]] == [3, 2, 1]
    seen = {s: states.count(s) for s in dict.fromkeys(states)}
    print(
        f"upgrade: {versions.count(2)} answers by version 2, then version 3 after {took:.1f} s "
        f"(from ready); /readyz {seen}"
    )
