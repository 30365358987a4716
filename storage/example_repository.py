"""Examples: taught views and their features, grouped by category and feature identity.

Feature identity names the backbone + preprocessing that produced a blob; features of two
identities are never mixed in one result.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
from sqlalchemy import Select, case, delete, func, select, update
from sqlalchemy.orm import Session

from storage.db import rowcount
from storage.errors import IntegrityViolation, NotFoundError
from storage.features import check_feature_blob, stack_features
from storage.tables import Category, Example, ExampleSource, Split, utcnow

#: Most ids bound into one ``IN (...)`` clause: SQLite allows 32766 variables, but short
#: statements keep memory per round trip bounded and plan caching effective on both engines.
IN_CLAUSE_CHUNK = 500

_T = TypeVar("_T")

#: Not forgotten (revision 0004): a tombstoned example is never replayed, pending, banked,
#: evaluated on or re-embedded.
_LIVE = Example.deleted_at.is_(None)


#: What a re-embed reads of an example: its id, category, kept views and feature identity.
_REEMBED_COLUMNS = (
    Example.id,
    Category.name,
    Example.views,
    Example.views_media_type,
    Example.feature_identity,
)


def chunked(items: Sequence[_T], size: int = IN_CLAUSE_CHUNK) -> Iterator[Sequence[_T]]:
    """Yield consecutive slices of ``items`` of at most ``size`` elements."""
    for start in range(0, len(items), size):
        yield items[start : start + size]


@dataclass(frozen=True, slots=True)
class NewExample:
    """One example to store; ``features`` are float32 little-endian bytes of ``feature_dim``."""

    features: bytes
    feature_dim: int
    feature_identity: str
    source: str = ExampleSource.TEACH.value
    split: str = Split.TRAIN.value
    views: bytes | None = None
    views_media_type: str | None = None
    idempotency_key: str | None = None
    job_id: str | None = None
    recognition_id: str | None = None
    teach_id: str | None = None


@dataclass(frozen=True, slots=True)
class PendingExamples:
    """Examples not yet learned: ``ids[c][i]`` is the example behind row ``features[c][i]``."""

    ids: dict[str, list[str]]
    features: dict[str, npt.NDArray[np.float32]]

    @property
    def all_ids(self) -> list[str]:
        """Every pending id, category by category."""
        return [example_id for ids in self.ids.values() for example_id in ids]


@dataclass(frozen=True, slots=True)
class ReembedItem:
    """What re-embedding one example needs: its stored views and category."""

    id: str
    category: str
    views: bytes
    views_media_type: str | None
    feature_identity: str


def _validate(row: NewExample) -> None:
    check_feature_blob(row.features, row.feature_dim)
    if row.source not in set(ExampleSource):
        raise IntegrityViolation(f"unknown example source {row.source!r}")
    if row.split not in set(Split):
        raise IntegrityViolation(f"unknown split {row.split!r}")


def add_examples(session: Session, category: Category, rows: Iterable[NewExample]) -> list[Example]:
    """Store ``rows`` under ``category`` and flush; sets ``first_taught_at`` on the first one."""
    now = utcnow()
    examples = []
    for row in rows:
        _validate(row)
        examples.append(
            Example(
                category_id=category.id,
                source=ExampleSource(row.source).value,
                views=row.views,
                views_media_type=row.views_media_type,
                features=row.features,
                feature_dim=row.feature_dim,
                feature_identity=row.feature_identity,
                split=Split(row.split).value,
                idempotency_key=row.idempotency_key,
                job_id=row.job_id,
                recognition_id=row.recognition_id,
                teach_id=row.teach_id,
                created_at=now,
            )
        )
    if examples and category.first_taught_at is None:
        category.first_taught_at = now
    session.add_all(examples)
    session.flush()
    return examples


def get_example(session: Session, example_id: str) -> Example:
    """The example with this id; :class:`NotFoundError` if there is none."""
    example = session.get(Example, example_id)
    if example is None:
        raise NotFoundError(f"example {example_id} not found")
    return example


def counts_by_category(
    session: Session,
    feature_identity: str,
    *,
    learned_only: bool = False,
    split: str | None = None,
) -> dict[str, int]:
    """Number of examples per category name for one feature identity (absent means zero).

    ``learned_only`` counts only examples a model version has learned; ``split`` only that split.
    """
    query = (
        select(Category.name, func.count(Example.id))
        .join(Example, Example.category_id == Category.id)
        .where(Example.feature_identity == feature_identity, _LIVE)
        .group_by(Category.name)
    )
    if learned_only:
        query = query.where(Example.learned_version.is_not(None))
    if split is not None:
        query = query.where(Example.split == split)
    return {name: int(n) for name, n in session.execute(query).all()}


def example_ids_by_category(
    session: Session,
    feature_identity: str,
    category_names: Collection[str] | None = None,
    *,
    learned_only: bool = False,
    split: str | None = None,
) -> dict[str, list[str]]:
    """Example ids per category name, each list sorted by id (a deterministic order).

    Only ids travel here, never blobs, so this stays small even for large collections.
    ``category_names`` restricts to those categories; ``learned_only`` and ``split`` filter as in
    :func:`counts_by_category`.
    """
    query = (
        select(Category.name, Example.id)
        .join(Example, Example.category_id == Category.id)
        .where(Example.feature_identity == feature_identity, _LIVE)
        .order_by(Category.name, Example.id)
    )
    if category_names is not None:
        names = sorted(set(category_names))
        if not names:
            return {}
        query = query.where(Category.name.in_(names))
    if learned_only:
        query = query.where(Example.learned_version.is_not(None))
    if split is not None:
        query = query.where(Example.split == split)
    result: dict[str, list[str]] = defaultdict(list)
    for name, example_id in session.execute(query).all():
        result[name].append(example_id)
    # Sorted in Python, not by the database collation, so the order is the same on every engine.
    return {name: sorted(ids) for name, ids in result.items()}


def load_features(session: Session, ids: Sequence[str]) -> dict[str, npt.NDArray[np.float32]]:
    """Features of ``ids`` as one ``(n, dim)`` float32 array per category name.

    Rows keep the order of ``ids``; unknown ids are ignored. Blobs are fetched in chunks of
    :data:`IN_CLAUSE_CHUNK` ids. Raises :class:`IntegrityViolation` if one category mixes dims.
    """
    return {name: rows.features for name, rows in load_rows(session, ids).items()}


@dataclass(frozen=True, slots=True)
class FeatureRows:
    """One category's loaded rows: ``features[i]`` is the example ``ids[i]``."""

    ids: list[str]
    features: npt.NDArray[np.float32]


def load_rows(session: Session, ids: Sequence[str]) -> dict[str, FeatureRows]:
    """As :func:`load_features`, with the id of every row (an id not found has no row)."""
    blobs: dict[str, dict[str, tuple[bytes, int]]] = defaultdict(dict)
    unique_ids = list(dict.fromkeys(ids))
    for chunk in chunked(unique_ids):
        rows = session.execute(
            select(Example.id, Category.name, Example.features, Example.feature_dim)
            .join(Category, Category.id == Example.category_id)
            .where(Example.id.in_(chunk))
        ).all()
        for example_id, name, features, dim in rows:
            blobs[name][example_id] = (features, dim)
    position = {example_id: i for i, example_id in enumerate(unique_ids)}
    return {name: _stack(name, by_id, position) for name, by_id in blobs.items()}


def _stack(name: str, by_id: dict[str, tuple[bytes, int]], position: dict[str, int]) -> FeatureRows:
    ordered = sorted(by_id, key=position.__getitem__)
    dims = {by_id[example_id][1] for example_id in ordered}
    if len(dims) != 1:
        raise IntegrityViolation(f"category {name!r} mixes feature dims {sorted(dims)}")
    features = stack_features([by_id[example_id][0] for example_id in ordered], dims.pop())
    return FeatureRows(ordered, features)


def pending_examples(
    session: Session, feature_identity: str, *, split: str | None = None
) -> PendingExamples:
    """Examples of ``feature_identity`` that no model version has learned yet.

    ``split`` restricts to ``"train"`` or ``"val"`` examples; ``None`` returns both.
    """
    query = (
        select(Category.name, Example.id)
        .join(Example, Example.category_id == Category.id)
        .where(
            Example.feature_identity == feature_identity,
            Example.learned_version.is_(None),
            _LIVE,
        )
        .order_by(Category.name, Example.id)
    )
    if split is not None:
        query = query.where(Example.split == split)
    ids: dict[str, list[str]] = defaultdict(list)
    for name, example_id in session.execute(query).all():
        ids[name].append(example_id)
    flat = [example_id for name in ids for example_id in ids[name]]
    return PendingExamples(ids=dict(ids), features=load_features(session, flat))


def mark_learned(
    session: Session, example_ids: Sequence[str], version: int, *, job_id: str | None = None
) -> int:
    """Record ``version`` as the first model that learned these examples; returns rows changed.

    Examples already marked keep their earlier version (it is the *first* version that
    included them). ``job_id``, when given, records the job that actually learned them.
    """
    values: dict[str, object] = {"learned_version": version}
    if job_id is not None:
        values["job_id"] = job_id
    changed = 0
    for chunk in chunked(list(dict.fromkeys(example_ids))):
        result = session.execute(
            update(Example)
            .where(Example.id.in_(chunk), Example.learned_version.is_(None))
            .values(**values)
        )
        changed += rowcount(result)
    return changed


def examples_for_reembed(
    session: Session, target_identity: str, batch: int, *, after_id: str | None = None
) -> list[ReembedItem]:
    """Up to ``batch`` examples whose features are not of ``target_identity`` and that kept views.

    Ordered by id; pass the last id seen as ``after_id`` to page on (an example that fails to
    re-embed is then not handed out again in the same pass).
    """
    query = (
        select(*_REEMBED_COLUMNS)
        .join(Category, Category.id == Example.category_id)
        .where(Example.feature_identity != target_identity, Example.views.is_not(None), _LIVE)
        .order_by(Example.id)
        .limit(batch)
    )
    if after_id is not None:
        query = query.where(Example.id > after_id)
    items = []
    for example_id, name, views, media_type, identity in session.execute(query).all():
        if views is None:  # excluded by the WHERE clause; narrows the type for mypy
            continue
        items.append(
            ReembedItem(
                id=example_id,
                category=name,
                views=views,
                views_media_type=media_type,
                feature_identity=identity,
            )
        )
    return items


@dataclass(frozen=True, slots=True)
class IdentityCount:
    """Live examples stored under one feature identity: with and without kept original views."""

    identity: str
    with_views: int
    without_views: int

    @property
    def total(self) -> int:
        return self.with_views + self.without_views


def identity_counts(session: Session) -> list[IdentityCount]:
    """Live examples per feature identity (one grouped read of the covering index and views)."""
    kept = func.sum(case((Example.views.is_not(None), 1), else_=0))
    rows = session.execute(
        select(Example.feature_identity, kept, func.count())
        .where(_LIVE)
        .group_by(Example.feature_identity)
        .order_by(Example.feature_identity)
    ).all()
    return [IdentityCount(str(i), int(k or 0), int(n) - int(k or 0)) for i, k, n in rows]


def stored_views(session: Session, ids: Sequence[str]) -> list[ReembedItem]:
    """The kept views of the live examples ``ids`` that kept them, ordered by id."""
    items: list[ReembedItem] = []
    for part in chunked(sorted(ids)):
        rows = session.execute(
            select(*_REEMBED_COLUMNS)
            .join(Category, Category.id == Example.category_id)
            .where(Example.id.in_(part), Example.views.is_not(None), _LIVE)
            .order_by(Example.id)
        ).all()
        items.extend(
            ReembedItem(
                id=example_id,
                category=name,
                views=views,
                views_media_type=media_type,
                feature_identity=identity,
            )
            for example_id, name, views, media_type, identity in rows
            if views is not None
        )
    return items


def update_features(
    session: Session,
    example_id: str,
    features: bytes,
    dim: int,
    identity: str,
    *,
    reset_learned: bool = False,
) -> None:
    """Replace an example's features (after re-embedding with another backbone).

    ``reset_learned=True`` also clears ``learned_version`` so the next learn job treats the
    example as new. Raises :class:`NotFoundError` for an unknown id.
    """
    check_feature_blob(features, dim)
    values: dict[str, object] = {
        "features": features,
        "feature_dim": dim,
        "feature_identity": identity,
    }
    if reset_learned:
        values["learned_version"] = None
    result = session.execute(update(Example).where(Example.id == example_id).values(**values))
    if rowcount(result) == 0:
        raise NotFoundError(f"example {example_id} not found")


# ------------------------------------------------------------------------ undo, held out
@dataclass(frozen=True, slots=True)
class ExampleSummary:
    """An example as a category's list shows it (no blobs)."""

    id: str
    category: str
    source: str
    split: str
    created_at: datetime
    learned_version: int | None
    recognition_id: str | None
    has_views: bool
    deleted: bool
    teach_id: str | None = None


def _summaries(session: Session, query: Select[Any]) -> list[ExampleSummary]:
    return [
        ExampleSummary(
            id=r.id,
            category=r.name,
            source=r.source,
            split=r.split,
            created_at=r.created_at,
            learned_version=r.learned_version,
            recognition_id=r.recognition_id,
            has_views=bool(r.has_views),
            deleted=r.deleted_at is not None,
            teach_id=r.teach_id,
        )
        for r in session.execute(query).all()
    ]


def _summary_query() -> Select[Any]:
    query: Select[Any] = select(  # type: ignore[assignment]
        Example.id,
        Category.name,
        Example.source,
        Example.split,
        Example.created_at,
        Example.learned_version,
        Example.recognition_id,
        Example.views.is_not(None).label("has_views"),
        Example.deleted_at,
        Example.teach_id,
    ).join(Category, Category.id == Example.category_id)
    return query


def list_for_category(
    session: Session, category_id: int, *, limit: int = 50, offset: int = 0
) -> tuple[int, list[ExampleSummary]]:
    """(live examples of the category, a page of them newest first)."""
    where = (Example.category_id == category_id, _LIVE)
    total = int(session.scalar(select(func.count(Example.id)).where(*where)) or 0)
    query = (
        _summary_query()
        .where(*where)
        .order_by(Example.created_at.desc(), Example.id.desc())
        .limit(limit)
        .offset(offset)
    )
    return total, _summaries(session, query)


def summaries(session: Session, example_ids: Sequence[str]) -> list[ExampleSummary]:
    """These examples (tombstoned ones too), in no particular order; unknown ids are absent."""
    out: list[ExampleSummary] = []
    for chunk in chunked(list(dict.fromkeys(example_ids))):
        out.extend(_summaries(session, _summary_query().where(Example.id.in_(chunk))))
    return out


def ids_by_recognition(
    session: Session, recognition_id: str, *, live_only: bool = True
) -> list[str]:
    """Examples a ``correct`` stored from this recognition (tombstoned too unless
    ``live_only``)."""
    query = select(Example.id).where(Example.recognition_id == recognition_id)
    return sorted(session.scalars(query.where(_LIVE) if live_only else query))


def ids_by_teach(session: Session, teach_id: str, *, live_only: bool = True) -> list[str]:
    """Examples one teach (or correct) request stored (tombstoned too unless ``live_only``)."""
    query = select(Example.id).where(Example.teach_id == teach_id)
    return sorted(session.scalars(query.where(_LIVE) if live_only else query))


@dataclass(frozen=True, slots=True)
class LearningState:
    """Where a category's live training examples stand with learning."""

    pending: int  # not learned by any version yet: the next learn job takes them
    last_learned_version: int | None  # the newest version that learned one of them


def learning_states(session: Session) -> dict[str, LearningState]:
    """Per live category name: its pending training examples and the newest version that
    learned any (categories without a live training example are absent)."""
    pending = func.count(case((Example.learned_version.is_(None), Example.id)))
    rows = session.execute(
        select(Category.name, pending, func.max(Example.learned_version))
        .join(Example, Example.category_id == Category.id)
        .where(Category.deleted_at.is_(None), _LIVE, Example.split == Split.TRAIN.value)
        .group_by(Category.name)
    ).all()
    return {name: LearningState(int(n), last) for name, n, last in rows}


def requeue_for_learning(session: Session, category_id: int) -> int:
    """Mark a category's live training examples as not learned yet, so the next learn job
    learns them into a new version (a category the active version lacks after a rollback).
    Returns how many were learned before."""
    result = session.execute(
        update(Example)
        .where(
            Example.category_id == category_id,
            _LIVE,
            Example.split == Split.TRAIN.value,
            Example.learned_version.is_not(None),
        )
        .values(learned_version=None, job_id=None)
        .execution_options(synchronize_session=False)
    )
    return rowcount(result)


def live_count(session: Session, category_id: int) -> int:
    """Live examples of a category, any split and feature identity."""
    return int(
        session.scalar(
            select(func.count(Example.id)).where(Example.category_id == category_id, _LIVE)
        )
        or 0
    )


def live_ids(session: Session, category_id: int, *, live_only: bool = True) -> list[str]:
    """A category's examples (tombstoned too unless ``live_only``)."""
    query = select(Example.id).where(Example.category_id == category_id)
    return sorted(session.scalars(query.where(_LIVE) if live_only else query))


def forget(session: Session, example_ids: Sequence[str], *, purge: bool) -> int:
    """Tombstone (or, with ``purge``, delete outright) these examples; returns rows changed.

    A purge removes the row with its views and features: nothing of it stays in the database
    (heads learned from it are model history and keep their weights).
    """
    changed = 0
    for chunk in chunked(list(dict.fromkeys(example_ids))):
        if purge:
            result = session.execute(
                delete(Example)
                .where(Example.id.in_(chunk))
                .execution_options(synchronize_session=False)
            )
        else:
            result = session.execute(
                update(Example)
                .where(Example.id.in_(chunk), _LIVE)
                .values(deleted_at=utcnow())
                .execution_options(synchronize_session=False)
            )
        changed += rowcount(result)
    return changed


def move_to_category(session: Session, from_category_id: int, to_category_id: int) -> int:
    """Merge: re-label every live example of one category as another's, to be learned anew
    (``learned_version`` cleared: for the target category they are new examples)."""
    result = session.execute(
        update(Example)
        .where(Example.category_id == from_category_id, _LIVE)
        .values(category_id=to_category_id, learned_version=None)
        .execution_options(synchronize_session=False)
    )
    return rowcount(result)


def views_of(session: Session, example_id: str) -> tuple[bytes | None, str | None]:
    """A live example's kept originals and their media type; NotFoundError if none is live."""
    row = session.execute(
        select(Example.views, Example.views_media_type).where(Example.id == example_id, _LIVE)
    ).one_or_none()
    if row is None:
        raise NotFoundError(f"example {example_id} not found")
    return row.views, row.views_media_type


def held_out_features(
    session: Session, feature_identity: str, *, per_category: int
) -> dict[str, npt.NDArray[np.float32]]:
    """Live held-out (``val``) rows per category, the newest ``per_category`` of each."""
    ids = held_out_ids(session, feature_identity, per_category=per_category)
    return load_features(session, [i for name in sorted(ids) for i in ids[name]])


def held_out_ids(
    session: Session, feature_identity: str, *, per_category: int
) -> dict[str, list[str]]:
    """The ids :func:`held_out_features` loads, per category (for a caller that caches rows)."""
    ids = example_ids_by_category(session, feature_identity, split=Split.VAL.value)
    return {name: ids[name][-per_category:] for name in sorted(ids)}


def assign_job(session: Session, example_ids: Sequence[str], job_id: str) -> None:
    """Record which job learned these (still pending) examples into a version that was not
    promoted; promoting that version later marks them learned (:func:`mark_learned_by_job`)."""
    for chunk in chunked(list(dict.fromkeys(example_ids))):
        session.execute(
            update(Example)
            .where(Example.id.in_(chunk), Example.learned_version.is_(None))
            .values(job_id=job_id)
            .execution_options(synchronize_session=False)
        )


def mark_learned_by_job(session: Session, job_id: str, version: int) -> int:
    """A held or candidate version went live: its job's pending examples are now learned."""
    result = session.execute(
        update(Example)
        .where(Example.job_id == job_id, Example.learned_version.is_(None), _LIVE)
        .values(learned_version=version)
        .execution_options(synchronize_session=False)
    )
    return rowcount(result)
