"""SQLAlchemy 2.0 typed ORM tables of den3d.

The schema here and ``migrations/versions/`` (0001 and the revisions after it) must stay
identical; a test compares the migrated database with this metadata on SQLite and PostgreSQL.

Enumerations are plain strings guarded by CHECK constraints rather than native enums so that
adding a value is a one-line migration on both engines.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Dialect,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    event,
    false,
    inspect,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, Mapper, mapped_column
from sqlalchemy.types import TypeDecorator

from storage.errors import ImmutableFieldError, IntegrityViolation

#: Width of ``categories.name`` and ``recognitions.label`` (migration 0001): the longest label,
#: ``models.limits.MAX_CATEGORY_NAME``. A copy, because storage never imports models (and the
#: column is history: migration 0001 fixed it); tests/storage/test_migrations.py holds them equal.
CATEGORY_NAME_LENGTH = 64

# Deterministic constraint names: Alembic needs names to alter or drop constraints later, and
# the same names on SQLite and PostgreSQL keep migrations engine-agnostic.
NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class ExampleSource(StrEnum):
    """Where a stored example came from."""

    TEACH = "teach"
    CORRECT = "correct"
    IMPORT = "import"


class Split(StrEnum):
    """Which part of the data an example belongs to."""

    TRAIN = "train"
    VAL = "val"


class JobKind(StrEnum):
    """What a background job does. Re-embedding is no job of its own: ``den3d reembed`` runs it
    inline, and a learn job whose active version reads another feature pipeline runs it first."""

    LEARN = "learn"


#: Kinds the ``jobs.kind`` check of migration 0001 still allows, though nothing creates them:
#: ``reembed`` was never run as its own job. The worker fails such a row, never runs it.
RETIRED_JOB_KINDS = ("reembed",)


class JobStatus(StrEnum):
    """Life cycle: queued -> running -> succeeded | failed; running -> queued on requeue."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


class JobOutcome(StrEnum):
    """What a succeeded learn job did; a client can tell "learned" from "nothing learned yet"."""

    LEARNED = "learned"
    WAITING_FOR_SECOND_CATEGORY = "waiting_for_second_category"
    NOTHING_TO_LEARN = "nothing_to_learn"


class Decision(StrEnum):
    """What became of a learned version (revision 0004): see ``service.api.schemas.Decision``."""

    PROMOTED = "promoted"
    HELD = "held"
    CANDIDATE = "candidate"
    DISCARDED = "discarded"


class ChangeKind(StrEnum):
    """A change to what den3d knows, asked for through the API (revision 0004)."""

    FORGET_CATEGORY = "forget_category"
    RENAME = "rename"
    MERGE = "merge"
    FORGET_EXAMPLES = "forget_examples"


class WorkerState(StrEnum):
    """What a learning worker was doing at its last heartbeat."""

    IDLE = "idle"
    BUSY = "busy"


def utcnow() -> datetime:
    """The current time as a timezone-aware UTC datetime."""
    return datetime.now(UTC)


def new_id() -> str:
    """A fresh UUID4 as its canonical 36-character string."""
    return str(uuid.uuid4())


def _in_check(column: str, enum: type[StrEnum], *retired: str) -> str:
    values = ", ".join(f"'{value}'" for value in [*(member.value for member in enum), *retired])
    return f"{column} IN ({values})"


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every engine.

    PostgreSQL stores ``timestamptz`` natively. SQLite has no time zones and SQLAlchemy would
    silently drop ``tzinfo``; storing UTC there and re-attaching it on load keeps values
    comparable and ordered as strings. Naive datetimes are refused because their zone is a guess.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Normalise to UTC (naive UTC on SQLite); refuse naive input."""
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise IntegrityViolation(f"naive datetime {value!r}: pass a timezone-aware value")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Return an aware UTC datetime whatever the engine handed back."""
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    """Declarative base carrying the shared metadata and naming convention."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Category(Base):
    """A label clients teach; ``first_taught_at`` is set when its first example is stored."""

    __tablename__ = "categories"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(CATEGORY_NAME_LENGTH), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    first_taught_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    #: Set when the category is forgotten (revision 0004); its name is then freed (rewritten
    #: to ``~<id>~<name>``, which no label can be) so the same label can be taught afresh.
    deleted_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)


class Job(Base):
    """A background job with a lease so a dead worker's job can be re-claimed."""

    __tablename__ = "jobs"
    __table_args__ = (
        CheckConstraint(_in_check("kind", JobKind, *RETIRED_JOB_KINDS), name="kind"),
        CheckConstraint(_in_check("status", JobStatus), name="status"),
        CheckConstraint(_in_check("outcome", JobOutcome), name="outcome"),
        # The claim query filters on status and orders by created_at.
        Index("ix_jobs_status_created_at", "status", "created_at"),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    kind: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.QUEUED.value)
    base_version: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.version"), nullable=True
    )
    result_version: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.version"), nullable=True
    )
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    report: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    message: Mapped[str | None] = mapped_column(Text, nullable=True)
    #: Set when a learn job succeeds (revision 0002): learned, or why nothing was learned.
    outcome: Mapped[str | None] = mapped_column(String(32), nullable=True)
    worker_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)


class ModelVersion(Base):
    """One learned head, immutable once written; ``head`` is deferred so lists stay small."""

    __tablename__ = "model_versions"
    __table_args__ = (
        CheckConstraint(_in_check("decision", Decision), name="decision"),
        # Revision 0006: the retention prune and the newest held / candidate version read this
        # index instead of rows that hold tens of MB of blobs before these columns.
        Index("ix_model_versions_retention", "decision", "pinned", "pruned_at"),
        # Versions are never reused, even if a row were ever deleted by hand.
        {"sqlite_autoincrement": True},
    )

    version: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    parent_version: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.version"), nullable=True
    )
    head: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    head_sha256: Mapped[str] = mapped_column(String(64))
    backbone_identity: Mapped[str] = mapped_column(String(256))
    categories: Mapped[list[str]] = mapped_column(JSON)
    hidden_sizes: Mapped[list[int]] = mapped_column(JSON)
    params: Mapped[int] = mapped_column(Integer)
    validation_accuracy: Mapped[float | None] = mapped_column(Double, nullable=True)
    report: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # No foreign key to jobs: jobs.result_version already points here and a cycle would need
    # ALTER TABLE, which SQLite cannot do. The job row is the authority on this link.
    job_id: Mapped[str | None] = mapped_column(String(36), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # The head's calibrated novelty model (models/novelty.py); NULL for versions learned
    # before revision 0003, which answer ``known`` by the softmax threshold.
    novelty: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)
    novelty_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    novelty_summary: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # Revision 0004: whether the version went live, why, its held-out scores, and who asked for
    # what it learned. NULL for versions learned before (they were all activated on learning).
    decision: Mapped[str | None] = mapped_column(String(16), nullable=True)
    decision_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    evaluation: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    requested_by: Mapped[str | None] = mapped_column(String(200), nullable=True)
    # Revision 0005: retention. A pinned version's weights are never pruned; a pruned one keeps
    # its row (the history) but its head is empty and its novelty NULL (pruned_at says when).
    pinned: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    pruned_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)


@event.listens_for(ModelVersion, "before_update")
def _refuse_head_change(
    mapper: Mapper[ModelVersion], connection: Any, target: ModelVersion
) -> None:
    """Heads are content-addressed history; rewriting one would falsify a rollback target."""
    state = inspect(target)
    for name in ("head", "head_sha256", "novelty", "novelty_sha256"):
        if state.attrs[name].history.has_changes():
            raise ImmutableFieldError(f"model version {target.version}: {name} is immutable")


class ActiveVersion(Base):
    """The single row (id = 1) naming the model version the service recognises with."""

    __tablename__ = "active_version"
    __table_args__ = (CheckConstraint("id = 1", name="singleton"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False, default=1)
    version: Mapped[int] = mapped_column(ForeignKey("model_versions.version"))
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_by: Mapped[str] = mapped_column(String(200))


class Example(Base):
    """A taught example: its original views (opaque bytes) and its embedded features."""

    __tablename__ = "examples"
    __table_args__ = (
        CheckConstraint(_in_check("source", ExampleSource), name="source"),
        CheckConstraint(_in_check("split", Split), name="split"),
        CheckConstraint("feature_dim > 0", name="feature_dim_positive"),
        # Counting and sampling always go per category within one feature identity.
        Index("ix_examples_category_id_feature_identity", "category_id", "feature_identity"),
        Index(
            "ix_examples_feature_identity_learned_version", "feature_identity", "learned_version"
        ),
        # Revision 0006: covers the id and count queries of rehearsal, the novelty bank and the
        # held-out rows, so SQLite never reads a row (and walks its views blob) to answer them.
        Index(
            "ix_examples_sampling",
            "feature_identity",
            "split",
            "category_id",
            "learned_version",
            "deleted_at",
            "id",
        ),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    category_id: Mapped[int] = mapped_column(ForeignKey("categories.id"))
    source: Mapped[str] = mapped_column(String(16))
    views: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    views_media_type: Mapped[str | None] = mapped_column(String(128), nullable=True)
    features: Mapped[bytes] = mapped_column(LargeBinary)
    feature_dim: Mapped[int] = mapped_column(Integer)
    feature_identity: Mapped[str] = mapped_column(String(256))
    split: Mapped[str] = mapped_column(String(8), default=Split.TRAIN.value)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    learned_version: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.version"), nullable=True
    )
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"), nullable=True)
    # Revision 0004: a tombstone (a forgotten example is never replayed, banked or evaluated)
    # and, for an example ``correct`` made from a kept recognition, that recognition's id.
    deleted_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    recognition_id: Mapped[str | None] = mapped_column(String(36), nullable=True, index=True)
    # Revision 0007: the teach (or correct) request that stored it, with the request's other
    # examples; forgetting that request forgets them together.
    teach_id: Mapped[str | None] = mapped_column(String(36), nullable=True, index=True)


class CategoryChange(Base):
    """A forget, rename or merge an admin asked for (revision 0004).

    The request's transaction changes the stored examples and categories and queues a learn
    job; the worker then applies every unapplied change, in ``id`` order, to the active head
    and records the version that did (``applied_version``). So a change is either wholly in
    the database or not at all, and the head catches up in one later commit.
    """

    __tablename__ = "category_changes"
    __table_args__ = (
        CheckConstraint(_in_check("kind", ChangeKind), name="kind"),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(String(24))
    category: Mapped[str] = mapped_column(String(CATEGORY_NAME_LENGTH))
    target: Mapped[str | None] = mapped_column(String(CATEGORY_NAME_LENGTH), nullable=True)
    example_ids: Mapped[list[str]] = mapped_column(JSON, default=list)
    purge: Mapped[bool] = mapped_column(Boolean, default=False)
    examples_affected: Mapped[int] = mapped_column(Integer, default=0)
    requested_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"), nullable=True)
    applied_version: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.version"), nullable=True, index=True
    )


class IdempotencyRecord(Base):
    """The stored response of a request made with an ``Idempotency-Key``.

    The key is unique per scope (composite primary key) so the same client key used for two
    different operations cannot replay the wrong response.
    """

    __tablename__ = "idempotency_records"

    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    scope: Mapped[str] = mapped_column(String(32), primary_key=True)
    request_sha256: Mapped[str] = mapped_column(String(64))
    response: Mapped[Any] = mapped_column(JSON)
    status_code: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Recognition(Base):
    """A recognition the service answered, kept so a client can correct it later."""

    __tablename__ = "recognitions"
    __table_args__ = (Index("ix_recognitions_created_at", "created_at"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    features: Mapped[bytes] = mapped_column(LargeBinary)
    feature_dim: Mapped[int] = mapped_column(Integer)
    feature_identity: Mapped[str] = mapped_column(String(256))
    views_png: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)
    label: Mapped[str] = mapped_column(String(CATEGORY_NAME_LENGTH))
    confidence: Mapped[float] = mapped_column(Double)
    model_version: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.version"), nullable=True
    )
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: The answer's ``known`` (revision 0004; NULL for recognitions stored before).
    known: Mapped[bool | None] = mapped_column(Boolean, nullable=True)


class WorkerHeartbeat(Base):
    """One row per running learning worker, refreshed every ``worker_heartbeat_s``.

    A worker deletes its row on a clean stop; a killed one leaves it behind, and its
    ``last_beat_at`` going stale is how the API side sees that no worker is alive. No foreign
    key to ``jobs``: the row is presence, not history, and must never block a job's fate.
    """

    __tablename__ = "worker_heartbeats"
    __table_args__ = (
        CheckConstraint(_in_check("state", WorkerState), name="state"),
        Index("ix_worker_heartbeats_last_beat_at", "last_beat_at"),
    )

    worker_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    state: Mapped[str] = mapped_column(String(16), default=WorkerState.IDLE.value)
    job_id: Mapped[str | None] = mapped_column(String(36), nullable=True)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_beat_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
