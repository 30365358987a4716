"""Categories and examples: round trips, counts, pending/learned bookkeeping, re-embedding."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from storage import category_repository, example_repository
from storage.errors import IntegrityViolation, NotFoundError
from storage.example_repository import NewExample
from storage.features import decode_features, encode_features
from tests.storage.builders import (
    DIM,
    IDENTITY,
    OTHER_IDENTITY,
    add_one_version,
    count_statements,
    new_example,
)

MEDIA_TYPE = "application/x-den3d-triplet+npz"


def test_get_or_create_returns_the_same_category(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        first = category_repository.get_or_create(session, "mug")
        again = category_repository.get_or_create(session, "mug")
        assert first.id == again.id
    with session_factory.begin() as session:
        assert category_repository.get_or_create(session, "mug").id == first.id
        assert category_repository.get_by_name(session, "cup") is None


def test_get_or_create_refuses_bad_names(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        for bad in ("", "x" * 65):
            with pytest.raises(IntegrityViolation):
                category_repository.get_or_create(session, bad)


def test_features_round_trip_bytes_to_numpy(session_factory: sessionmaker[Session]) -> None:
    rng = np.random.default_rng(0)
    vectors = rng.standard_normal((3, DIM)).astype(np.float32)
    with session_factory.begin() as session:
        mug = category_repository.get_or_create(session, "mug")
        stored = example_repository.add_examples(
            session,
            mug,
            [new_example(v, views=b"npz-bytes", views_media_type=MEDIA_TYPE) for v in vectors],
        )
        ids = [example.id for example in stored]
        assert all(len(example_id) == 36 for example_id in ids)
        assert mug.first_taught_at is not None
    with session_factory() as session:
        loaded = example_repository.load_features(session, ids)
        assert set(loaded) == {"mug"}
        assert loaded["mug"].dtype == np.float32
        np.testing.assert_array_equal(loaded["mug"], vectors)
        example = example_repository.get_example(session, ids[0])
        assert example.views == b"npz-bytes"
        assert example.views_media_type == MEDIA_TYPE
        np.testing.assert_array_equal(decode_features(example.features, DIM), vectors[0])
        # Float32 little-endian exactly, whatever the host byte order.
        assert example.features == vectors[0].astype("<f4").tobytes()


def test_load_features_keeps_order_groups_by_category_and_chunks(
    engine: Engine, session_factory: sessionmaker[Session]
) -> None:
    n = 1203  # more than two IN-clause chunks of 500
    vectors = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    with session_factory.begin() as session:
        big = category_repository.get_or_create(session, "big")
        small = category_repository.get_or_create(session, "small")
        big_ids = [
            e.id
            for e in example_repository.add_examples(
                session, big, [new_example(v) for v in vectors]
            )
        ]
        small_ids = [
            e.id
            for e in example_repository.add_examples(session, small, [new_example(np.full(3, 7.0))])
        ]
    order = list(reversed(big_ids)) + small_ids + ["no-such-id"]
    with session_factory() as session, count_statements(engine) as statements:
        loaded = example_repository.load_features(session, order)
    np.testing.assert_array_equal(loaded["big"], vectors[::-1])
    np.testing.assert_array_equal(loaded["small"], np.full((1, 3), 7.0, dtype=np.float32))
    feature_queries = [s for s in statements if "features" in s]
    assert len(feature_queries) == 3  # ceil(1205 / 500)


def test_list_with_counts_in_one_query(
    engine: Engine, session_factory: sessionmaker[Session]
) -> None:
    with session_factory.begin() as session:
        mug = category_repository.get_or_create(session, "mug")
        category_repository.get_or_create(session, "empty")
        example_repository.add_examples(session, mug, [new_example(np.ones(DIM))] * 2)
        example_repository.add_examples(
            session, mug, [new_example(np.ones(4), identity=OTHER_IDENTITY)]
        )
    with session_factory() as session, count_statements(engine) as statements:
        summaries = category_repository.list_with_counts(session)
    assert len([s for s in statements if s.lstrip().upper().startswith("SELECT")]) == 1
    assert [(s.name, s.example_count) for s in summaries] == [("empty", 0), ("mug", 3)]
    assert summaries[0].first_taught_at is None
    assert summaries[1].first_taught_at is not None
    assert summaries[1].created_at.utcoffset() is not None


def test_counts_and_ids_are_per_feature_identity(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        mug = category_repository.get_or_create(session, "mug")
        cup = category_repository.get_or_create(session, "cup")
        mugs = example_repository.add_examples(session, mug, [new_example(np.ones(DIM))] * 3)
        example_repository.add_examples(session, cup, [new_example(np.ones(DIM))])
        example_repository.add_examples(
            session, cup, [new_example(np.ones(4), identity=OTHER_IDENTITY)] * 5
        )
    with session_factory() as session:
        assert example_repository.counts_by_category(session, IDENTITY) == {"mug": 3, "cup": 1}
        assert example_repository.counts_by_category(session, OTHER_IDENTITY) == {"cup": 5}
        ids = example_repository.example_ids_by_category(session, IDENTITY)
        assert ids["mug"] == sorted(e.id for e in mugs)
        assert set(ids) == {"mug", "cup"}
        only_mug = example_repository.example_ids_by_category(session, IDENTITY, ["mug", "nope"])
        assert set(only_mug) == {"mug"}
        assert example_repository.example_ids_by_category(session, IDENTITY, []) == {}


def test_pending_then_mark_learned_keeps_the_first_version(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory.begin() as session:
        mug = category_repository.get_or_create(session, "mug")
        cup = category_repository.get_or_create(session, "cup")
        example_repository.add_examples(session, mug, [new_example(np.full(DIM, 1.0))] * 2)
        example_repository.add_examples(session, cup, [new_example(np.full(DIM, 2.0), split="val")])
        example_repository.add_examples(
            session, cup, [new_example(np.ones(4), identity=OTHER_IDENTITY)]
        )
    with session_factory.begin() as session:
        pending = example_repository.pending_examples(session, IDENTITY)
        assert {name: len(ids) for name, ids in pending.ids.items()} == {"mug": 2, "cup": 1}
        assert pending.features["mug"].shape == (2, DIM)
        np.testing.assert_array_equal(pending.features["cup"], np.full((1, DIM), 2.0))
        only_train = example_repository.pending_examples(session, IDENTITY, split="train")
        assert set(only_train.ids) == {"mug"}
        v1 = add_one_version(session)
        assert example_repository.mark_learned(session, pending.all_ids, v1) == 3
    with session_factory.begin() as session:
        assert example_repository.pending_examples(session, IDENTITY).all_ids == []
        v2 = add_one_version(session)
        # Already learned by v1: the first version that included them stays recorded.
        assert example_repository.mark_learned(session, pending.all_ids, v2) == 0
        assert example_repository.get_example(session, pending.all_ids[0]).learned_version == v1
        # The other identity's example is still pending.
        assert len(example_repository.pending_examples(session, OTHER_IDENTITY).all_ids) == 1


def test_reembed_pages_and_updates_features(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        mug = category_repository.get_or_create(session, "mug")
        with_views = example_repository.add_examples(
            session, mug, [new_example(np.ones(DIM), views=b"v%d" % i) for i in range(5)]
        )
        example_repository.add_examples(session, mug, [new_example(np.ones(DIM))])  # no views
    with session_factory() as session:
        first = example_repository.examples_for_reembed(session, OTHER_IDENTITY, 3)
        rest = example_repository.examples_for_reembed(
            session, OTHER_IDENTITY, 3, after_id=first[-1].id
        )
    items = first + rest
    assert [item.id for item in items] == sorted(e.id for e in with_views)
    assert {item.category for item in items} == {"mug"}
    assert all(item.feature_identity == IDENTITY for item in items)
    with session_factory.begin() as session:
        for item in items:
            example_repository.update_features(
                session, item.id, encode_features(np.zeros(4)), 4, OTHER_IDENTITY
            )
    with session_factory.begin() as session:
        assert example_repository.examples_for_reembed(session, OTHER_IDENTITY, 10) == []
        assert example_repository.counts_by_category(session, OTHER_IDENTITY) == {"mug": 5}
        with pytest.raises(NotFoundError):
            example_repository.update_features(
                session, "missing", encode_features(np.zeros(4)), 4, OTHER_IDENTITY
            )


def test_bad_rows_are_refused(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session:
        mug = category_repository.get_or_create(session, "mug")
        wrong_length = NewExample(features=b"\0" * 7, feature_dim=2, feature_identity=IDENTITY)
        for bad in (
            wrong_length,
            new_example(np.ones(DIM), source="scraped"),
            new_example(np.ones(DIM), split="test"),
        ):
            with pytest.raises(IntegrityViolation):
                example_repository.add_examples(session, mug, [bad])


def test_concurrent_get_or_create_of_a_new_name(session_factory: sessionmaker[Session]) -> None:
    # The first transaction has inserted "mug" but not committed when the second asks for it:
    # PostgreSQL blocks the second INSERT on the unique index and then reports a violation,
    # which get_or_create absorbs in a SAVEPOINT; SQLite makes the second wait at BEGIN.
    inserted = threading.Event()
    results: dict[str, int] = {}
    errors: list[BaseException] = []

    def second() -> None:
        try:
            inserted.wait(timeout=10)
            with session_factory.begin() as session:
                results["second"] = category_repository.get_or_create(session, "mug").id
        except BaseException as exc:
            errors.append(exc)

    thread = threading.Thread(target=second)
    thread.start()
    with session_factory.begin() as session:
        results["first"] = category_repository.get_or_create(session, "mug").id
        inserted.set()
        time.sleep(0.3)
    thread.join(timeout=30)
    assert errors == []
    assert results["first"] == results["second"]
    with session_factory() as session:
        assert [s.name for s in category_repository.list_with_counts(session)] == ["mug"]


def test_identity_counts_and_stored_views_of_live_examples(
    session_factory: sessionmaker[Session],
) -> None:
    """What a feature pipeline upgrade reads: live examples per identity, with and without kept
    views, and the kept views of given examples (a forgotten one is neither)."""
    with session_factory.begin() as session:
        mug = category_repository.get_or_create(session, "mug")
        kept = example_repository.add_examples(
            session, mug, [new_example(np.ones(DIM), views=b"v%d" % i) for i in range(3)]
        )
        bare = example_repository.add_examples(session, mug, [new_example(np.ones(DIM))])
        example_repository.forget(session, [kept[2].id], purge=False)
        example_repository.update_features(
            session, kept[1].id, encode_features(np.zeros(4)), 4, OTHER_IDENTITY
        )
    with session_factory() as session:
        counts = example_repository.identity_counts(session)
        assert {(c.identity, c.with_views, c.without_views, c.total) for c in counts} == {
            (IDENTITY, 1, 1, 2),
            (OTHER_IDENTITY, 1, 0, 1),
        }
        ids = [kept[0].id, kept[1].id, kept[2].id, bare[0].id, "missing"]
        items = example_repository.stored_views(session, ids)
    assert [(i.id, i.views, i.feature_identity) for i in items] == sorted(
        [(kept[0].id, b"v0", IDENTITY), (kept[1].id, b"v1", OTHER_IDENTITY)]
    )
    assert {i.category for i in items} == {"mug"}
