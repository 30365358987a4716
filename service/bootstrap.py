"""Start-up from settings, in one place: the database (engine, migrations, sessions), the
backbone and the recognition runtime with its collaborators, for the app factory, the CLI
commands, the worker and ``den3d reembed``.

Importing this module loads neither torch nor the models package (``den3d models list`` must
stay torch-free): :func:`build_backbone` and :func:`backbone_identity` import them when called.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from service.settings import Settings
from storage import job_repository
from storage.db import make_engine, make_session_factory, open_existing_database, run_migrations

if TYPE_CHECKING:
    from models.backbone import Backbone
    from service.runtime.catalog import Catalog
    from service.runtime.core import Den3dService
    from service.runtime.pipelines import ServingPipelines
    from service.runtime.registry import HeadRegistry


@dataclass(frozen=True)
class Database:
    """An engine on the service's database, migrated to the current schema, and its sessions."""

    engine: Engine
    sessions: sessionmaker[Session]

    def read_only_sessions(self) -> sessionmaker[Session]:
        """Sessions for background readers that never write (the learning monitor)."""
        return make_session_factory(self.engine, read_only=True)

    def dispose(self) -> None:
        self.engine.dispose()


def open_database(settings: Settings) -> Database:
    """The configured database, created if it does not exist yet and migrated (serve, worker)."""
    engine = make_engine(settings.database_url)
    run_migrations(engine)
    return Database(engine, make_session_factory(engine))


def open_existing(settings: Settings) -> Database:
    """The configured database, which must exist already; brought to the current schema.

    Raises :class:`storage.errors.StorageError` when there is none (or it cannot be reached)
    and ``ValueError`` for a URL that is neither SQLite nor PostgreSQL.
    """
    engine = open_existing_database(settings.database_url)
    run_migrations(engine)
    return Database(engine, make_session_factory(engine))


def wake_on_queued_jobs(database: Database, wake: Callable[[], None]) -> None:
    """Call ``wake`` after each commit of ``database``'s sessions that queued a learning job
    (``den3d serve`` wakes its own worker with it, service/learning/wake.py)."""
    job_repository.on_job_queued(database.sessions, wake)


def build_backbone(settings: Settings) -> Backbone:
    """The configured backbone, with its runtime, view fusion and thread count."""
    from models.backbone import build_backbone as build

    return build(
        settings.backbone,
        image_size=settings.image_size,
        num_threads=settings.torch_threads,
        runtime=settings.backbone_runtime,
        fusion=settings.view_fusion,
    )


def backbone_identity(settings: Settings) -> tuple[str, int]:
    """(feature identity, feature dimension) of the configured backbone, without building its
    network: what learning and activation check heads against (as :func:`build_backbone`'s)."""
    from models.backbone import backbone_identity as identity

    return identity(
        settings.backbone,
        image_size=settings.image_size,
        runtime=settings.backbone_runtime,
        fusion=settings.view_fusion,
    )


@dataclass(frozen=True)
class RuntimeHooks:
    """What the runtime reports as it happens (the API process's metrics counters)."""

    recognition_dropped: Callable[[], None] | None = None
    """A recognition the write-behind queue could not keep."""
    recognition_refused: Callable[[], None] | None = None
    """A recognize refused by admission (503)."""
    answered: Callable[[bool], None] | None = None
    """A recognize answered; the argument says whether it was ``known``."""


def build_service(
    settings: Settings,
    backbone: Backbone,
    sessions: sessionmaker[Session],
    registry: HeadRegistry,
    *,
    catalog: Catalog | None = None,
    pipelines: ServingPipelines | None = None,
    hooks: RuntimeHooks | None = None,
) -> Den3dService:
    """The recognition runtime and its collaborators (admission, recognition log, shadow
    scorer, micro-batcher, answer window), each built from ``settings`` and passed in."""
    from service.runtime.batching import MicroBatcher
    from service.runtime.catalog import Catalog
    from service.runtime.core import AnswerWindow, Den3dService, RuntimeParts
    from service.runtime.recognition_log import RecognitionLog
    from service.runtime.shadow import ShadowScorer
    from service.security.admission import Admission

    hooks = hooks or RuntimeHooks()
    shadow = (
        ShadowScorer(
            sessions,
            fraction=settings.shadow_fraction,
            feature_identity=backbone.identity,
            feature_dim=backbone.feature_dim,
        )
        if settings.shadow_fraction > 0
        else None
    )
    parts = RuntimeParts(
        catalog=catalog if catalog is not None else Catalog(sessions),
        admission=Admission(
            settings.recognize_max_in_flight,
            latency_budget_ms=settings.recognize_latency_budget_ms,
            on_refuse=hooks.recognition_refused,
        ),
        # Stored after the answer unless recognize must not answer without storing.
        recognition_log=RecognitionLog(
            sessions,
            ttl_s=settings.recognition_ttl_s,
            keep=settings.recognition_keep,
            write_behind=settings.recognition_write_behind and settings.serve_stale_on_db_error,
            on_drop=hooks.recognition_dropped,
            after_write=shadow.observe if shadow is not None else None,
        ),
        # A batch is the fusion's (n, V, 3, S, S) views: a per-view fusion's 3n views go in one
        # backbone call.
        batcher=MicroBatcher(
            backbone.embed_fused,
            max_size=settings.batch_max_size,
            max_wait_ms=settings.batch_max_wait_ms,
        ),
        answers=AnswerWindow(on_answer=hooks.answered),
        shadow=shadow,
        pipelines=pipelines,
    )
    return Den3dService(settings, backbone, sessions, registry, parts)
