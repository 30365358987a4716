"""Stored responses of requests made with an ``Idempotency-Key``.

Flow for the service, inside the request's unit of work: :func:`get` first (replay a stored
response, or :class:`ConflictError` for a reused key with another body); do the work;
:func:`save` last. If a concurrent request with the same key and body committed in between,
:func:`save` raises :class:`DuplicateRequestError` carrying the winner's response: roll back
and replay it, so the work happens once.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from storage.db import rowcount
from storage.errors import ConflictError, DuplicateRequestError
from storage.tables import IdempotencyRecord, utcnow


def _conflict(key: str, scope: str) -> ConflictError:
    return ConflictError(
        f"idempotency key {key!r} was already used for a different {scope} request"
    )


def get(
    session: Session, key: str, scope: str, request_sha256: str | None = None
) -> IdempotencyRecord | None:
    """The stored record for ``key`` in ``scope``, or ``None``.

    With ``request_sha256``, a record stored for a different request body raises
    :class:`ConflictError` instead of being returned.
    """
    record = session.scalars(
        select(IdempotencyRecord).where(
            IdempotencyRecord.key == key, IdempotencyRecord.scope == scope
        )
    ).one_or_none()
    if (
        record is not None
        and request_sha256 is not None
        and (record.request_sha256 != request_sha256)
    ):
        raise _conflict(key, scope)
    return record


def save(
    session: Session,
    key: str,
    scope: str,
    request_sha256: str,
    response: Any,
    status_code: int,
) -> IdempotencyRecord:
    """Store the response for ``key`` in ``scope`` (flushed) and return the record.

    Raises :class:`ConflictError` if the key already holds a different request, and
    :class:`DuplicateRequestError` if it already holds this same request (a concurrent or
    earlier duplicate finished first).
    """
    existing = get(session, key, scope, request_sha256)
    if existing is not None:
        raise DuplicateRequestError(key, scope, existing.response, existing.status_code)
    record = IdempotencyRecord(
        key=key,
        scope=scope,
        request_sha256=request_sha256,
        response=response,
        status_code=status_code,
        created_at=utcnow(),
    )
    try:
        # A SAVEPOINT keeps the caller's transaction usable when a concurrent request wins.
        with session.begin_nested():
            session.add(record)
    except IntegrityError:
        winner = get(session, key, scope, request_sha256)
        if winner is None:
            raise
        raise DuplicateRequestError(key, scope, winner.response, winner.status_code) from None
    return record


def prune(session: Session, older_than: timedelta, *, now: datetime | None = None) -> int:
    """Delete records created more than ``older_than`` ago; returns how many went."""
    cutoff = (now or utcnow()) - older_than
    result = session.execute(
        delete(IdempotencyRecord)
        .where(IdempotencyRecord.created_at < cutoff)
        .execution_options(synchronize_session=False)
    )
    return rowcount(result)
