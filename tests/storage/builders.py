"""Test-data builders and SQL recorders shared by the storage tests."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from sqlalchemy import Engine, event
from sqlalchemy.orm import Session

from storage import model_repository
from storage.example_repository import NewExample
from storage.features import encode_features

DIM = 8
IDENTITY = "efficientnet_lite0@v1+resize224"
OTHER_IDENTITY = "efficientnet_lite0@v2+resize256"


def new_example(vector: np.ndarray, identity: str = IDENTITY, **kwargs: object) -> NewExample:
    """A NewExample holding ``vector`` as a feature blob."""
    return NewExample(
        features=encode_features(vector),
        feature_dim=int(vector.shape[0]),
        feature_identity=identity,
        **kwargs,  # type: ignore[arg-type]
    )


@contextmanager
def count_statements(engine: Engine) -> Iterator[list[str]]:
    """Collect every SQL statement ``engine`` runs inside the block."""
    with record_statements(engine) as recorded:
        statements: list[str] = []
        yield statements
        statements.extend(statement for statement, _ in recorded)


@contextmanager
def record_statements(engine: Engine) -> Iterator[list[tuple[str, Any]]]:
    """Collect ``(statement, parameters)`` of everything ``engine`` runs inside the block."""
    recorded: list[tuple[str, Any]] = []

    def record(conn: object, cursor: object, statement: str, parameters: Any, *_: object) -> None:
        recorded.append((statement, parameters))

    event.listen(engine, "before_cursor_execute", record)
    try:
        yield recorded
    finally:
        event.remove(engine, "before_cursor_execute", record)


def add_one_version(session: Session) -> int:
    """Store a throw-away head and return its version number."""
    return model_repository.add_version(
        session,
        b"head",
        backbone_identity=IDENTITY,
        categories=["a", "b"],
        hidden_sizes=[4],
        params=10,
    ).version
