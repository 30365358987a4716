"""Upgrading a store made by an earlier release whose feature pipeline was ``stacked``.

``fixtures/stacked_store.sqlite`` was written by that release's own code (commit 14dc934,
schema revision 0003; ``fixtures/make_stacked_store.py`` says how): three synthetic shapes,
four triplets each with their originals kept, two versions. Today's default view fusion is
per-view colour, so opening it starts an upgrade (service/learning/upgrade.py): the active version
keeps
answering with its own pipeline, the worker re-embeds the originals and learns a head on them
through the promotion gate, and the old pipeline is released when it is promoted.
"""

from __future__ import annotations

import shutil
import sqlite3
import threading
from pathlib import Path
from typing import Any

import pytest
from alembic.script import ScriptDirectory
from fastapi.testclient import TestClient
from sqlalchemy import select

from models.backbone import Backbone, BackboneUnavailableError, build_backbone
from service import bootstrap
from service.api.app import create_app
from service.errors import NotReadyError
from service.learning.reembed import reembed_all
from service.learning.worker import LearningWorker
from service.runtime.pipelines import ServingPipelines, pipeline_settings
from service.runtime.registry import HeadRegistry
from service.settings import Settings
from storage.db import alembic_config
from storage.tables import Example, Job
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import (
    ADMIN,
    KEYS,
    READ,
    TEACH,
    make_worker,
    multipart,
    run_worker,
    service_of,
)

FIXTURE = Path(__file__).parent / "fixtures" / "stacked_store.sqlite"
#: label -> synthetic shape taught in the fixture (variants 0-3 are taught)
SHAPES = {"ellipse": 0, "rectangle": 1, "triangle": 2}
ASKED = (4, 5)  # variants never taught
STACKED = "order=v0,v1,v2"  # the stacked fusion's token in a feature identity


@pytest.fixture
def old_store(tmp_path: Path) -> Path:
    """A copy of the earlier release's database (the test upgrades it in place)."""
    path = tmp_path / "den3d.db"
    shutil.copyfile(FIXTURE, path)
    return path


def _rows(path: Path, query: str) -> list[tuple[Any, ...]]:
    with sqlite3.connect(path) as db:
        return db.execute(query).fetchall()


def _settings(path: Path, **overrides: Any) -> Settings:
    values: dict[str, Any] = {"database_url": f"sqlite:///{path}", "api_keys": KEYS}
    values.update(overrides)
    return Settings(**values)


def _answers(client: TestClient) -> list[tuple[str, str, int]]:
    """(expected, answered, version) for every shape at its untaught variants."""
    out = []
    for label, shape in SHAPES.items():
        for variant in ASKED:
            r = client.post(
                "/v1/recognize", files=multipart(synthetic_triplet(shape, variant)), headers=READ
            )
            assert r.status_code == 200, r.text
            out.append((label, r.json()["label"], r.json()["model_version"]))
    return out


def _all_right(answers: list[tuple[str, str, int]]) -> bool:
    return all(expected == answered for expected, answered, _ in answers)


def _readyz(client: TestClient) -> dict[str, Any]:
    service_of(client)._upgrade = None  # the status is cached for learning_refresh_s
    r = client.get("/readyz")
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def test_the_fixture_is_a_stacked_store_of_an_earlier_release() -> None:
    assert FIXTURE.stat().st_size < 1_000_000
    assert _rows(FIXTURE, "SELECT version_num FROM alembic_version") == [("0003",)]
    identities = _rows(FIXTURE, "SELECT DISTINCT feature_identity FROM examples")
    assert len(identities) == 1 and STACKED in identities[0][0]
    assert _rows(FIXTURE, "SELECT COUNT(*) FROM examples WHERE views IS NULL") == [(0,)]
    versions = _rows(FIXTURE, "SELECT version, backbone_identity FROM model_versions")
    assert [v for v, _ in versions] == [1, 2] and all(STACKED in i for _, i in versions)


def test_its_pipeline_is_one_todays_code_builds(old_store: Path) -> None:
    settings = _settings(old_store)
    (identity,) = _rows(old_store, "SELECT backbone_identity FROM model_versions WHERE version=2")
    variant = pipeline_settings(settings, identity[0])
    assert variant is not None and variant.view_fusion == "stacked"
    assert variant.backbone_runtime == settings.backbone_runtime  # a float runtime: kept
    assert pipeline_settings(settings, identity[0].replace("sha256=", "sha256=0")) is None


def test_the_migrations_upgrade_it_in_place_keeping_every_version_and_example(
    old_store: Path,
) -> None:
    versions = "SELECT version, head_sha256, backbone_identity, categories FROM model_versions"
    examples = "SELECT id, category_id, features, feature_identity, views FROM examples"
    recognitions = "SELECT id, label, model_version FROM recognitions"
    before = [_rows(old_store, q) for q in (versions, examples, recognitions)]
    database = bootstrap.open_database(_settings(old_store))
    database.dispose()
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert _rows(old_store, "SELECT version_num FROM alembic_version") == [(head,)]
    assert [_rows(old_store, q) for q in (versions, examples, recognitions)] == before
    # What the later revisions added reads as "nothing yet" for the old rows.
    assert _rows(old_store, "SELECT COUNT(*) FROM examples WHERE deleted_at IS NULL") == [(12,)]
    assert _rows(old_store, "SELECT DISTINCT split FROM examples") == [("train",)]


def test_an_upgrade_answers_right_before_during_and_after(
    old_store: Path, backbone: Backbone
) -> None:
    assert backbone.fusion.name != "stacked"  # today's default pipeline
    with TestClient(create_app(_settings(old_store), backbone=backbone)) as client:
        svc = service_of(client)
        # Before: the earlier release's version 2 answers with the pipeline it was learned with.
        loaded = svc.registry.current
        assert loaded is not None and loaded.version == 2
        assert loaded.pipeline is not None and STACKED in loaded.pipeline.identity
        before = _answers(client)
        assert _all_right(before) and {v for _, _, v in before} == {2}, before
        ready = _readyz(client)
        assert ready["active_version"] == 2 and ready["upgrade"]["state"] == "re-embedding"
        assert (ready["upgrade"]["examples"], ready["upgrade"]["reembedded"]) == (12, 0)
        assert "version 2 keeps serving" in ready["upgrade"]["detail"]

        # During: a fifth triplet of each shape is taught (held out: every 5th example) with
        # today's pipeline, and a recognition answered by version 2 is corrected.
        for label, shape in SHAPES.items():
            r = client.post(
                "/v1/teach",
                data={"label": label},
                files=multipart(synthetic_triplet(shape, 6)),
                headers=TEACH,
            )
            assert r.status_code == 202, r.text
        r = client.post("/v1/recognize", files=multipart(synthetic_triplet(0, 7)), headers=READ)
        assert r.json()["model_version"] == 2
        r = client.post(
            "/v1/correct",
            json={"label": "ellipse", "recognition_id": r.json()["recognition_id"]},
            headers=TEACH,
        )
        assert r.status_code == 202, r.text
        ready = _readyz(client)["upgrade"]
        assert (ready["state"], ready["examples"], ready["reembedded"]) == ("re-embedding", 16, 4)

        # The worker re-embeds and learns while recognitions keep coming.
        worker = make_worker(client)
        jobs: list[bool] = []
        thread = threading.Thread(target=lambda: jobs.extend(iter(worker.run_once, False)))
        thread.start()
        during: list[tuple[str, str, int]] = []
        while thread.is_alive():
            during.extend(_answers(client))
        thread.join()
        assert jobs, "the worker found no upgrade job"
        assert during and _all_right(during), during

        # After: the head learned on the re-embedded examples passed the gate and serves.
        with svc.sessions() as session:
            identities = set(session.scalars(select(Example.feature_identity)))
        assert identities == {svc.feature_identity}
        detail = client.get("/v1/models/3", headers=READ).json()
        assert detail["decision"] == "promoted", detail["decision_reason"]
        assert "upgrade from version 2" in detail["decision_reason"]
        evaluation = detail["evaluation"]
        assert evaluation["held_out_rows"] == 3 and evaluation["active"]["version"] == 2
        assert evaluation["active"]["accuracy"] == 1.0  # the old head, on its own pipeline
        assert evaluation["candidate"]["accuracy"] == 1.0
        assert detail["report"]["upgrade"]["from_version"] == 2
        svc.registry.refresh()
        loaded = svc.registry.current
        assert loaded is not None and loaded.version == 3 and loaded.pipeline is None
        assert svc.pipelines is not None
        assert not svc.pipelines._others  # the old pipeline is released
        after = _answers(client)
        assert _all_right(after) and {v for _, _, v in after} == {3}, after
        assert _readyz(client)["upgrade"] is None
        # Every version is kept; the earlier release's are history (another pipeline).
        models = client.get("/v1/models", headers=READ).json()
        assert [v["version"] for v in models["versions"]] == [3, 2, 1]
        assert make_worker(client).run_once() is False  # no second upgrade is queued


def test_without_kept_originals_the_upgrade_waits_for_den3d_reembed(
    old_store: Path, backbone: Backbone
) -> None:
    """Some examples kept no original views: nothing is re-embedded automatically, version 2
    keeps serving, and /readyz says why and names ``den3d reembed``; after it, the upgrade
    finishes without them."""
    with sqlite3.connect(old_store) as db:
        # The first triplet of each shape lost its originals (as an import would store it).
        db.execute(
            "UPDATE examples SET views = NULL, views_media_type = NULL WHERE id IN "
            "(SELECT MIN(id) FROM examples GROUP BY category_id)"
        )
    with TestClient(create_app(_settings(old_store), backbone=backbone)) as client:
        svc = service_of(client)
        upgrade = _readyz(client)["upgrade"]
        assert upgrade["state"] == "blocked", upgrade
        assert "den3d reembed" in upgrade["detail"]
        assert "3 stored examples kept no original views" in upgrade["detail"]
        assert "DEN3D_VIEW_FUSION=stacked" in upgrade["detail"]
        worker = make_worker(client)
        assert worker.run_once() is True
        with svc.sessions() as session:
            job = session.scalars(select(Job).order_by(Job.created_at.desc())).first()
            assert job is not None and job.status == "failed"
            assert "den3d reembed" in (job.error or "")
            identities = set(session.scalars(select(Example.feature_identity)))
        assert len(identities) == 1 and STACKED in identities.pop()  # nothing re-embedded
        assert _all_right(_answers(client))  # version 2 keeps serving

        assert reembed_all(svc.settings, svc.sessions) == 9
        while worker.run_once():
            pass
        svc.registry.refresh()
        loaded = svc.registry.current
        assert loaded is not None and loaded.version == 3 and loaded.pipeline is None
        assert _all_right(_answers(client))


def test_a_head_that_would_drop_a_category_is_held(old_store: Path, backbone: Backbone) -> None:
    """Every triangle lost its originals: after ``den3d reembed`` the head learned on the rest
    lacks 'triangle', so the gate holds it; version 2 keeps answering triangles, /readyz says
    the upgrade is held and how to finish it, and activating the held version finishes it."""
    with sqlite3.connect(old_store) as db:
        db.execute(
            "UPDATE examples SET views = NULL, views_media_type = NULL WHERE category_id = "
            "(SELECT id FROM categories WHERE name = 'triangle')"
        )
    with TestClient(create_app(_settings(old_store), backbone=backbone)) as client:
        svc = service_of(client)
        assert _readyz(client)["upgrade"]["state"] == "blocked"
        assert reembed_all(svc.settings, svc.sessions) == 8
        run_worker(client)
        detail = client.get("/v1/models/3", headers=READ).json()
        assert detail["decision"] == "held" and "lacks 'triangle'" in detail["decision_reason"]
        upgrade = _readyz(client)["upgrade"]
        assert upgrade["state"] == "held" and "activate version 3" in upgrade["detail"]
        assert _all_right(_answers(client))  # version 2, triangles included
        r = client.post("/v1/models/3/activate", headers=ADMIN)
        assert r.status_code == 200, r.text
        loaded = svc.registry.current
        assert loaded is not None and loaded.version == 3 and loaded.pipeline is None
        assert loaded.head.categories == ["ellipse", "rectangle"]


@pytest.fixture(scope="module")
def stacked_backbone() -> Backbone:
    return build_backbone(image_size=128, num_threads=2, fusion="stacked")


def test_the_worker_upgrades_a_stacked_store_on_its_own(
    database_url: str, backbone: Backbone, stacked_backbone: Backbone
) -> None:
    """On SQLite and PostgreSQL: a store taught under the stacked fusion with held-out rows is
    upgraded by the worker without a command, gated on those rows under both pipelines."""
    old = Settings(database_url=database_url, api_keys=KEYS, view_fusion="stacked")
    with TestClient(create_app(old, backbone=stacked_backbone)) as stacked:
        for label, shape in SHAPES.items():
            for variant in range(5):  # the 5th of each is held out (holdout_every=5)
                r = stacked.post(
                    "/v1/teach",
                    data={"label": label},
                    files=multipart(synthetic_triplet(shape, variant)),
                    headers=TEACH,
                )
                assert r.status_code == 202, r.text
        run_worker(stacked)
        assert _all_right(_answers(stacked))
    new = Settings(database_url=database_url, api_keys=KEYS)
    with TestClient(create_app(new, backbone=backbone)) as client:
        svc = service_of(client)
        loaded = svc.registry.current
        assert loaded is not None and loaded.version == 1 and loaded.pipeline is not None
        assert _all_right(_answers(client))
        assert run_worker(client) == 1  # the worker queued the upgrade itself
        detail = client.get("/v1/models/2", headers=READ).json()
        assert detail["decision"] == "promoted", detail["decision_reason"]
        evaluation = detail["evaluation"]
        assert evaluation["held_out_rows"] == 3 and evaluation["active"]["version"] == 1
        assert evaluation["active"]["accuracy"] == evaluation["candidate"]["accuracy"] == 1.0
        loaded = svc.registry.current
        assert loaded is not None and loaded.version == 2 and loaded.pipeline is None
        after = _answers(client)
        assert _all_right(after) and {v for _, _, v in after} == {2}


def test_an_active_version_whose_pipeline_cannot_be_built_names_den3d_reembed(
    old_store: Path, backbone: Backbone
) -> None:
    """Where this process cannot build the active version's pipeline (say its runtime is not
    installed), recognize is not ready and says why and what recovers it; the worker's upgrade
    still runs, and its head serves."""
    settings = _settings(old_store)
    database = bootstrap.open_database(settings)

    def unavailable(_: Settings) -> Backbone:
        raise BackboneUnavailableError("its runtime is not installed here")

    pipelines = ServingPipelines(settings, backbone, build=unavailable)
    registry = HeadRegistry(
        database.sessions,
        feature_identity=backbone.identity,
        feature_dim=backbone.feature_dim,
        poll_s=settings.version_poll_s,
        pipelines=pipelines,
    )
    service = bootstrap.build_service(
        settings, backbone, database.sessions, registry, pipelines=pipelines
    )
    try:
        assert registry.refresh() is False and registry.current is None
        message = service.not_ready_message()
        assert "version 2 rejected" in message and "den3d reembed" in message
        with pytest.raises(NotReadyError, match="den3d reembed"):
            service.recognize(service.triplet_from_images(synthetic_triplet(0, 4)))
        worker = LearningWorker(
            settings,
            database.sessions,
            feature_identity=backbone.identity,
            feature_dim=backbone.feature_dim,
        )
        while worker.run_once():
            pass
        assert registry.refresh() is True
        loaded = registry.current
        assert loaded is not None and loaded.version == 3 and loaded.pipeline is None
        answer = service.recognize(service.triplet_from_images(synthetic_triplet(1, 4)))
        assert (answer.label, answer.model_version) == ("rectangle", 3)
    finally:
        service.close()
        database.dispose()


def test_a_failed_upgrade_job_is_shown_and_version_2_keeps_serving(
    old_store: Path, backbone: Backbone, monkeypatch: pytest.MonkeyPatch
) -> None:
    with TestClient(create_app(_settings(old_store), backbone=backbone)) as client:
        worker = make_worker(client)

        def unavailable(_: Settings) -> Backbone:
            raise BackboneUnavailableError("weights file not found: /gone.pth")

        monkeypatch.setattr(bootstrap, "build_backbone", unavailable)  # the worker's only
        assert worker.run_once() is True
        upgrade = _readyz(client)["upgrade"]
        assert upgrade["state"] == "re-embedding", upgrade
        assert "the last upgrade job failed" in upgrade["detail"]
        assert "BackboneUnavailableError: weights file not found" in upgrade["detail"]
        assert _all_right(_answers(client))
