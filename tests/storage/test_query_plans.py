"""On SQLite the learner's per-job id, count and retention queries read indexes, never rows.

A row's columns after a large blob (``examples.views``, ``model_versions.head``) are reached by
walking the blob's overflow pages; at 1,000 categories that made every learn job pay hundreds
of milliseconds (``docs/bench/sqlite_scan_cost.py``). Revision 0006 added covering indexes;
these tests run each query's ``EXPLAIN QUERY PLAN`` and fail if a table is read row by row.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from storage import example_repository, model_repository
from storage.db import make_session_factory
from tests.storage.builders import IDENTITY, record_statements
from tests.support.db import migrated_engine, temporary_database_url

WIDE_TABLES = ("examples", "model_versions")


@pytest.fixture
def sqlite_engine(tmp_path: Path) -> Any:
    with temporary_database_url("sqlite", tmp_path) as url, migrated_engine(url) as engine:
        yield engine


def _plans(engine: Engine, call: Callable[[Session], object]) -> list[tuple[str, list[str]]]:
    """(statement, plan lines) of every SELECT ``call`` runs."""
    with record_statements(engine) as recorded, make_session_factory(engine)() as session:
        call(session)
    out = []
    with engine.connect() as connection:
        for statement, parameters in recorded:
            if not statement.lstrip().upper().startswith("SELECT"):
                continue
            rows = connection.exec_driver_sql("EXPLAIN QUERY PLAN " + statement, parameters)
            out.append((statement, [str(r[-1]) for r in rows]))
    return out


def _row_reads(statement: str, plan: list[str]) -> list[str]:
    """Plan lines that read a wide table's rows (a scan or search not from a covering index).

    Walking ``model_versions`` for its row ids alone (the newest N versions) reads no column:
    the version is the row id, so that scan is allowed."""
    flat = " ".join(statement.split())
    rowids_only = flat.startswith("SELECT model_versions.version FROM model_versions ORDER BY")
    return [
        line
        for line in plan
        if any(f" {t} " in f" {line} " for t in WIDE_TABLES)
        and "COVERING INDEX" not in line
        and not (rowids_only and line == "SCAN model_versions")
    ]


QUERIES: dict[str, Callable[[Session], object]] = {
    "rehearsal ids": lambda s: example_repository.example_ids_by_category(
        s, IDENTITY, ["a", "b"], learned_only=True, split="train"
    ),
    "bank ids": lambda s: example_repository.example_ids_by_category(
        s, IDENTITY, ["a", "b"], split="train"
    ),
    "held-out ids": lambda s: example_repository.example_ids_by_category(s, IDENTITY, split="val"),
    "counts": lambda s: example_repository.counts_by_category(
        s, IDENTITY, learned_only=True, split="train"
    ),
    "retention prune": lambda s: model_repository.prune_weights(s, keep_newest=3),
    "newest held or candidate": model_repository.newest_unpromoted,
}


@pytest.mark.parametrize("name", sorted(QUERIES))
def test_the_query_reads_no_wide_row(sqlite_engine: Engine, name: str) -> None:
    plans = _plans(sqlite_engine, QUERIES[name])
    assert plans, "the call ran no SELECT"
    touched = [p for p in plans if any(t in p[0] for t in WIDE_TABLES)]
    assert touched, "the call never read the table it is about"
    for statement, plan in touched:
        assert _row_reads(statement, plan) == [], (statement, plan)


def test_the_check_catches_a_row_scan(sqlite_engine: Engine) -> None:
    # The same check on a query that must read rows (the features blob itself) flags it.
    plans = _plans(sqlite_engine, lambda s: example_repository.load_features(s, ["x"]))
    assert any(_row_reads(statement, plan) for statement, plan in plans)
