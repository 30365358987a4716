"""DatabaseRehearsal: bounded, seeded, identity-scoped replay of learned examples."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from storage import category_repository, example_repository
from storage.features import encode_features
from storage.rehearsal import DatabaseRehearsal
from tests.storage.builders import (
    IDENTITY,
    OTHER_IDENTITY,
    add_one_version,
    new_example,
    record_statements,
)

DIM = 4
SIZES = {"mug": 30, "cup": 12, "bowl": 3}


@pytest.fixture
def stored(session_factory: sessionmaker[Session]) -> dict[str, set[bytes]]:
    """Learned examples per category (row i of category c holds c's index and i), plus noise.

    Returns the feature blobs stored per category so samples can be traced back to rows.
    """
    blobs: dict[str, set[bytes]] = {}
    with session_factory.begin() as session:
        version = add_one_version(session)
        learned: list[str] = []
        for c, (name, n) in enumerate(SIZES.items()):
            category = category_repository.get_or_create(session, name)
            rows = [new_example(np.array([c, i, 0, 0], dtype=np.float32)) for i in range(n)]
            blobs[name] = {row.features for row in rows}
            learned += [e.id for e in example_repository.add_examples(session, category, rows)]
            # Same category, other backbone: must never be sampled for IDENTITY.
            example_repository.add_examples(
                session,
                category,
                [new_example(np.full(DIM, -1.0), identity=OTHER_IDENTITY) for _ in range(5)],
            )
        example_repository.mark_learned(session, learned, version)
        # Pending (not yet learned) examples of IDENTITY: excluded by default.
        mug = category_repository.get_or_create(session, "mug")
        example_repository.add_examples(
            session, mug, [new_example(np.full(DIM, 99.0)) for _ in range(4)]
        )
    return blobs


def rows_as_blobs(array: np.ndarray) -> set[bytes]:
    """Each row of ``array`` re-encoded, to compare with stored blobs."""
    return {encode_features(row) for row in array}


def test_counts_only_learned_examples_of_the_identity(
    session_factory: sessionmaker[Session], stored: dict[str, set[bytes]]
) -> None:
    assert DatabaseRehearsal(session_factory, IDENTITY).counts() == SIZES
    with_pending = DatabaseRehearsal(session_factory, IDENTITY, exclude_pending=False)
    assert with_pending.counts() == {**SIZES, "mug": SIZES["mug"] + 4}
    assert DatabaseRehearsal(session_factory, OTHER_IDENTITY).counts() == {}
    assert DatabaseRehearsal(session_factory, "unknown").counts() == {}


def test_sample_respects_quota_and_availability(
    session_factory: sessionmaker[Session], stored: dict[str, set[bytes]]
) -> None:
    rehearsal = DatabaseRehearsal(session_factory, IDENTITY)
    sample = rehearsal.sample({"mug": 10, "cup": 100, "bowl": 0, "ghost": 5}, seed=7)
    assert set(sample) == {"mug", "cup"}  # zero quota and unknown categories are absent
    assert sample["mug"].shape == (10, DIM)
    assert sample["cup"].shape == (SIZES["cup"], DIM)  # min(quota, available)
    assert sample["mug"].dtype == np.float32
    for name, array in sample.items():
        picked = rows_as_blobs(array)
        assert len(picked) == len(array)  # no example drawn twice
        assert picked <= stored[name]  # only this category's learned rows of this identity


def test_sample_is_deterministic_per_seed(
    session_factory: sessionmaker[Session], stored: dict[str, set[bytes]]
) -> None:
    rehearsal = DatabaseRehearsal(session_factory, IDENTITY)
    quota = {"mug": 8, "cup": 5}
    first = rehearsal.sample(quota, seed=123)
    again = DatabaseRehearsal(session_factory, IDENTITY).sample(dict(reversed(quota.items())), 123)
    for name in quota:
        np.testing.assert_array_equal(first[name], again[name])
    other = rehearsal.sample(quota, seed=124)
    assert any(not np.array_equal(first[name], other[name]) for name in quota)


def test_sample_of_other_identity_never_mixes(
    session_factory: sessionmaker[Session], stored: dict[str, set[bytes]]
) -> None:
    other = DatabaseRehearsal(session_factory, OTHER_IDENTITY, exclude_pending=False)
    sample = other.sample({"mug": 50}, seed=1)
    assert sample["mug"].shape == (5, DIM)
    np.testing.assert_array_equal(sample["mug"], np.full((5, DIM), -1.0, dtype=np.float32))


def test_sample_includes_pending_only_when_asked(
    session_factory: sessionmaker[Session], stored: dict[str, set[bytes]]
) -> None:
    everything = DatabaseRehearsal(session_factory, IDENTITY, exclude_pending=False)
    sample = everything.sample({"mug": 1000}, seed=0)
    assert sample["mug"].shape == (SIZES["mug"] + 4, DIM)
    assert (sample["mug"] == 99.0).all(axis=1).sum() == 4
    learned_only = DatabaseRehearsal(session_factory, IDENTITY).sample({"mug": 1000}, seed=0)
    assert not (learned_only["mug"] == 99.0).any()


def test_sample_loads_only_the_picked_blobs(
    engine: Engine, session_factory: sessionmaker[Session], stored: dict[str, set[bytes]]
) -> None:
    with record_statements(engine) as recorded:
        DatabaseRehearsal(session_factory, IDENTITY).sample({"mug": 6, "cup": 2}, seed=3)
    blob_queries = [(sql, params) for sql, params in recorded if "examples.features" in sql]
    assert len(blob_queries) == 1
    # The blob query binds exactly the 8 picked ids and nothing else.
    _, params = blob_queries[0]
    bound = list(params.values()) if isinstance(params, dict) else list(params)
    assert len(bound) == 8
    assert all(isinstance(value, str) and len(value) == 36 for value in bound)


def test_sample_with_nothing_to_do(session_factory: sessionmaker[Session]) -> None:
    rehearsal = DatabaseRehearsal(session_factory, IDENTITY)
    assert rehearsal.counts() == {}
    assert rehearsal.sample({}, seed=0) == {}
    assert rehearsal.sample({"mug": 3}, seed=0) == {}
