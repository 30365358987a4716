"""Categories: the labels clients teach."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import and_, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from storage.errors import IntegrityViolation
from storage.tables import CATEGORY_NAME_LENGTH, Category, Example, utcnow


@dataclass(frozen=True, slots=True)
class CategorySummary:
    """A category with how many examples it holds (all feature identities together)."""

    name: str
    example_count: int
    first_taught_at: datetime | None
    created_at: datetime


def _check_name(name: str) -> None:
    if not name or len(name) > CATEGORY_NAME_LENGTH:
        raise IntegrityViolation(
            f"category name must be 1..{CATEGORY_NAME_LENGTH} characters: {name!r}"
        )


def get_by_name(session: Session, name: str) -> Category | None:
    """The category called ``name``, or ``None``."""
    return session.scalars(select(Category).where(Category.name == name)).one_or_none()


#: Key of the PostgreSQL advisory lock that serialises the creation of new categories
#: (an arbitrary constant: "catnames" in ASCII).
NEW_NAME_LOCK_KEY = 0x636174_6E616D6573


def lock_new_names(session: Session) -> None:
    """Serialise transactions that may create a category until they end.

    A new label is compared with every existing one (look-alikes,
    service/runtime/labels.py) before it is inserted; two transactions doing that at once
    could each miss the other's insert. On SQLite the write lock (BEGIN IMMEDIATE) already
    serialises them; on PostgreSQL this takes a transaction-scoped advisory lock,
    released at commit or rollback.
    """
    if session.get_bind().dialect.name == "postgresql":
        session.execute(select(func.pg_advisory_xact_lock(NEW_NAME_LOCK_KEY)))


def list_names(session: Session) -> list[str]:
    """Every live category's name, in creation order."""
    return list(
        session.scalars(
            select(Category.name).where(Category.deleted_at.is_(None)).order_by(Category.id)
        )
    )


def forget(session: Session, category: Category) -> None:
    """Tombstone a category and free its name: it becomes ``~<id>~<name>``, which no label
    can be (labels start with a letter or digit), so teaching the name again starts afresh."""
    category.deleted_at = utcnow()
    category.name = f"~{category.id}~{category.name}"[:CATEGORY_NAME_LENGTH]
    session.flush()


def rename(session: Session, category: Category, new_name: str) -> None:
    """Give a live category a new name (unique: the caller checked it is free)."""
    _check_name(new_name)
    category.name = new_name
    session.flush()


def get_or_create(session: Session, name: str) -> Category:
    """The category called ``name``, created (and flushed) if it does not exist yet.

    Two transactions creating the same new name at once both succeed: the loser's INSERT hits
    the unique constraint inside a SAVEPOINT and it reads the winner's row instead.
    """
    _check_name(name)
    existing = get_by_name(session, name)
    if existing is not None:
        return existing
    category = Category(name=name)
    try:
        with session.begin_nested():
            session.add(category)
    except IntegrityError:
        winner = get_by_name(session, name)
        if winner is None:
            raise
        return winner
    return category


def list_with_counts(session: Session) -> list[CategorySummary]:
    """Every category with its example count, ordered by name, in one query."""
    count = func.count(Example.id)
    rows = session.execute(
        select(Category.name, count, Category.first_taught_at, Category.created_at)
        .outerjoin(Example, and_(Example.category_id == Category.id, Example.deleted_at.is_(None)))
        .where(Category.deleted_at.is_(None))
        .group_by(Category.id, Category.name, Category.first_taught_at, Category.created_at)
        .order_by(Category.name)
    ).all()
    return [
        CategorySummary(
            name=name, example_count=int(n), first_taught_at=first_taught_at, created_at=created
        )
        for name, n, first_taught_at, created in rows
    ]


def ids_with_examples(session: Session) -> set[int]:
    """Ids of live categories that hold at least one live example."""
    return set(
        session.scalars(
            select(Category.id)
            .join(Example, Example.category_id == Category.id)
            .where(Category.deleted_at.is_(None), Example.deleted_at.is_(None))
            .distinct()
        )
    )


def forgotten_ids(session: Session, name: str) -> list[int]:
    """Ids of the forgotten categories once called ``name`` (see :func:`forget`)."""
    rows = session.execute(
        select(Category.id, Category.name).where(Category.deleted_at.is_not(None))
    ).all()
    return [i for i, n in rows if n == f"~{i}~{name}"[:CATEGORY_NAME_LENGTH]]
