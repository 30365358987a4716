"""The database-only half of the application core: jobs, model versions and their activation,
categories and kept recognitions.

The routers (through :class:`service.runtime.core.Den3dService`, which holds one), the CLI and the
worker's callers all ask this catalog; it needs no backbone, so importing it and listing rows
loads neither torch nor the models package (``den3d models list`` stays fast). Every SQL
statement is in ``storage``; this module turns rows into records (:mod:`service.runtime.records`)
and storage errors into the service's.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from service.errors import Conflict, NotFound, Unavailable
from service.runtime.kept_views import media_type_of, montage_png
from service.runtime.records import (
    CategoryRecord,
    ChangeRecord,
    JobRecord,
    RecognitionRecord,
    VersionDetail,
    VersionList,
    VersionRecord,
)
from storage import (
    category_repository,
    change_repository,
    example_repository,
    job_repository,
    model_repository,
    recognition_repository,
    worker_repository,
)
from storage.db import check_connection
from storage.errors import NotFoundError, PrunedVersionError, StorageError
from storage.features import decode_features


@dataclass(frozen=True)
class KeptRecognition:
    """A stored recognition, as ``correct`` re-uses it: its features and kept views."""

    feature_identity: str
    features: np.ndarray  # (1, feature_dim)
    views_png: bytes | None  # the originals (npz) or a montage PNG: see views_media_type
    views_media_type: str


@dataclass(frozen=True)
class LearningCounts:
    """The learning side's numbers as read at one moment (see
    service/learning/learning_monitor.py)."""

    workers_alive: int
    workers_busy: int
    jobs: dict[str, int]  # by status
    oldest_queued_at: datetime | None
    examples: int  # stored examples: the rehearsal store's size
    versions: dict[str, int]  # model versions by decision


class Catalog:
    """Reads and changes the stored state of den3d on one database."""

    def __init__(self, sessions: sessionmaker[Session], engine: Engine | None = None) -> None:
        self.sessions = sessions
        self._engine = engine

    # ------------------------------------------------------------------ database
    def check_connection(self) -> None:
        """Round-trip ``SELECT 1``; :class:`service.errors.Unavailable` when that fails."""
        engine = self._engine if self._engine is not None else self.sessions.kw["bind"]
        try:
            check_connection(engine)
        except StorageError as exc:
            raise Unavailable(str(exc)) from exc

    # ------------------------------------------------------------------ jobs
    def job(self, job_id: str) -> JobRecord:
        with self.sessions() as session:
            try:
                return JobRecord.of(job_repository.get_job(session, job_id))
            except NotFoundError as exc:
                raise NotFound(f"job {job_id} not found") from exc

    def finished_jobs(self, job_ids: Collection[str]) -> set[str]:
        """Which of ``job_ids`` have ended (one query;
        :class:`service.runtime.job_watch.JobWatch`)."""
        with self.sessions() as session:
            return job_repository.finished_among(session, job_ids)

    def jobs(self, limit: int = 50, status: str | None = None) -> list[JobRecord]:
        with self.sessions() as session:
            return [JobRecord.of(j) for j in job_repository.list_jobs(session, limit, status)]

    def learning_counts(self, stale_after_s: float, *, now: datetime) -> LearningCounts:
        """Workers with a heartbeat within ``stale_after_s`` of ``now``, jobs, examples."""
        with self.sessions() as session:
            seen = worker_repository.count_alive(session, stale_after_s, now=now)
            categories = category_repository.list_with_counts(session)
            return LearningCounts(
                workers_alive=seen.alive,
                workers_busy=seen.busy,
                jobs=job_repository.count_by_status(session),
                oldest_queued_at=job_repository.oldest_queued_at(session),
                examples=sum(c.example_count for c in categories),
                versions=model_repository.count_by_decision(session),
            )

    def finished_learn_jobs_since(
        self, since: datetime | None
    ) -> list[tuple[str, datetime, datetime]]:
        """(id, started, finished) of succeeded learn jobs finished since ``since``, oldest
        first, a thousand at most."""
        with self.sessions() as session:
            return job_repository.finished_learn_jobs_since(session, since)

    # ------------------------------------------------------------------ model versions
    def models(self, limit: int = 100, offset: int = 0) -> VersionList:
        with self.sessions() as session:
            active = model_repository.get_active(session)
            rows = model_repository.list_versions(session, limit=limit, offset=offset)
            return VersionList(
                active_version=active.version if active else None,
                versions=[VersionRecord.of(r) for r in rows],
            )

    def model(self, version: int, shadow: dict[str, Any] | None = None) -> VersionDetail:
        """A version with its report, novelty model, held-out evaluation and the changes it
        applies; ``shadow``: this process's shadow scores of it, if any."""
        with self.sessions() as session:
            try:
                row = model_repository.get_version(session, version, with_head=False)
            except NotFoundError as exc:
                raise NotFound(f"model version {version} not found") from exc
            active = model_repository.get_active(session)
            changes = change_repository.applied_in(session, version)
            return VersionDetail(
                **vars(VersionRecord.of(row)),
                active=bool(active and active.version == version),
                report=row.report,
                novelty=row.novelty_summary,
                evaluation=row.evaluation,
                changes=[ChangeRecord.of(c) for c in changes],
                learned_by=row.requested_by,
                shadow=shadow,
            )

    def discard(self, version: int, by: str) -> VersionDetail:
        """Turn a candidate (or held version) down; its head stays in history."""
        with self.sessions.begin() as session:
            active = model_repository.get_active(session, lock=True)
            if active is not None and active.version == version:
                raise Conflict(
                    f"version {version} is active: activate another version before discarding it"
                )
            try:
                model_repository.set_decision(session, version, "discarded", f"discarded by {by}")
            except NotFoundError as exc:
                raise NotFound(f"model version {version} not found") from exc
        return self.model(version)

    def pin(self, version: int, pinned: bool) -> VersionDetail:
        """Pin (keep its weights whatever the retention policy says) or unpin a version."""
        with self.sessions.begin() as session:
            try:
                model_repository.set_pinned(session, version, pinned)
            except NotFoundError as exc:
                raise NotFound(f"model version {version} not found") from exc
            except PrunedVersionError as exc:
                raise Conflict(str(exc)) from exc
        return self.model(version)

    def decisions(self) -> dict[str, int]:
        """Versions per decision (``/metrics``)."""
        with self.sessions() as session:
            return model_repository.count_by_decision(session)

    def newest_candidate(self) -> tuple[int, str] | None:
        """(version, decision) of the newest held or candidate version newer than the active."""
        with self.sessions() as session:
            return model_repository.newest_unpromoted(session)

    def activate(
        self, version: int, by: str, *, feature_identity: str, feature_dim: int
    ) -> VersionDetail:
        """Point the fleet at ``version`` if its head loads for this backbone's features.

        The one check the API and ``den3d models activate`` share: NotFound for an unknown
        version, Conflict for a head that is corrupt, foreign or untrained (the pointer stays).
        """
        with self.sessions.begin() as session:
            activate_version(
                session, version, by, feature_identity=feature_identity, feature_dim=feature_dim
            )
        return self.model(version)

    # ------------------------------------------------------------------ categories
    def categories(self, output_index: Mapping[str, int] | None = None) -> list[CategoryRecord]:
        """Every category with its example count and learning state; ``output_index``: the
        active head's units."""
        index = output_index or {}
        with self.sessions() as session:
            states = example_repository.learning_states(session)
            return [
                CategoryRecord(
                    name=c.name,
                    example_count=c.example_count,
                    first_taught_at=c.first_taught_at,
                    created_at=c.created_at,
                    output_index=index.get(c.name),
                    **_learning_state(index.get(c.name), states.get(c.name)),
                )
                for c in category_repository.list_with_counts(session)
            ]

    def not_ready_message(self) -> str:
        """Why no model is active yet, in the words a client can act on."""
        try:
            cats = self.categories()
        except StorageError:
            return "no model is loaded yet and the database is unreachable"
        taught = [c.name for c in cats if c.example_count > 0]
        if not taught:
            return "no categories learned yet: teach at least two categories (POST /v1/teach)"
        if len(taught) == 1:
            return (
                f"only one category taught so far ({taught[0]!r}): teach a second category "
                "so a model can be learned"
            )
        return "the first model is still being learned; retry shortly"

    # ------------------------------------------------------------------ recognitions
    def recognition_png(self, recognition_id: str) -> bytes:
        """The three views kept with a recognition, as one montage PNG."""
        with self.sessions() as session:
            try:
                rec = recognition_repository.get(session, recognition_id, with_views=True)
            except NotFoundError as exc:
                raise NotFound(f"recognition {recognition_id} not found") from exc
            if rec.views_png is None:
                raise NotFound("no views were kept for this recognition")
            blob = bytes(rec.views_png)
        return montage_png(blob, media_type_of(blob))

    def recent_recognitions(self, limit: int = 50) -> list[RecognitionRecord]:
        with self.sessions() as session:
            rows = recognition_repository.list_recent(session, limit)
        return [
            RecognitionRecord(
                id=r.id,
                label=r.label,
                confidence=r.confidence,
                known=r.known,
                model_version=r.model_version,
                created_at=r.created_at,
                views_url=f"/v1/recognitions/{r.id}/views.png" if r.has_views else None,
            )
            for r in rows
        ]

    def example_png(self, example_id: str) -> bytes:
        """A live example's three kept views as one PNG montage (what the page shows)."""
        with self.sessions() as session:
            try:
                views, media_type = example_repository.views_of(session, example_id)
            except NotFoundError as exc:
                raise NotFound(f"example {example_id} not found") from exc
        if views is None:
            raise NotFound("no views were kept for this example")
        return montage_png(bytes(views), media_type)

    def kept_recognition(self, recognition_id: str) -> KeptRecognition:
        """A recognition's features and views, for ``correct``; NotFound once it expired."""
        with self.sessions() as session:
            try:
                rec = recognition_repository.get(session, recognition_id, with_views=True)
            except NotFoundError as exc:
                raise NotFound(
                    f"recognition {recognition_id} is unknown or expired; send the views instead"
                ) from exc
            return KeptRecognition(
                feature_identity=rec.feature_identity,
                features=decode_features(rec.features, rec.feature_dim)[None, :],
                views_png=rec.views_png,
                views_media_type=media_type_of(bytes(rec.views_png or b"")),
            )


def _learning_state(
    output_index: int | None, state: example_repository.LearningState | None
) -> dict[str, Any]:
    """``state`` and ``note`` of a category (``learned``, ``pending`` or ``not_learned``)."""
    if output_index is not None:
        return {"state": "learned", "note": None}
    if state is None:
        return {"state": None, "note": None}
    if state.pending:
        return {"state": "pending", "note": None}
    return {
        "state": "not_learned",
        "note": (
            f"learned by v{state.last_learned_version}, which is not active (a rollback): the "
            "next version leaves it out. Learn it again: POST /v1/categories/{name}/learn "
            "(den3d categories learn NAME), or forget it: DELETE /v1/categories/{name}"
        ),
    }


def activate_version(
    session: Session, version: int, by: str, *, feature_identity: str, feature_dim: int
) -> None:
    """In ``session``: set the active-version pointer to ``version`` if its head (and novelty
    model) load for features of ``feature_identity``; see :meth:`Catalog.activate`."""
    from service.runtime.registry import (  # models.den: torch, when activating
        load_head,
        load_novelty,
    )

    try:
        row = model_repository.get_version(session, version)
    except NotFoundError as exc:
        raise NotFound(f"model version {version} not found") from exc
    if row.pruned_at is not None:
        raise Conflict(str(PrunedVersionError(version, row.pruned_at)))
    try:
        head = load_head(
            bytes(row.head),
            feature_identity=feature_identity,
            feature_dim=feature_dim,
            sha256=row.head_sha256,
        )
        if row.novelty is not None:
            load_novelty(bytes(row.novelty), row.novelty_sha256, head)
    except Exception as exc:
        raise Conflict(f"version {version} cannot be activated: {exc}") from exc
    model_repository.set_active(session, version, by)
    if row.decision != "promoted":
        # A held version or a candidate goes live: what its job learned counts as learned.
        model_repository.set_decision(session, version, "promoted", f"activated by {by}")
        if row.job_id is not None:
            example_repository.mark_learned_by_job(session, row.job_id, version)
