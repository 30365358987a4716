"""Model versions: immutable heads, newest-first listing without blobs, the active pointer."""

from __future__ import annotations

import hashlib
from datetime import UTC, datetime

import pytest
from sqlalchemy import inspect
from sqlalchemy.exc import InvalidRequestError
from sqlalchemy.orm import Session, sessionmaker

from storage import model_repository
from storage.errors import ImmutableFieldError, NotFoundError
from storage.tables import ModelVersion

BACKBONE = "efficientnet_lite0@v1"


def add(session: Session, head: bytes, parent: int | None = None) -> ModelVersion:
    """Store ``head`` as a new version with plausible metadata."""
    return model_repository.add_version(
        session,
        head,
        parent_version=parent,
        backbone_identity=BACKBONE,
        categories=["mug", "cup"],
        hidden_sizes=[64, 32],
        params=1234,
        validation_accuracy=0.875,
        report={"epochs": 3},
        job_id=None,
    )


def test_versions_count_up_and_keep_their_metadata(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        assert model_repository.latest_version(session) is None
        v1 = add(session, b"one").version
        v2 = add(session, b"two", parent=v1).version
        v3 = add(session, b"three", parent=v2).version
    assert (v1, v2, v3) == (1, 2, 3)
    with session_factory() as session:
        model = model_repository.get_version(session, 2)
        assert model.head == b"two"
        assert model.head_sha256 == hashlib.sha256(b"two").hexdigest()
        assert model.parent_version == 1
        assert model.categories == ["mug", "cup"]
        assert model.hidden_sizes == [64, 32]
        assert model.params == 1234
        assert model.validation_accuracy == pytest.approx(0.875)
        assert model.report == {"epochs": 3}
        assert model.created_at.tzinfo is not None
        assert model_repository.latest_version(session) == 3
        assert model_repository.count_versions(session) == 3


def test_list_is_newest_first_without_head_blobs(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        for i in range(5):
            add(session, b"x" * 1000 + bytes([i]))
    with session_factory() as session:
        listed = model_repository.list_versions(session, limit=3)
        assert [m.version for m in listed] == [5, 4, 3]
        assert all("head" in inspect(m).unloaded for m in listed)
        with pytest.raises(InvalidRequestError):
            _ = listed[0].head  # raiseload: a list must never pull blobs lazily
        assert [m.version for m in model_repository.list_versions(session, 3, offset=3)] == [2, 1]
        assert all(len(m.head_sha256) == 64 for m in listed)
        # Asking for the head later in the same session still loads it.
        assert model_repository.get_version(session, 5).head == b"x" * 1000 + bytes([4])


def test_get_version_without_head_and_missing(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        add(session, b"one")
    with session_factory() as session:
        light = model_repository.get_version(session, 1, with_head=False)
        assert "head" in inspect(light).unloaded
        with pytest.raises(NotFoundError):
            model_repository.get_version(session, 99)


def test_unknown_parent_is_refused(session_factory: sessionmaker[Session]) -> None:
    with session_factory() as session, pytest.raises(NotFoundError):
        add(session, b"orphan", parent=42)


def test_heads_are_immutable(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        add(session, b"original")
    with pytest.raises(ImmutableFieldError), session_factory.begin() as session:
        model = model_repository.get_version(session, 1)
        model.head = b"tampered"
    with session_factory() as session:
        assert model_repository.get_version(session, 1).head == b"original"


def test_active_pointer_switches_and_rolls_back(session_factory: sessionmaker[Session]) -> None:
    with session_factory.begin() as session:
        assert model_repository.get_active(session) is None
        add(session, b"one")
        add(session, b"two")
    t1 = datetime(2024, 1, 1, tzinfo=UTC)
    with session_factory.begin() as session:
        pointer = model_repository.set_active(session, 2, "worker", now=t1)
        assert (pointer.version, pointer.updated_by) == (2, "worker")
    with session_factory.begin() as session:
        active = model_repository.get_active(session)
        assert active is not None
        assert (active.version, active.updated_at, active.updated_by) == (2, t1, "worker")
        model_repository.set_active(session, 1, "ops:alice")  # roll back
    with session_factory.begin() as session:
        active = model_repository.get_active(session)
        assert active is not None
        assert (active.version, active.updated_by) == (1, "ops:alice")
        assert active.updated_at > t1
        with pytest.raises(NotFoundError):
            model_repository.set_active(session, 7, "ops:alice")
    with session_factory() as session:
        active = model_repository.get_active(session)
        assert active is not None and active.version == 1


def test_retention_prunes_old_weights_but_keeps_active_pinned_waiting_and_history(
    session_factory: sessionmaker[Session],
) -> None:
    with session_factory.begin() as session:
        for i in range(1, 9):
            v = model_repository.add_version(
                session,
                b"head%d" % i,
                backbone_identity=BACKBONE,
                categories=["mug", "cup"],
                hidden_sizes=[4, 2],
                params=10,
                novelty=b"novelty%d" % i,
                decision="held" if i == 3 else "promoted",
            ).version
            assert v == i
        model_repository.set_active(session, 2, "test")  # a rollback target, old but active
        model_repository.set_pinned(session, 1, True)
    with session_factory.begin() as session:
        assert model_repository.prune_weights(session, keep_newest=0) == []  # 0 keeps all
        assert model_repository.prune_weights(session, keep_newest=2) == [4, 5, 6]
        assert model_repository.prune_weights(session, keep_newest=2) == []  # idempotent
    with session_factory() as session:
        kept = {
            v: (bytes(r.head), r.novelty, r.pruned_at is not None, r.pinned)
            for v in range(1, 9)
            for r in [model_repository.get_version(session, v)]
        }
        pruned = model_repository.get_version(session, 5)
        # The history stays: its categories, digest and decision are kept.
        assert pruned.categories == ["mug", "cup"]
        assert pruned.head_sha256 == hashlib.sha256(b"head5").hexdigest()
    assert kept[1] == (b"head1", b"novelty1", False, True)  # pinned
    assert kept[2][:3] == (b"head2", b"novelty2", False)  # active
    assert kept[3][:3] == (b"head3", b"novelty3", False)  # held: waits for an admin
    assert all(kept[v][:3] == (b"", None, True) for v in (4, 5, 6))
    assert all(kept[v][0] == b"head%d" % v for v in (7, 8))  # the newest two
    with pytest.raises(Exception, match="retention policy"), session_factory.begin() as session:
        model_repository.set_pinned(session, 5, True)  # too late: its weights are gone
    with session_factory.begin() as session:
        model_repository.set_pinned(session, 1, False)
        model_repository.set_pinned(session, 7, True)
        assert model_repository.prune_weights(session, keep_newest=1) == [1]
    with pytest.raises(NotFoundError), session_factory.begin() as session:
        model_repository.set_pinned(session, 99, True)
    with session_factory() as session:
        # What the weights take: pruned versions count zero (head b"", novelty NULL).
        sizes = model_repository.blob_sizes(session, 8)
        assert (sizes.head_bytes, sizes.novelty_bytes, sizes.versions) == (5, 8, 8)
        kept_now = [2, 3, 7, 8]  # active, held, pinned 7, newest 8 (1 was pruned above)
        assert sizes.all_blob_bytes == sum(5 + 8 for _ in kept_now)
        assert model_repository.blob_sizes(session, 5).head_bytes == 0
        with pytest.raises(NotFoundError):
            model_repository.blob_sizes(session, 99)


def test_newest_of_identity_above_a_version(session_factory: sessionmaker[Session]) -> None:
    def add(identity: str) -> int:
        return model_repository.add_version(
            session,
            b"h" + identity.encode(),
            backbone_identity=identity,
            categories=["a", "b"],
            hidden_sizes=[4],
            params=10,
        ).version

    with session_factory.begin() as session:
        old, new, newer, other = add("old"), add("new"), add("new"), add("other")
    with session_factory() as session:
        found = model_repository.newest_of_identity(session, "new", above=old)
        assert found is not None and found.version == newer
        assert model_repository.newest_of_identity(session, "new", above=newer) is None
        assert model_repository.version_identity(session, other) == "other"
        assert model_repository.version_identity(session, other + 1) is None
        assert model_repository.newest_of_identity(session, "old", above=old) is None
        last = model_repository.newest_of_identity(session, "other", above=new)
        assert last is not None and last.version == other
        with pytest.raises(InvalidRequestError):
            _ = found.head  # no blob is read
