"""Recognitions the service answered, kept for corrections and audits."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np
import numpy.typing as npt
from sqlalchemy import delete, insert, select
from sqlalchemy.orm import Session, undefer

from storage.db import rowcount
from storage.errors import IntegrityViolation, NotFoundError
from storage.example_repository import chunked
from storage.features import check_feature_blob, stack_features
from storage.tables import Recognition, new_id, utcnow


def add(
    session: Session,
    *,
    features: bytes,
    feature_dim: int,
    feature_identity: str,
    label: str,
    confidence: float,
    model_version: int | None,
    views_png: bytes | None = None,
    created_at: datetime | None = None,
    recognition_id: str | None = None,
    known: bool | None = None,
) -> Recognition:
    """Store one recognition (flushed; ``.id`` is ``recognition_id`` or a fresh UUID4 string)."""
    check_feature_blob(features, feature_dim)
    recognition = Recognition(
        id=recognition_id or new_id(),
        features=features,
        feature_dim=feature_dim,
        feature_identity=feature_identity,
        label=label,
        confidence=float(confidence),
        model_version=model_version,
        views_png=views_png,
        created_at=created_at or utcnow(),
        known=known,
    )
    session.add(recognition)
    session.flush()
    return recognition


@dataclass(frozen=True)
class NewRecognition:
    """One row for :func:`add_many` (the arguments of :func:`add`)."""

    recognition_id: str
    features: bytes
    feature_dim: int
    feature_identity: str
    label: str
    confidence: float
    model_version: int | None
    views_png: bytes | None = None
    known: bool | None = None


def add_many(session: Session, rows: Sequence[NewRecognition]) -> None:
    """Store several recognitions in one INSERT (executemany), as :func:`add` would one by one.

    The write-behind store (service/runtime/recognition_log.py) writes what queued up meanwhile
    in one transaction; one statement for all of it costs less CPU per row than ORM objects flushed
    one at a time (0.27-0.30 vs 0.46-0.50 ms per row with 4 rows on SQLite:
    ``docs/bench/recognition_insert_cost.py``).
    """
    if not rows:
        return
    now = utcnow()
    values = []
    for row in rows:
        check_feature_blob(row.features, row.feature_dim)
        values.append(
            {
                "id": row.recognition_id,
                "features": row.features,
                "feature_dim": row.feature_dim,
                "feature_identity": row.feature_identity,
                "views_png": row.views_png,
                "label": row.label,
                "confidence": float(row.confidence),
                "model_version": row.model_version,
                "created_at": now,
                "known": row.known,
            }
        )
    session.execute(insert(Recognition), values)


def get(session: Session, recognition_id: str, *, with_views: bool = False) -> Recognition:
    """The recognition with this id; :class:`NotFoundError` if it does not exist (or was pruned).

    ``views_png`` is deferred and loaded with the row only when ``with_views=True``.
    """
    query = select(Recognition).where(Recognition.id == recognition_id)
    if with_views:
        query = query.options(undefer(Recognition.views_png))
    recognition = session.scalars(query).one_or_none()
    if recognition is None:
        raise NotFoundError(f"recognition {recognition_id} not found")
    return recognition


@dataclass(frozen=True, slots=True)
class RecognitionFeatures:
    """Stored features of recognitions: ``features[i]`` is what recognition ``ids[i]`` was
    answered from, embedded by the pipeline ``feature_identities[i]`` names."""

    ids: list[str]
    features: npt.NDArray[np.float32]
    feature_identities: list[str]


def load_features(session: Session, ids: Sequence[str]) -> RecognitionFeatures:
    """Features of the recognitions ``ids``, in the order of ``ids`` (duplicates once); an id
    not stored (dropped, pruned, never kept) has no row. Read only; blobs are fetched in chunks.
    Raises :class:`IntegrityViolation` if the rows found mix feature dims."""
    found: dict[str, tuple[bytes, int, str]] = {}
    unique_ids = list(dict.fromkeys(ids))
    for chunk in chunked(unique_ids):
        rows = session.execute(
            select(
                Recognition.id,
                Recognition.features,
                Recognition.feature_dim,
                Recognition.feature_identity,
            ).where(Recognition.id.in_(chunk))
        ).all()
        for recognition_id, blob, dim, identity in rows:
            found[recognition_id] = (blob, dim, identity)
    ordered = [i for i in unique_ids if i in found]
    dims = {found[i][1] for i in ordered}
    if len(dims) > 1:
        raise IntegrityViolation(f"the recognitions mix feature dims {sorted(dims)}")
    features = (
        stack_features([found[i][0] for i in ordered], dims.pop())
        if ordered
        else np.empty((0, 0), dtype=np.float32)
    )
    return RecognitionFeatures(ordered, features, [found[i][2] for i in ordered])


def prune(
    session: Session, older_than: timedelta, keep_last: int, *, now: datetime | None = None
) -> int:
    """Delete recognitions older than ``older_than``, always keeping the newest ``keep_last``.

    Returns how many rows were deleted.
    """
    if keep_last < 0:
        raise IntegrityViolation(f"keep_last must be >= 0, got {keep_last}")
    cutoff = (now or utcnow()) - older_than
    newest = (
        select(Recognition.id)
        .order_by(Recognition.created_at.desc(), Recognition.id.desc())
        .limit(keep_last)
    )
    statement = delete(Recognition).where(Recognition.created_at < cutoff)
    if keep_last > 0:
        # Wrapped in a derived table: PostgreSQL and SQLite both accept LIMIT there.
        statement = statement.where(Recognition.id.not_in(select(newest.subquery().c.id)))
    result = session.execute(statement.execution_options(synchronize_session=False))
    return rowcount(result)


@dataclass(frozen=True, slots=True)
class RecognitionSummary:
    id: str
    label: str
    confidence: float
    known: bool | None
    model_version: int | None
    created_at: datetime
    has_views: bool


def list_recent(session: Session, limit: int = 50) -> list[RecognitionSummary]:
    """The newest recognitions, without features or views."""
    rows = session.execute(
        select(
            Recognition.id,
            Recognition.label,
            Recognition.confidence,
            Recognition.known,
            Recognition.model_version,
            Recognition.created_at,
            Recognition.views_png.is_not(None).label("has_views"),
        )
        .order_by(Recognition.created_at.desc(), Recognition.id.desc())
        .limit(limit)
    ).all()
    return [
        RecognitionSummary(
            id=r.id,
            label=r.label,
            confidence=float(r.confidence),
            known=r.known,
            model_version=r.model_version,
            created_at=r.created_at,
            has_views=bool(r.has_views),
        )
        for r in rows
    ]
