"""Recognitions: storing, fetching and pruning by age while keeping the newest."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from sqlalchemy import inspect
from sqlalchemy.orm import Session, sessionmaker

from storage import recognition_repository
from storage.errors import NotFoundError
from storage.features import decode_features, encode_features
from tests.storage.builders import IDENTITY, add_one_version

NOW = datetime(2024, 6, 1, tzinfo=UTC)


def add_at(session: Session, when: datetime, label: str = "mug") -> str:
    """Store a recognition made at ``when``; return its id."""
    return recognition_repository.add(
        session,
        features=encode_features(np.ones(4)),
        feature_dim=4,
        feature_identity=IDENTITY,
        label=label,
        confidence=0.5,
        model_version=None,
        created_at=when,
    ).id


def test_add_and_get(session_factory: sessionmaker[Session]) -> None:
    vector = np.array([0.5, -1.0, 2.0], dtype=np.float32)
    with session_factory.begin() as session:
        version = add_one_version(session)
        recognition = recognition_repository.add(
            session,
            features=encode_features(vector),
            feature_dim=3,
            feature_identity=IDENTITY,
            label="mug",
            confidence=0.93,
            model_version=version,
            views_png=b"\x89PNG...",
        )
        recognition_id = recognition.id
    assert len(recognition_id) == 36
    with session_factory() as session:
        light = recognition_repository.get(session, recognition_id)
        assert "views_png" in inspect(light).unloaded  # large images load only on request
        assert (light.label, light.model_version) == ("mug", version)
        assert light.confidence == pytest.approx(0.93)
        np.testing.assert_array_equal(decode_features(light.features, 3), vector)
    with session_factory() as session:
        full = recognition_repository.get(session, recognition_id, with_views=True)
        assert full.views_png == b"\x89PNG..."
        with pytest.raises(NotFoundError):
            recognition_repository.get(session, "missing")


def test_prune_by_age_keeps_the_newest(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        ancient = [add_at(session, NOW - timedelta(days=30 + i)) for i in range(5)]
        recent = [add_at(session, NOW - timedelta(hours=i)) for i in range(3)]
    with session_factory.begin() as session:
        # Older than 7 days goes, but the 4 newest overall stay: 3 recent + the youngest ancient.
        deleted = recognition_repository.prune(
            session, older_than=timedelta(days=7), keep_last=4, now=NOW
        )
    assert deleted == 4
    with session_factory() as session:
        for kept in [*recent, ancient[0]]:
            recognition_repository.get(session, kept)
        for gone in ancient[1:]:
            with pytest.raises(NotFoundError):
                recognition_repository.get(session, gone)


def test_prune_with_keep_last_zero_and_nothing_old(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        old = add_at(session, NOW - timedelta(days=2))
        new = add_at(session, NOW)
    with session_factory.begin() as session:
        assert recognition_repository.prune(session, timedelta(days=10), keep_last=0, now=NOW) == 0
        assert recognition_repository.prune(session, timedelta(days=1), keep_last=0, now=NOW) == 1
    with session_factory() as session:
        recognition_repository.get(session, new)
        with pytest.raises(NotFoundError):
            recognition_repository.get(session, old)


def test_add_many_stores_every_row_as_add_would(session_factory: sessionmaker[Session]) -> None:
    vectors = [np.full(3, float(i), dtype=np.float32) for i in range(3)]
    with session_factory.begin() as session:
        version = add_one_version(session)
        recognition_repository.add_many(
            session,
            [
                recognition_repository.NewRecognition(
                    recognition_id=f"00000000-0000-4000-8000-00000000000{i}",
                    features=encode_features(v),
                    feature_dim=3,
                    feature_identity=IDENTITY,
                    label=f"obj{i}",
                    confidence=0.25 * i,
                    model_version=version if i else None,
                    views_png=b"png%d" % i if i != 1 else None,
                    known=i != 2,
                )
                for i, v in enumerate(vectors)
            ],
        )
        recognition_repository.add_many(session, [])  # nothing to store: no statement
    with session_factory() as session:
        for i, v in enumerate(vectors):
            got = recognition_repository.get(
                session, f"00000000-0000-4000-8000-00000000000{i}", with_views=True
            )
            np.testing.assert_array_equal(decode_features(got.features, got.feature_dim), v)
            assert (got.label, got.confidence, got.known) == (f"obj{i}", 0.25 * i, i != 2)
            assert got.model_version == (version if i else None)
            assert got.views_png == (b"png%d" % i if i != 1 else None)
            assert got.created_at is not None and got.created_at.tzinfo is not None


def test_add_many_refuses_a_features_blob_of_the_wrong_size(
    session_factory: sessionmaker[Session],
) -> None:
    row = recognition_repository.NewRecognition(
        recognition_id="00000000-0000-4000-8000-0000000000aa",
        features=encode_features(np.ones(4, dtype=np.float32)),
        feature_dim=5,
        feature_identity=IDENTITY,
        label="mug",
        confidence=0.5,
        model_version=None,
    )
    with session_factory.begin() as session, pytest.raises(Exception, match="feature"):
        recognition_repository.add_many(session, [row])


def test_load_features_keeps_the_order_asked_and_skips_ids_not_stored(
    session_factory: sessionmaker[Session],
) -> None:
    vectors = [np.array([i, -1.0, 0.5], dtype=np.float32) for i in range(3)]
    with session_factory.begin() as session:
        ids = [
            recognition_repository.add(
                session,
                features=encode_features(v),
                feature_dim=3,
                feature_identity=IDENTITY,
                label="mug",
                confidence=0.5,
                model_version=None,
            ).id
            for v in vectors
        ]
    with session_factory() as session:
        asked = [ids[2], "never-stored", ids[0], ids[2]]
        loaded = recognition_repository.load_features(session, asked)
        empty = recognition_repository.load_features(session, [])
    assert loaded.ids == [ids[2], ids[0]]
    np.testing.assert_array_equal(loaded.features, np.stack([vectors[2], vectors[0]]))
    assert loaded.features.dtype == np.float32
    assert loaded.feature_identities == [IDENTITY, IDENTITY]
    assert empty.ids == [] and empty.features.shape == (0, 0)
