"""Undo as new versions: forget a category or an example, rename, merge.

Each request is one transaction: the examples and categories change, a row of the change log
records what was asked and by whom, and a learn job is queued. The worker then applies every
unapplied change to the active head, in order, and writes a new version that names them
(service/learning/worker.py). History is never edited: older versions keep their heads and can be
activated again (they will answer with the old names).

Every operation is idempotent: asking again for a change that is already made answers the
change that made it (``replayed``) and queues nothing.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy.orm import Session, sessionmaker

from service.errors import Conflict, NotFound, Unprocessable
from service.faults import fault_point
from service.runtime.labels import find_lookalike
from service.runtime.labels import normalise as normalise_label
from service.runtime.records import ChangeRecord, ExamplePage, ExampleRecord
from storage import (
    category_repository,
    change_repository,
    example_repository,
    job_repository,
    model_repository,
)
from storage.tables import Category, CategoryChange, ChangeKind


@dataclass(frozen=True)
class ChangeResult:
    change: ChangeRecord
    job_id: str | None
    replayed: bool


@dataclass(frozen=True)
class LearnResult:
    category: str
    examples_queued: int
    job_id: str


def _replay(row: CategoryChange) -> ChangeResult:
    return ChangeResult(ChangeRecord.of(row), row.job_id, replayed=True)


class ChangeDesk:
    """The forget / rename / merge operations on one database."""

    def __init__(self, sessions: sessionmaker[Session], validate_label: object) -> None:
        self.sessions = sessions
        self._validate = (
            validate_label  # service.runtime.core.validate_label (NFC, allowed characters)
        )

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _live(session: Session, name: str) -> Category | None:
        return category_repository.get_by_name(session, normalise_label(name))

    @staticmethod
    def _enqueue(session: Session) -> str:
        active = model_repository.get_active(session)
        return str(job_repository.enqueue_learn_job(session, active.version if active else None).id)

    @staticmethod
    def _keep_two(session: Session, losing: set[int], *, what: str) -> None:
        """409 when, with a model serving, the change would leave fewer than two categories
        with examples: a head cannot recognize with one."""
        if model_repository.get_active(session) is None:
            return
        if len(category_repository.ids_with_examples(session) - losing) < 2:
            raise Conflict(
                f"{what} would leave fewer than two taught categories, and a model needs two "
                "to recognize: teach another category first"
            )

    def _record(
        self,
        session: Session,
        kind: str,
        category: str,
        by: str,
        *,
        target: str | None = None,
        example_ids: Sequence[str] = (),
        purge: bool = False,
        examples_affected: int = 0,
    ) -> ChangeRecord:
        row = change_repository.add(
            session,
            kind,
            category,
            requested_by=by,
            job_id=self._enqueue(session),
            target=target,
            example_ids=example_ids,
            purge=purge,
            examples_affected=examples_affected,
        )
        session.flush()
        fault_point("change.writing")  # test-only: the change is written, not committed
        return ChangeRecord.of(row)

    # ------------------------------------------------------------------ operations
    def forget_category(self, name: str, *, by: str, purge: bool = False) -> ChangeResult:
        """Forget a category: its examples are tombstoned (or deleted with ``purge``), the
        name is free to be taught afresh, and the next version has no output for it."""
        name = normalise_label(name)
        with self.sessions.begin() as session:
            category_repository.lock_new_names(session)
            category = self._live(session, name)
            if category is None:
                done = change_repository.last_of(session, ChangeKind.FORGET_CATEGORY.value, name)
                if done is not None and (done.purge or not purge):
                    return _replay(done)
                gone = category_repository.forgotten_ids(session, name)
                if done is None or not gone:
                    raise NotFound(f"category {name!r} not found")
                # Forgotten before, purged now: its tombstoned examples are deleted outright.
                every = [
                    i
                    for cid in gone
                    for i in example_repository.live_ids(session, cid, live_only=False)
                ]
                change = self._record(
                    session,
                    ChangeKind.FORGET_CATEGORY.value,
                    name,
                    by,
                    purge=True,
                    examples_affected=example_repository.forget(session, every, purge=True),
                )
                return ChangeResult(change, change.job_id, replayed=False)
            self._keep_two(session, {category.id}, what=f"forgetting {name!r}")
            ids = example_repository.live_ids(session, category.id)
            if purge:  # tombstoned examples of the category too: nothing of it stays
                every = example_repository.live_ids(session, category.id, live_only=False)
                affected = example_repository.forget(session, every, purge=True)
            else:
                affected = example_repository.forget(session, ids, purge=False)
            category_repository.forget(session, category)
            change = self._record(
                session,
                ChangeKind.FORGET_CATEGORY.value,
                name,
                by,
                purge=purge,
                examples_affected=affected,
            )
        fault_point("change.committed")
        return ChangeResult(change, change.job_id, replayed=False)

    def rename(self, name: str, new_name: str, *, by: str) -> ChangeResult:
        name = normalise_label(name)
        new_name = self._validate(new_name)  # type: ignore[operator]
        if new_name == name:
            raise Unprocessable(f"name: {name!r} already has that name")
        with self.sessions.begin() as session:
            category_repository.lock_new_names(session)
            category = self._live(session, name)
            target = self._live(session, new_name)
            if category is None:
                done = change_repository.last_of(session, ChangeKind.RENAME.value, name, new_name)
                if done is not None and target is not None:
                    return _replay(done)
                raise NotFound(f"category {name!r} not found")
            if target is not None:
                raise Conflict(
                    f"a category {new_name!r} exists already: merge {name!r} into it "
                    f"(POST /v1/categories/{{name}}/merge) instead"
                )
            others = [n for n in category_repository.list_names(session) if n != name]
            clash = find_lookalike(new_name, others)
            if clash is not None:
                raise Conflict(
                    f"name {new_name!r} looks like the existing category {clash!r}: merge into "
                    f"{clash!r}, or pick a clearly different name"
                )
            category_repository.rename(session, category, new_name)
            change = self._record(
                session,
                ChangeKind.RENAME.value,
                name,
                by,
                target=new_name,
                examples_affected=example_repository.live_count(session, category.id),
            )
        fault_point("change.committed")
        return ChangeResult(change, change.job_id, replayed=False)

    def merge(self, name: str, into: str, *, by: str) -> ChangeResult:
        name, into = normalise_label(name), normalise_label(into)
        if name == into:
            raise Unprocessable("into: a category cannot be merged into itself")
        with self.sessions.begin() as session:
            category_repository.lock_new_names(session)
            source, target = self._live(session, name), self._live(session, into)
            if target is None:
                raise NotFound(f"category {into!r} not found")
            if source is None:
                done = change_repository.last_of(session, ChangeKind.MERGE.value, name, into)
                if done is not None:
                    return _replay(done)
                raise NotFound(f"category {name!r} not found")
            self._keep_two(session, {source.id}, what=f"merging {name!r} into {into!r}")
            moved = example_repository.move_to_category(session, source.id, target.id)
            category_repository.forget(session, source)
            change = self._record(
                session, ChangeKind.MERGE.value, name, by, target=into, examples_affected=moved
            )
        fault_point("change.committed")
        return ChangeResult(change, change.job_id, replayed=False)

    def forget_examples(
        self, example_ids: Sequence[str], *, by: str, purge: bool = False, what: str
    ) -> ChangeResult:
        """Forget examples (one category's, typically one): never replayed, banked or scored
        again; the category is re-fitted on what is left, or forgotten if nothing is."""
        with self.sessions.begin() as session:
            found = example_repository.summaries(session, example_ids)
            live = [e for e in found if not e.deleted]
            if not live:
                done = change_repository.touching_examples(session, example_ids)
                if done is not None and (done.purge or not purge):
                    return _replay(done)
                if found and purge:  # tombstoned earlier: purge them now
                    live = found
                else:
                    raise NotFound(f"{what} not found")
            by_category: dict[str, list[str]] = defaultdict(list)
            for e in live:
                by_category[e.category].append(e.id)
            emptied: set[int] = set()
            for cat_name, ids in by_category.items():
                category = category_repository.get_by_name(session, cat_name)
                if category is not None and example_repository.live_count(
                    session, category.id
                ) <= len(ids):
                    emptied.add(category.id)
            if emptied:
                self._keep_two(session, emptied, what=f"forgetting {what}")
            change: ChangeRecord | None = None
            for cat_name, ids in sorted(by_category.items()):
                affected = example_repository.forget(session, ids, purge=purge)
                change = self._record(
                    session,
                    ChangeKind.FORGET_EXAMPLES.value,
                    cat_name,
                    by,
                    example_ids=ids,
                    purge=purge,
                    examples_affected=affected,
                )
                category = category_repository.get_by_name(session, cat_name)
                if category is not None and category.deleted_at is None and category.id in emptied:
                    # Its last example went: the category is forgotten with it (recorded, so
                    # the worker never has to infer it from the stored examples).
                    category_repository.forget(session, category)
                    self._record(session, ChangeKind.FORGET_CATEGORY.value, cat_name, by)
        assert change is not None
        fault_point("change.committed")
        return ChangeResult(change, change.job_id, replayed=False)

    def learn(self, name: str) -> LearnResult:
        """Queue a category the active version lacks (its examples were learned only by
        versions that are no longer active, after a rollback) to be learned into the next
        version, gated as any teach. Idempotent: asked again, it joins the queued job."""
        name = normalise_label(name)
        with self.sessions.begin() as session:
            category = self._live(session, name)
            if category is None:
                raise NotFound(f"category {name!r} not found")
            active = model_repository.get_active(session)
            if active is not None:
                row = model_repository.get_version(session, active.version, with_head=False)
                if name in row.categories:
                    raise Conflict(f"{name!r} is already learned by the active v{active.version}")
            example_repository.requeue_for_learning(session, category.id)
            state = example_repository.learning_states(session).get(name)
            if state is None or not state.pending:
                raise Conflict(f"{name!r} holds no training example to learn: teach it")
            job_id = self._enqueue(session)
        return LearnResult(name, state.pending, job_id)

    def forget_teach(self, teach_id: str, *, by: str, purge: bool) -> ChangeResult:
        """Forget every example one teach (or correct) request stored: one change, one new
        version, however many examples it sent."""
        with self.sessions() as session:
            ids = example_repository.ids_by_teach(session, teach_id, live_only=False)
        if not ids:
            raise NotFound(f"no example was stored by teach {teach_id}")
        return self.forget_examples(
            ids, by=by, purge=purge, what=f"the examples of teach {teach_id}"
        )

    def forget_correction(self, recognition_id: str, *, by: str, purge: bool) -> ChangeResult:
        """Forget the examples ``correct`` stored from this recognition (a wrong correction)."""
        with self.sessions() as session:
            ids = example_repository.ids_by_recognition(session, recognition_id, live_only=False)
        if not ids:
            raise NotFound(f"no example was stored by a correct of recognition {recognition_id}")
        return self.forget_examples(
            ids, by=by, purge=purge, what=f"the correction of recognition {recognition_id}"
        )

    # ------------------------------------------------------------------ reads
    def changes(self, limit: int = 50) -> list[ChangeRecord]:
        with self.sessions() as session:
            return [ChangeRecord.of(c) for c in change_repository.list_changes(session, limit)]

    def examples(self, name: str, *, limit: int, offset: int) -> ExamplePage:
        name = normalise_label(name)
        with self.sessions() as session:
            category = self._live(session, name)
            if category is None:
                raise NotFound(f"category {name!r} not found")
            total, rows = example_repository.list_for_category(
                session, category.id, limit=limit, offset=offset
            )
        return ExamplePage(
            category=name,
            total=total,
            examples=[
                ExampleRecord(
                    id=e.id,
                    source=e.source,
                    held_out=e.split == "val",
                    created_at=e.created_at,
                    learned_version=e.learned_version,
                    recognition_id=e.recognition_id,
                    views_url=f"/v1/examples/{e.id}/views.png" if e.has_views else None,
                    teach_id=e.teach_id,
                )
                for e in rows
            ],
        )
