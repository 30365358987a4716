"""The hand-written migrations build exactly the schema ``storage.tables`` describes."""

from __future__ import annotations

import threading
from datetime import UTC, datetime

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, inspect, text

from models.den import MAX_CATEGORY_NAME
from storage.db import alembic_config, make_engine, run_migrations
from storage.tables import CATEGORY_NAME_LENGTH, Base


def _schema_diffs(engine: Engine) -> list[object]:
    with engine.connect() as connection:
        context = MigrationContext.configure(
            connection, opts={"compare_type": True, "compare_server_default": True}
        )
        return list(compare_metadata(context, Base.metadata))


def _upgrade_to(engine: Engine, revision: str) -> None:
    """Migrate ``engine``'s database to ``revision`` only (a database an older main made)."""
    config = alembic_config()
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.upgrade(config, revision)


def _current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def test_migrated_schema_matches_orm_metadata(engine: Engine) -> None:
    assert _schema_diffs(engine) == []
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert _current_revision(engine) == head


def test_label_columns_are_as_wide_as_the_longest_label(engine: Engine) -> None:
    """``storage`` keeps its own copy of the label limit (it must not load torch)."""
    assert CATEGORY_NAME_LENGTH == MAX_CATEGORY_NAME
    for table, column in (("categories", "name"), ("recognitions", "label")):
        types = {c["name"]: c["type"] for c in inspect(engine).get_columns(table)}
        assert types[column].length == MAX_CATEGORY_NAME, (table, column)


def test_run_migrations_twice_is_a_no_op(engine: Engine) -> None:
    run_migrations(engine)
    assert _schema_diffs(engine) == []


def test_run_migrations_accepts_a_url(database_url: str) -> None:
    run_migrations(database_url)
    engine = make_engine(database_url)
    try:
        assert "examples" in inspect(engine).get_table_names()
        assert _schema_diffs(engine) == []
    finally:
        engine.dispose()


def test_downgrade_to_base_and_upgrade_again(engine: Engine) -> None:
    config = alembic_config()
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.downgrade(config, "base")
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    run_migrations(engine)
    assert _schema_diffs(engine) == []


def test_concurrent_start_ups_migrate_once(database_url: str) -> None:
    # Four "processes" starting at once against an empty database: all must succeed and the
    # schema must be built exactly once (one alembic_version row, no duplicate-table errors).
    errors: list[BaseException] = []
    barrier = threading.Barrier(4)

    def start_up() -> None:
        engine = make_engine(database_url)
        try:
            barrier.wait()
            run_migrations(engine)
        except BaseException as exc:
            errors.append(exc)
        finally:
            engine.dispose()

    threads = [threading.Thread(target=start_up) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    engine = make_engine(database_url)
    try:
        with engine.connect() as connection:
            rows = connection.execute(text("SELECT version_num FROM alembic_version")).all()
        assert len(rows) == 1
        assert _schema_diffs(engine) == []
    finally:
        engine.dispose()


def test_a_0001_database_upgrades_in_place_keeping_every_row(database_url: str) -> None:
    # A database made by the previous release (revision 0001) with a version, examples-free
    # jobs of every kind of ending; upgrading must keep them all and fill jobs.outcome in.
    engine = make_engine(database_url)
    try:
        _upgrade_to(engine, "0001")
        assert "worker_heartbeats" not in inspect(engine).get_table_names()
        with engine.begin() as c:
            c.execute(
                text(
                    "INSERT INTO model_versions (version, head, head_sha256, backbone_identity, "
                    "categories, hidden_sizes, params, report, created_at) "
                    "VALUES (1, :h, 'x', 'bb', '[\"a\", \"b\"]', '[4]', 10, '{}', :t)"
                ),
                {"h": b"head", "t": _t()},
            )
            rows = [
                ("j1", "succeeded", 1, None),
                ("j2", "succeeded", None, "a model needs two categories; only 'a' ..."),
                ("j3", "succeeded", None, "nothing new to learn"),
                ("j4", "failed", None, None),
                ("j5", "queued", None, None),
            ]
            for job_id, status, version, message in rows:
                c.execute(
                    text(
                        "INSERT INTO jobs (id, kind, status, result_version, attempts, "
                        "max_attempts, message, created_at) "
                        "VALUES (:id, 'learn', :s, :v, 1, 3, :m, :t)"
                    ),
                    {"id": job_id, "s": status, "v": version, "m": message, "t": _t()},
                )
        run_migrations(engine)
        assert _schema_diffs(engine) == []
        with engine.connect() as c:
            got = dict(c.execute(text("SELECT id, outcome FROM jobs")).all())
            assert c.execute(text("SELECT count(*) FROM model_versions")).scalar_one() == 1
        assert got == {
            "j1": "learned",
            "j2": "waiting_for_second_category",
            "j3": "nothing_to_learn",
            "j4": None,
            "j5": None,
        }
        # The new CHECK constraint holds on both engines.
        with pytest.raises(Exception, match=r"(?i)check"), engine.begin() as c:
            c.execute(text("UPDATE jobs SET outcome = 'bogus' WHERE id = 'j1'"))
    finally:
        engine.dispose()


def _t() -> datetime:
    # What UTCDateTime binds on SQLite (naive UTC); PostgreSQL reads it as UTC too.
    return datetime.now(UTC).replace(tzinfo=None)


def test_a_0003_database_upgrades_to_0004_keeping_every_row(database_url: str) -> None:
    # The previous main's schema (revision 0003) with a version, a category, examples and a
    # recognition: revision 0004 keeps them all, marks the version promoted (it was activated
    # on learning) and leaves the examples training rows (they were trained on).
    engine = make_engine(database_url)
    try:
        _upgrade_to(engine, "0003")
        with engine.begin() as c:
            c.execute(
                text(
                    "INSERT INTO model_versions (version, head, head_sha256, backbone_identity, "
                    "categories, hidden_sizes, params, report, created_at) "
                    "VALUES (1, :h, 'x', 'bb', '[\"a\", \"b\"]', '[4]', 10, '{}', :t)"
                ),
                {"h": b"head", "t": _t()},
            )
            c.execute(
                text("INSERT INTO categories (id, name, created_at) VALUES (1, 'a', :t)"),
                {"t": _t()},
            )
            for i in range(3):
                c.execute(
                    text(
                        "INSERT INTO examples (id, category_id, source, features, feature_dim, "
                        "feature_identity, split, created_at, learned_version) "
                        "VALUES (:id, 1, 'teach', :f, 1, 'bb', 'train', :t, 1)"
                    ),
                    {"id": f"e{i}", "f": b"\x00\x00\x80\x3f", "t": _t()},
                )
            c.execute(
                text(
                    "INSERT INTO recognitions (id, features, feature_dim, feature_identity, "
                    "label, confidence, model_version, created_at) "
                    "VALUES ('r1', :f, 1, 'bb', 'a', 0.9, 1, :t)"
                ),
                {"f": b"\x00\x00\x80\x3f", "t": _t()},
            )
        run_migrations(engine)
        assert _schema_diffs(engine) == []
        with engine.connect() as c:
            decision = c.execute(text("SELECT decision, decision_reason FROM model_versions")).one()
            examples = c.execute(
                text("SELECT split, deleted_at, learned_version FROM examples")
            ).all()
            category = c.execute(text("SELECT name, deleted_at FROM categories")).one()
            known = c.execute(text("SELECT known FROM recognitions")).scalar_one()
            changes = c.execute(text("SELECT count(*) FROM category_changes")).scalar_one()
        assert decision[0] == "promoted" and "0004" in decision[1]
        assert examples == [("train", None, 1)] * 3
        assert tuple(category) == ("a", None) and known is None and changes == 0
        with pytest.raises(Exception, match=r"(?i)check"), engine.begin() as c:
            c.execute(text("UPDATE model_versions SET decision = 'bogus'"))
    finally:
        engine.dispose()


def test_a_0004_database_upgrades_to_0005_keeping_every_version_weight(database_url: str) -> None:
    # Revision 0005 adds retention columns: no version is pinned or pruned by the upgrade, and
    # every head and novelty blob is kept byte for byte.
    engine = make_engine(database_url)
    try:
        _upgrade_to(engine, "0004")
        with engine.begin() as c:
            for v in (1, 2):
                c.execute(
                    text(
                        "INSERT INTO model_versions (version, head, head_sha256, "
                        "backbone_identity, categories, hidden_sizes, params, report, "
                        "created_at, novelty, decision) VALUES (:v, :h, 'x', 'bb', "
                        "'[\"a\", \"b\"]', '[4]', 10, '{}', :t, :n, 'promoted')"
                    ),
                    {"v": v, "h": b"head%d" % v, "n": b"novelty%d" % v, "t": _t()},
                )
        run_migrations(engine)
        assert _schema_diffs(engine) == []
        with engine.connect() as c:
            rows = c.execute(
                text(
                    "SELECT version, head, novelty, pinned, pruned_at FROM model_versions "
                    "ORDER BY version"
                )
            ).all()
        assert [tuple(r) for r in rows] == [
            (1, b"head1", b"novelty1", False, None),
            (2, b"head2", b"novelty2", False, None),
        ]
    finally:
        engine.dispose()


def test_a_0005_database_upgrades_to_0006_with_its_covering_indexes(database_url: str) -> None:
    # Revision 0006 adds only indexes: every version and example is kept as it was.
    engine = make_engine(database_url)
    try:
        _upgrade_to(engine, "0005")
        with engine.begin() as c:
            c.execute(
                text(
                    "INSERT INTO model_versions (version, head, head_sha256, backbone_identity, "
                    "categories, hidden_sizes, params, report, created_at, novelty, decision, "
                    "pinned) VALUES (1, :h, 'x', 'bb', '[\"a\", \"b\"]', '[4]', 10, '{}', :t, "
                    ":n, 'held', :p)"
                ),
                {"h": b"head1", "n": b"novelty1", "t": _t(), "p": True},
            )
        run_migrations(engine)
        assert _schema_diffs(engine) == []
        indexes = {
            table: {i["name"] for i in inspect(engine).get_indexes(table)}
            for table in ("examples", "model_versions")
        }
        assert "ix_examples_sampling" in indexes["examples"]
        assert "ix_model_versions_retention" in indexes["model_versions"]
        with engine.connect() as c:
            row = c.execute(
                text("SELECT version, head, novelty, decision, pinned FROM model_versions")
            ).one()
        assert tuple(row) == (1, b"head1", b"novelty1", "held", True)
    finally:
        engine.dispose()


def test_a_0006_database_upgrades_to_0007_with_its_examples_grouped_by_teach(
    database_url: str,
) -> None:
    """Examples stored before teaches had ids: one request wrote its examples with one
    ``created_at`` and one category, so those that share both become one teach."""
    engine = make_engine(database_url)
    first, second = datetime(2026, 3, 1, 12, 0, 0, 1), datetime(2026, 3, 1, 12, 0, 0, 2)
    rows = [  # (id, category, created_at, source)
        ("e3", 1, first, "teach"),
        ("e1", 1, first, "teach"),
        ("e2", 1, first, "teach"),
        ("e4", 1, second, "teach"),
        ("e5", 2, first, "teach"),
        ("e6", 1, first, "correct"),
    ]
    try:
        _upgrade_to(engine, "0006")
        with engine.begin() as c:
            for cid, name in ((1, "a"), (2, "b")):
                c.execute(
                    text("INSERT INTO categories (id, name, created_at) VALUES (:i, :n, :t)"),
                    {"i": cid, "n": name, "t": _t()},
                )
            for example_id, cid, created, source in rows:
                c.execute(
                    text(
                        "INSERT INTO examples (id, category_id, source, features, feature_dim, "
                        "feature_identity, split, created_at) "
                        "VALUES (:id, :c, :s, :f, 1, 'bb', 'train', :t)"
                    ),
                    {
                        "id": example_id,
                        "c": cid,
                        "s": source,
                        "f": b"\x00\x00\x80\x3f",
                        "t": created,
                    },
                )
        run_migrations(engine)
        assert _schema_diffs(engine) == []
        with engine.connect() as c:
            teach_of = dict(c.execute(text("SELECT id, teach_id FROM examples")).all())
        assert teach_of == {"e1": "e1", "e2": "e1", "e3": "e1", "e4": "e4", "e5": "e5", "e6": "e6"}
    finally:
        engine.dispose()
