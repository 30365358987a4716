"""Model versions (immutable learned heads) and the pointer to the active one."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, defer, undefer

from storage.errors import NotFoundError, PrunedVersionError
from storage.tables import ActiveVersion, Decision, ModelVersion, utcnow

#: The only row of ``active_version``.
ACTIVE_ROW_ID = 1


@dataclass(frozen=True, slots=True)
class ActivePointer:
    """Which version the service recognises with, since when and who switched it."""

    version: int
    updated_at: datetime
    updated_by: str


def add_version(
    session: Session,
    head: bytes,
    *,
    backbone_identity: str,
    categories: Sequence[str],
    hidden_sizes: Sequence[int],
    params: int,
    parent_version: int | None = None,
    validation_accuracy: float | None = None,
    report: dict[str, Any] | None = None,
    job_id: str | None = None,
    novelty: bytes | None = None,
    novelty_summary: dict[str, Any] | None = None,
    decision: str | None = None,
    decision_reason: str | None = None,
    evaluation: dict[str, Any] | None = None,
    requested_by: str | None = None,
) -> ModelVersion:
    """Store a new head and its metadata; flushes so ``.version`` is assigned.

    ``categories`` is the head's output order. ``head_sha256`` is computed here so it always
    describes the stored bytes. Raises :class:`NotFoundError` if ``parent_version`` is unknown.
    """
    if parent_version is not None:
        _require_version(session, parent_version)
    model = ModelVersion(
        parent_version=parent_version,
        head=bytes(head),
        head_sha256=hashlib.sha256(head).hexdigest(),
        backbone_identity=backbone_identity,
        categories=list(categories),
        hidden_sizes=[int(size) for size in hidden_sizes],
        params=int(params),
        validation_accuracy=validation_accuracy,
        report=dict(report or {}),
        job_id=job_id,
        created_at=utcnow(),
        novelty=None if novelty is None else bytes(novelty),
        novelty_sha256=None if novelty is None else hashlib.sha256(novelty).hexdigest(),
        novelty_summary=None if novelty_summary is None else dict(novelty_summary),
        decision=None if decision is None else Decision(decision).value,
        decision_reason=decision_reason,
        evaluation=None if evaluation is None else dict(evaluation),
        requested_by=requested_by,
    )
    session.add(model)
    session.flush()
    return model


def _require_version(session: Session, version: int) -> None:
    found = session.scalar(select(ModelVersion.version).where(ModelVersion.version == version))
    if found is None:
        raise NotFoundError(f"model version {version} not found")


def get_version(session: Session, version: int, *, with_head: bool = True) -> ModelVersion:
    """The model version ``version``; its head bytes are loaded unless ``with_head=False``.

    Raises :class:`NotFoundError` if it does not exist.
    """
    options = (
        (undefer(ModelVersion.head), undefer(ModelVersion.novelty))
        if with_head
        else (defer(ModelVersion.head, raiseload=True), defer(ModelVersion.novelty, raiseload=True))
    )
    model = session.scalars(
        select(ModelVersion).where(ModelVersion.version == version).options(*options)
    ).one_or_none()
    if model is None:
        raise NotFoundError(f"model version {version} not found")
    return model


def list_versions(session: Session, limit: int = 50, offset: int = 0) -> list[ModelVersion]:
    """Versions newest first, without their head blobs (touching ``.head`` raises)."""
    return list(
        session.scalars(
            select(ModelVersion)
            .options(defer(ModelVersion.head, raiseload=True))
            .order_by(ModelVersion.version.desc())
            .limit(limit)
            .offset(offset)
        )
    )


def count_versions(session: Session) -> int:
    """How many model versions exist (for paging)."""
    return int(session.scalar(select(func.count(ModelVersion.version))) or 0)


def latest_version(session: Session) -> int | None:
    """The highest version number, or ``None`` before the first head is stored."""
    return session.scalar(select(func.max(ModelVersion.version)))


def get_active(session: Session, *, lock: bool = False) -> ActivePointer | None:
    """The active version pointer, or ``None`` if no version was ever activated.

    ``lock=True`` holds the pointer's row until the transaction ends (``FOR UPDATE`` on
    PostgreSQL; SQLite's write transaction already excludes other writers), for a caller that
    moves the pointer only if it still points where it did.
    """
    query = select(ActiveVersion.version, ActiveVersion.updated_at, ActiveVersion.updated_by).where(
        ActiveVersion.id == ACTIVE_ROW_ID
    )
    if lock:
        query = query.with_for_update()
    row = session.execute(query).one_or_none()
    if row is None:
        return None
    return ActivePointer(version=row.version, updated_at=row.updated_at, updated_by=row.updated_by)


def set_active(
    session: Session, version: int, by: str, *, now: datetime | None = None
) -> ActivePointer:
    """Point the service at ``version`` (activate or roll back); ``by`` says who asked.

    One atomic upsert on the singleton row, so concurrent switches never create two rows and
    the last committed switch wins. Raises :class:`NotFoundError` for an unknown version.
    """
    _require_version(session, version)
    when = now or utcnow()
    values = {"id": ACTIVE_ROW_ID, "version": version, "updated_at": when, "updated_by": by}
    insert = pg_insert if session.get_bind().dialect.name == "postgresql" else sqlite_insert
    statement = insert(ActiveVersion).values(**values)
    statement = statement.on_conflict_do_update(
        index_elements=[ActiveVersion.id],
        set_={"version": version, "updated_at": when, "updated_by": by},
    )
    session.execute(statement)
    return ActivePointer(version=version, updated_at=when, updated_by=by)


def set_decision(session: Session, version: int, decision: str, reason: str) -> None:
    """Record what became of a version (promoted by an admin, discarded): its head stays."""
    row = session.get(ModelVersion, version)
    if row is None:
        raise NotFoundError(f"model version {version} not found")
    row.decision = Decision(decision).value
    row.decision_reason = reason
    session.flush()


def count_by_decision(session: Session) -> dict[str, int]:
    """Versions per decision (every :class:`Decision` a key; versions before 0004 count as
    promoted, as the migration back-filled them)."""
    counts = {d.value: 0 for d in Decision}
    rows = session.execute(
        select(ModelVersion.decision, func.count()).group_by(ModelVersion.decision)
    ).all()
    for decision, n in rows:
        if decision is not None:
            counts[str(decision)] = int(n)
    return counts


def set_pinned(session: Session, version: int, pinned: bool) -> ModelVersion:
    """Pin (keep its weights whatever the retention policy says) or unpin ``version``.

    Pinning a version whose weights were already pruned cannot bring them back: it raises
    :class:`PrunedVersionError`. Raises :class:`NotFoundError` for an unknown version."""
    row = session.scalars(
        select(ModelVersion)
        .where(ModelVersion.version == version)
        .options(defer(ModelVersion.head, raiseload=True), defer(ModelVersion.novelty))
    ).one_or_none()
    if row is None:
        raise NotFoundError(f"model version {version} not found")
    if pinned and row.pruned_at is not None:
        raise PrunedVersionError(version, row.pruned_at)
    row.pinned = pinned
    session.flush()
    return row


def prune_weights(session: Session, keep_newest: int) -> list[int]:
    """The retention policy: empty the head and novelty blobs of every version except the
    newest ``keep_newest``, the active one, the pinned ones and those waiting for an admin
    (held, candidate). Their rows stay (categories, report, evaluation, digests: the history)
    and ``pruned_at`` records when. ``keep_newest=0`` keeps every version. Returns the versions
    pruned now, oldest first.

    A Core ``UPDATE``: the ORM guard against rewriting a head (``_refuse_head_change``) is for
    edits that would falsify a rollback target; this removes the target, and says so."""
    if keep_newest <= 0:
        return []
    newest = select(ModelVersion.version).order_by(ModelVersion.version.desc()).limit(keep_newest)
    kept = set(session.scalars(newest))
    active = get_active(session)
    if active is not None:
        kept.add(active.version)
    waiting = [Decision.HELD.value, Decision.CANDIDATE.value]
    # Sorted here, not by ORDER BY: without it SQLite answers from ix_model_versions_retention
    # alone instead of scanning rows whose blobs come before these columns (revision 0006).
    doomed = sorted(
        session.scalars(
            select(ModelVersion.version).where(
                ModelVersion.pruned_at.is_(None),
                ModelVersion.pinned.is_(False),
                ModelVersion.decision.is_(None) | ModelVersion.decision.not_in(waiting),
                ModelVersion.version.not_in(kept),
            )
        )
    )
    if doomed:
        session.execute(
            update(ModelVersion)
            .where(ModelVersion.version.in_(doomed))
            .values(head=b"", novelty=None, pruned_at=utcnow())
            .execution_options(synchronize_session=False)
        )
    return doomed


def newest_unpromoted(session: Session) -> tuple[int, str] | None:
    """(version, decision) of the newest held or candidate version above the active one."""
    active = get_active(session)
    query = select(ModelVersion.version, ModelVersion.decision).where(
        ModelVersion.decision.in_([Decision.HELD.value, Decision.CANDIDATE.value])
    )
    if active is not None:
        query = query.where(ModelVersion.version > active.version)
    row = session.execute(query.order_by(ModelVersion.version.desc()).limit(1)).first()
    return None if row is None else (int(row.version), str(row.decision))


def version_identity(session: Session, version: int) -> str | None:
    """The feature identity ``version``'s head reads (None: no such version); no blobs."""
    return session.scalar(
        select(ModelVersion.backbone_identity).where(ModelVersion.version == version)
    )


def newest_of_identity(session: Session, identity: str, *, above: int) -> ModelVersion | None:
    """The newest version above ``above`` whose head reads features of ``identity`` (no blobs)."""
    return session.scalars(
        select(ModelVersion)
        .options(
            defer(ModelVersion.head, raiseload=True), defer(ModelVersion.novelty, raiseload=True)
        )
        .where(ModelVersion.backbone_identity == identity, ModelVersion.version > above)
        .order_by(ModelVersion.version.desc())
        .limit(1)
    ).first()


@dataclass(frozen=True)
class BlobSizes:
    """Bytes one version's weights take, and all versions' together (benchmarks, ops)."""

    head_bytes: int
    novelty_bytes: int
    versions: int
    all_blob_bytes: int


def blob_sizes(session: Session, version: int) -> BlobSizes:
    """Sizes of ``version``'s head and novelty blobs and of every version's blobs (pruned
    versions count zero). Raises :class:`NotFoundError` for an unknown version."""
    novelty = func.coalesce(func.length(ModelVersion.novelty), 0)
    row = session.execute(
        select(func.length(ModelVersion.head), novelty).where(ModelVersion.version == version)
    ).first()
    if row is None:
        raise NotFoundError(f"model version {version} not found")
    count, total = session.execute(
        select(
            func.count(),
            func.coalesce(func.sum(func.coalesce(func.length(ModelVersion.head), 0) + novelty), 0),
        ).select_from(ModelVersion)
    ).one()
    return BlobSizes(int(row[0] or 0), int(row[1]), int(count), int(total))
