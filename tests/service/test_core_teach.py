"""The core's teach API called directly, without HTTP: teach_views, teach_cloud and correct."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from sqlalchemy import select

from models.backbone import Backbone
from models.den import MAX_CATEGORY_NAME
from models.errors import PointCloudError
from models.evaluation.synthetic import instance_points
from service.api.schemas import MAX_LABEL_LENGTH
from service.bootstrap import build_service
from service.errors import Conflict, NotFound, Unprocessable
from service.runtime.core import Den3dService, validate_label
from service.runtime.kept_views import MONTAGE_MEDIA_TYPE, VIEWS_MEDIA_TYPE, unpack_views
from service.runtime.registry import HeadRegistry
from service.settings import Settings
from storage import job_repository
from storage.db import make_engine, make_session_factory, run_migrations
from storage.tables import Category, Example, Job
from tests.faults.processes import synthetic_triplet
from tests.support.teaching import learn


@pytest.fixture
def core(database_url: str, backbone: Backbone) -> Iterator[Den3dService]:
    """A service as the app builds it (migrated database, registry), but no app around it."""
    settings = Settings(database_url=database_url, api_keys="")
    engine = make_engine(database_url)
    run_migrations(engine)
    sessions = make_session_factory(engine)
    registry = HeadRegistry(
        sessions,
        feature_identity=backbone.identity,
        feature_dim=backbone.feature_dim,
        poll_s=settings.version_poll_s,
    )
    service = build_service(settings, backbone, sessions, registry)
    yield service
    service.close()
    engine.dispose()


def stored(core: Den3dService) -> list[tuple[str, str, str | None]]:
    """(category, source, views media type) of every stored example, oldest first."""
    with core.sessions() as session:
        rows = session.execute(
            select(Category.name, Example.source, Example.views_media_type)
            .join(Category, Category.id == Example.category_id)
            .order_by(Example.created_at, Example.id)
        )
        return [(name, source, media) for name, source, media in rows]


def test_teach_views_stores_the_originals_and_queues_one_job(core: Den3dService) -> None:
    wakes: list[int] = []
    job_repository.on_job_queued(core.sessions, lambda: wakes.append(1))  # as den3d serve
    views = [synthetic_triplet(0, v) for v in range(2)]
    first = core.teach_views("ellipse", views)
    assert (first.category, first.examples_stored, first.status_code) == ("ellipse", 2, 202)
    assert not first.replayed
    again = core.teach_views("rectangle", [synthetic_triplet(1)])
    assert again.job_id == first.job_id  # coalesced: one queued learn job
    assert len(wakes) == 2  # after each commit
    assert stored(core) == [("ellipse", "teach", VIEWS_MEDIA_TYPE)] * 2 + [
        ("rectangle", "teach", VIEWS_MEDIA_TYPE)
    ]
    with core.sessions() as session:
        kept = session.scalars(select(Example.views)).first()
        assert kept is not None
        assert unpack_views(kept, VIEWS_MEDIA_TYPE) in views  # the client's bytes, to re-embed
        assert [j.kind for j in session.scalars(select(Job))] == ["learn"]
    assert {c.name: c.example_count for c in core.categories()} == {
        "ellipse": 2,
        "rectangle": 1,
    }


def test_teach_views_replays_a_retried_key_and_refuses_its_reuse(core: Den3dService) -> None:
    wakes: list[int] = []
    job_repository.on_job_queued(core.sessions, lambda: wakes.append(1))
    views = [synthetic_triplet(0)]
    first = core.teach_views("ellipse", views, idempotency_key="k-1", request_digest="d1")
    replay = core.teach_views("ellipse", views, idempotency_key="k-1", request_digest="d1")
    assert len(wakes) == 1  # a replay queues nothing, so it wakes nobody
    assert replay.replayed and replay.status_code == 202
    assert replay.body() == first.body()
    assert len(stored(core)) == 1  # nothing stored twice
    with pytest.raises(Conflict, match="must not be reused"):
        core.teach_views("ellipse", views, idempotency_key="k-1", request_digest="other")


def test_the_api_label_limit_is_the_category_name_limit() -> None:
    """``service.api.schemas`` (the client's) keeps its own copy: it must not load torch."""
    assert MAX_LABEL_LENGTH == MAX_CATEGORY_NAME
    with pytest.raises(Unprocessable, match="longer than"):
        validate_label("x" * (MAX_CATEGORY_NAME + 1))
    assert validate_label("x" * MAX_CATEGORY_NAME) == "x" * MAX_CATEGORY_NAME


def test_teach_refuses_bad_requests_before_storing(core: Den3dService) -> None:
    wakes: list[int] = []
    job_repository.on_job_queued(core.sessions, lambda: wakes.append(1))
    with pytest.raises(Unprocessable, match="at least one example"):
        core.teach_views("ellipse", [])
    with pytest.raises(Unprocessable, match="label"):
        core.teach_views(" leading space", [synthetic_triplet(0)])
    limit = core.settings.max_examples_per_request
    with pytest.raises(Unprocessable, match=f"at most {limit} examples"):
        core.teach_views("ellipse", [synthetic_triplet(0)] * (limit + 1))
    assert wakes == []
    core.teach_views("mug", [synthetic_triplet(0)])
    with pytest.raises(Conflict, match="looks like the existing category 'mug'"):
        core.teach_views("MUG", [synthetic_triplet(1)])
    assert stored(core) == [("mug", "teach", VIEWS_MEDIA_TYPE)]


def test_teach_cloud_keeps_the_rendered_views(core: Den3dService) -> None:
    points = instance_points("torus", 0, 0)
    result = core.teach_cloud("torus", points, idempotency_key="c-1", request_digest="d")
    assert (result.category, result.examples_stored) == ("torus", 1)
    assert core.teach_cloud("torus", points, idempotency_key="c-1", request_digest="d").replayed
    assert stored(core) == [("torus", "teach", MONTAGE_MEDIA_TYPE)]
    with core.sessions() as session:
        montage = session.scalars(select(Example.views)).one()
    assert montage is not None and len(unpack_views(montage, MONTAGE_MEDIA_TYPE)) == 3
    with pytest.raises(PointCloudError, match="too few points"):  # a 422 over HTTP
        core.teach_cloud("torus", np.zeros((3, 3)))


def test_correct_by_views_and_by_recognition_id(core: Den3dService) -> None:
    core.teach_views("ellipse", [synthetic_triplet(0, v) for v in range(3)])
    core.teach_views("rectangle", [synthetic_triplet(1, v) for v in range(3)])
    learn(core)
    seen = core.recognize(core.triplet_from_images(synthetic_triplet(2)))
    assert seen.recognition_id is not None
    by_id = core.correct("triangle", recognition_id=seen.recognition_id)
    assert (by_id.category, by_id.examples_stored, by_id.status_code) == ("triangle", 1, 202)
    by_views = core.correct("triangle", views=synthetic_triplet(2, 1))
    assert by_views.examples_stored == 1
    assert stored(core)[-2:] == [
        ("triangle", "correct", MONTAGE_MEDIA_TYPE),  # the kept recognition's montage
        ("triangle", "correct", VIEWS_MEDIA_TYPE),
    ]
    # Recognized with the client's originals at hand, a recognition keeps them as they came,
    # and a correction by its id stores originals a new backbone can re-embed (colour too).
    views = synthetic_triplet(2, 2)
    kept = core.recognize(core.triplet_from_images(views), originals=views)
    assert kept.recognition_id is not None
    core.correct("triangle", recognition_id=kept.recognition_id)
    assert stored(core)[-1] == ("triangle", "correct", VIEWS_MEDIA_TYPE)
    png = core.recognition_png(kept.recognition_id)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"  # the page still gets one PNG
    # A retried correction is a replay in its own scope ("correct"), not a second example.
    key = {"idempotency_key": "fix-1", "request_digest": "d"}
    first = core.correct("triangle", recognition_id=seen.recognition_id, **key)
    assert core.correct("triangle", recognition_id=seen.recognition_id, **key).replayed
    assert first.examples_stored == 1 and len(stored(core)) == 10


def test_correct_needs_exactly_one_source_and_a_known_recognition(core: Den3dService) -> None:
    with pytest.raises(Unprocessable, match="exactly one of recognition_id or views"):
        core.correct("mug")
    with pytest.raises(Unprocessable, match="exactly one of recognition_id or views"):
        core.correct("mug", recognition_id="r", views=synthetic_triplet(0))
    with pytest.raises(NotFound, match="unknown or expired"):
        core.correct("mug", recognition_id="00000000-0000-0000-0000-000000000000")
    with pytest.raises(Unprocessable, match="label"):  # the label is checked before the lookup
        core.correct("", recognition_id="00000000-0000-0000-0000-000000000000")
    assert stored(core) == []
