"""The database-only catalog and the runtime's activation called directly, without HTTP, on
SQLite and PostgreSQL: what the routes, ``den3d models`` / ``den3d jobs`` and the worker share."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from models.backbone import Backbone
from service import bootstrap
from service.errors import Conflict, NotFound, Unavailable
from service.runtime.catalog import Catalog
from service.runtime.core import Den3dService
from service.runtime.records import JobRecord, VersionDetail, VersionRecord
from service.runtime.registry import HeadRegistry
from service.settings import Settings
from storage.db import make_engine, make_session_factory
from tests.faults.processes import synthetic_triplet
from tests.support.teaching import learn


@pytest.fixture
def core(database_url: str, backbone: Backbone) -> Iterator[Den3dService]:
    """A runtime built as the app builds it (bootstrap, catalog, registry), no app around it."""
    settings = Settings(database_url=database_url, api_keys="")
    database = bootstrap.open_database(settings)
    registry = HeadRegistry(
        database.sessions,
        feature_identity=backbone.identity,
        feature_dim=backbone.feature_dim,
        poll_s=settings.version_poll_s,
    )
    catalog = Catalog(database.sessions, database.engine)
    service = bootstrap.build_service(
        settings, backbone, database.sessions, registry, catalog=catalog
    )
    yield service
    service.close()
    database.dispose()


def teach_and_learn(core: Den3dService, label: str, category: int) -> str:
    job_id = core.teach_views(label, [synthetic_triplet(category, v) for v in range(2)]).job_id
    learn(core)
    return job_id


def test_an_empty_catalog(database_url: str) -> None:
    database = bootstrap.open_database(Settings(database_url=database_url, api_keys=""))
    try:
        catalog = Catalog(database.sessions, database.engine)
        catalog.check_connection()
        assert catalog.jobs() == [] and catalog.categories() == []
        listed = catalog.models()
        assert (listed.active_version, listed.versions) == (None, [])
        assert "no categories learned yet" in catalog.not_ready_message()
        with pytest.raises(NotFound, match="model version 1 not found"):
            catalog.model(1)
        with pytest.raises(NotFound, match="job nope not found"):
            catalog.job("nope")
        with pytest.raises(NotFound, match="recognition nope not found"):
            catalog.recognition_png("nope")
        with pytest.raises(NotFound, match="unknown or expired"):
            catalog.kept_recognition("nope")
    finally:
        database.dispose()


def test_versions_jobs_and_categories(core: Den3dService) -> None:
    catalog = core.catalog
    first = teach_and_learn(core, "ellipse", 0)  # one category: stored, nothing learned
    assert "only one category taught so far ('ellipse')" in catalog.not_ready_message()
    teach_and_learn(core, "rectangle", 1)  # v1
    third = teach_and_learn(core, "triangle", 2)  # v2

    jobs = catalog.jobs()
    assert all(isinstance(j, JobRecord) for j in jobs)
    assert [j.result_version for j in jobs] == [2, 1, None]  # newest first
    assert catalog.job(first).outcome == "waiting_for_second_category"
    assert catalog.job(third).status == "succeeded"
    assert [j.id for j in catalog.jobs(limit=1)] == [third]
    assert catalog.jobs(status="failed") == []

    listed = catalog.models()
    assert listed.active_version == 2
    assert all(isinstance(v, VersionRecord) for v in listed.versions)
    assert [v.version for v in listed.versions] == [2, 1]
    assert [v.version for v in catalog.models(limit=1, offset=1).versions] == [1]
    detail = catalog.model(2)
    assert isinstance(detail, VersionDetail)
    assert (detail.active, detail.parent_version) == (True, 1)
    assert detail.categories == ["ellipse", "rectangle", "triangle"]
    assert detail.novelty is not None and detail.report is not None
    assert catalog.model(1).active is False

    # Without a head, no output units; the runtime adds the loaded head's.
    assert {c.name: (c.example_count, c.output_index) for c in catalog.categories()} == {
        "ellipse": (2, None),
        "rectangle": (2, None),
        "triangle": (2, None),
    }
    assert {c.name: c.output_index for c in core.categories()} == {
        "ellipse": 0,
        "rectangle": 1,
        "triangle": 2,
    }


def test_activation_checks_the_head_against_the_backbone(core: Den3dService) -> None:
    teach_and_learn(core, "ellipse", 0)
    teach_and_learn(core, "rectangle", 1)  # v1
    teach_and_learn(core, "triangle", 2)  # v2
    catalog = core.catalog
    with pytest.raises(Conflict, match="version 1 cannot be activated"):
        catalog.activate(1, "test", feature_identity="another-backbone", feature_dim=1280)
    assert catalog.models().active_version == 2  # the pointer stays
    with pytest.raises(NotFound, match="model version 9 not found"):
        catalog.activate(9, "test", feature_identity=core.feature_identity, feature_dim=1280)

    # The CLI's activation: the catalog, with the configured backbone's identity (no network).
    identity, dim = bootstrap.backbone_identity(core.settings)
    assert (identity, dim) == (core.feature_identity, core.backbone.feature_dim)
    assert catalog.activate(1, "cli", feature_identity=identity, feature_dim=dim).active
    assert catalog.models().active_version == 1
    assert core.registry.current is not None and core.registry.current.version == 2  # not yet
    # The API's activation: the runtime's, which also swaps the loaded head.
    assert core.activate(2, "api:admin").active
    assert core.registry.current is not None and core.registry.current.version == 2
    assert core.activate(1, "api:admin").version == 1
    assert core.registry.current is not None and core.registry.current.version == 1


def test_recognitions_are_kept_for_correct(core: Den3dService) -> None:
    teach_and_learn(core, "ellipse", 0)
    teach_and_learn(core, "rectangle", 1)
    result = core.recognize(core.triplet_from_images(synthetic_triplet(1, 5)))
    assert result.recognition_id is not None
    png = core.recognition_png(result.recognition_id)  # flushes this process's write-behind
    assert png.startswith(b"\x89PNG") and core.catalog.recognition_png(result.recognition_id) == png
    kept = core.catalog.kept_recognition(result.recognition_id)
    assert kept.feature_identity == core.feature_identity
    assert kept.features.shape == (1, core.backbone.feature_dim) and kept.views_png == png


def test_an_unreachable_database_is_unavailable() -> None:
    engine = make_engine("postgresql+psycopg://den3d@127.0.0.1:1/den3d")
    try:
        catalog = Catalog(make_session_factory(engine))
        with pytest.raises(Unavailable):
            catalog.check_connection()
        assert catalog.not_ready_message() == (
            "no model is loaded yet and the database is unreachable"
        )
    finally:
        engine.dispose()
