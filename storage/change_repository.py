"""The change log: forgets, renames and merges admins asked for (revision 0004).

A change is written in the same transaction that changes the examples and categories, with a
queued learn job; the worker applies unapplied changes to the head in ``id`` order and marks
them with the version that did. See :class:`storage.tables.CategoryChange`.
"""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from storage.errors import IntegrityViolation
from storage.example_repository import chunked
from storage.tables import CategoryChange, ChangeKind, utcnow


def add(
    session: Session,
    kind: str,
    category: str,
    *,
    requested_by: str,
    job_id: str | None,
    target: str | None = None,
    example_ids: Sequence[str] = (),
    purge: bool = False,
    examples_affected: int = 0,
) -> CategoryChange:
    """Record a change (flushed, so ``.id`` is set)."""
    if kind not in set(ChangeKind):
        raise IntegrityViolation(f"unknown change kind {kind!r}")
    change = CategoryChange(
        kind=ChangeKind(kind).value,
        category=category,
        target=target,
        example_ids=list(example_ids),
        purge=bool(purge),
        examples_affected=int(examples_affected),
        requested_by=requested_by,
        created_at=utcnow(),
        job_id=job_id,
    )
    session.add(change)
    session.flush()
    return change


def unapplied(session: Session) -> list[CategoryChange]:
    """Changes no version applies yet, oldest first."""
    return list(
        session.scalars(
            select(CategoryChange)
            .where(CategoryChange.applied_version.is_(None))
            .order_by(CategoryChange.id)
        )
    )


def mark_applied(session: Session, change_ids: Sequence[int], version: int) -> None:
    for chunk in chunked(list(change_ids)):
        session.execute(
            update(CategoryChange)
            .where(CategoryChange.id.in_(chunk), CategoryChange.applied_version.is_(None))
            .values(applied_version=version)
        )


def list_changes(session: Session, limit: int = 50) -> list[CategoryChange]:
    """Newest first."""
    return list(
        session.scalars(select(CategoryChange).order_by(CategoryChange.id.desc()).limit(limit))
    )


def applied_in(session: Session, version: int) -> list[CategoryChange]:
    return list(
        session.scalars(
            select(CategoryChange)
            .where(CategoryChange.applied_version == version)
            .order_by(CategoryChange.id)
        )
    )


def last_of(
    session: Session, kind: str, category: str, target: str | None = None
) -> CategoryChange | None:
    """The newest change of ``kind`` on ``category`` (to ``target``), for idempotent replays."""
    query = select(CategoryChange).where(
        CategoryChange.kind == kind, CategoryChange.category == category
    )
    if target is not None:
        query = query.where(CategoryChange.target == target)
    return session.scalars(query.order_by(CategoryChange.id.desc()).limit(1)).first()


def touching_examples(session: Session, example_ids: Sequence[str]) -> CategoryChange | None:
    """The newest forget_examples change that names every one of ``example_ids``."""
    wanted = set(example_ids)
    rows = session.scalars(
        select(CategoryChange)
        .where(CategoryChange.kind == ChangeKind.FORGET_EXAMPLES.value)
        .order_by(CategoryChange.id.desc())
        .limit(200)
    )
    for row in rows:
        if wanted <= set(row.example_ids):
            return row
    return None
