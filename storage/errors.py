"""Domain errors raised by :mod:`storage`.

Repositories translate driver exceptions into these classes so the service can map them to HTTP
problem responses in one place without importing SQLAlchemy or psycopg.
"""

from __future__ import annotations

from typing import Any


class StorageError(Exception):
    """Base class of every error ``storage`` raises on purpose."""


class StorageUnavailableError(StorageError):
    """The database cannot be reached (refused connection, bad host, timeout, locked too long)."""


class StorageBusyError(StorageUnavailableError):
    """A SQLite write lock was not obtained within the busy timeout: contention, not an outage.

    A subclass so that every "retry later" path still treats it as one; the service answers it
    with its own 503 title and a short Retry-After.
    """


class DatabaseMissingError(StorageError):
    """The configured database was never created (no SQLite file, or no den3d schema in it).

    ``den3d serve``, ``den3d worker`` and migrations create a SQLite file and the den3d schema
    (never a PostgreSQL database: ``createdb``); commands that read one (``den3d models``,
    ``jobs``, ``reembed``) refuse instead of creating an empty one.
    """


class DatabaseNotCreatedError(DatabaseMissingError, StorageUnavailableError):
    """The PostgreSQL server answers but the database the URL names does not exist.

    den3d creates its schema in a database, never the PostgreSQL database itself (``createdb``
    does). Unavailable too: a database dropped under a running service still answers 503.
    """


class NotFoundError(StorageError, LookupError):
    """A row the caller named (job id, model version, recognition id...) does not exist."""


class ConflictError(StorageError):
    """The request contradicts stored state (e.g. an idempotency key reused with another body)."""


class LeaseLostError(ConflictError):
    """A worker acted on a job it no longer holds: another worker re-claimed it or it finished."""


class PrunedVersionError(ConflictError):
    """The retention policy removed this version's weights: it cannot be loaded or pinned."""

    def __init__(self, version: int, pruned_at: Any) -> None:
        super().__init__(
            f"model version {version}'s weights were removed by the retention policy "
            f"(DEN3D_VERSION_KEEP_WEIGHTS) at {pruned_at}; its record is kept. Pin versions "
            "you may roll back to (POST /v1/models/{v}/pin) to keep their weights."
        )
        self.version = version


class DuplicateRequestError(StorageError):
    """A concurrent request with the same idempotency key and body committed first.

    The caller should roll back its own unit of work and replay ``response``/``status_code``.
    """

    def __init__(self, key: str, scope: str, response: Any, status_code: int) -> None:
        super().__init__(f"request {scope}:{key} was already completed by a concurrent request")
        self.key = key
        self.scope = scope
        self.response = response
        self.status_code = status_code


class IntegrityViolation(StorageError, ValueError):
    """A write that would break a rule of the schema (bad enum value, wrong feature length...)."""


class ImmutableFieldError(IntegrityViolation):
    """An attempt to change a field that is written once (a model version's head bytes)."""
