"""Start-up from settings, in one place: the database (engine, migrations, sessions) and the
backbone, for the app factory, the CLI commands, the worker and ``den3d reembed``.

Importing this module loads neither torch nor the models package (``den3d models list`` must
stay torch-free): :func:`build_backbone` and :func:`backbone_identity` import them when called.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from service.settings import Settings
from storage.db import make_engine, make_session_factory, open_existing_database, run_migrations

if TYPE_CHECKING:
    from models.backbone import Backbone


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
