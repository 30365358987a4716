"""Undo as new versions, and candidates gated on held-out data.

Upgrades a database made by revision 0003 in place: every version, example, category and
recognition is kept and nothing is re-learned.

- ``category_changes``: the forgets, renames and merges admins ask for; the worker applies them
  to the head and records the version that did.
- ``categories.deleted_at``, ``examples.deleted_at``: tombstones. ``examples.recognition_id``:
  the recognition a ``correct`` example was made from (NULL for examples stored before).
- ``model_versions.decision`` / ``decision_reason`` / ``evaluation`` / ``requested_by``: a new
  version is promoted, held or left a candidate. Versions learned before were all activated on
  learning: they are back-filled ``promoted`` with a reason saying so.
- ``recognitions.known``: the answer's ``known`` (NULL before).

Held-out examples use the ``examples.split`` column revision 0001 already had (``val``).
Examples stored before this revision were trained on, so they stay ``train``: only examples
taught from now on are held out.

``ADD COLUMN`` on both engines, as in revision 0002 (a batch rebuild of ``examples`` or
``model_versions`` on SQLite would drop tables others reference).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_DECISIONS = "decision IN ('promoted', 'held', 'candidate', 'discarded')"
_KINDS = "kind IN ('forget_category', 'rename', 'merge', 'forget_examples')"


def upgrade() -> None:
    """Add the change log, the tombstones and the version decision columns."""
    op.create_table(
        "category_changes",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("kind", sa.String(length=24), nullable=False),
        sa.Column("category", sa.String(length=64), nullable=False),
        sa.Column("target", sa.String(length=64), nullable=True),
        sa.Column("example_ids", sa.JSON(), nullable=False),
        sa.Column("purge", sa.Boolean(), nullable=False),
        sa.Column("examples_affected", sa.Integer(), nullable=False),
        sa.Column("requested_by", sa.String(length=200), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("job_id", sa.String(length=36), nullable=True),
        sa.Column("applied_version", sa.Integer(), nullable=True),
        sa.CheckConstraint(_KINDS, name="ck_category_changes_kind"),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], name="fk_category_changes_job_id_jobs"),
        sa.ForeignKeyConstraint(
            ["applied_version"],
            ["model_versions.version"],
            name="fk_category_changes_applied_version_model_versions",
        ),
        sa.PrimaryKeyConstraint("id", name="pk_category_changes"),
        sqlite_autoincrement=True,
    )
    op.create_index("ix_category_changes_applied_version", "category_changes", ["applied_version"])
    op.add_column("categories", sa.Column("deleted_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("examples", sa.Column("deleted_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("examples", sa.Column("recognition_id", sa.String(length=36), nullable=True))
    op.create_index("ix_examples_recognition_id", "examples", ["recognition_id"])
    op.add_column(
        "model_versions",
        sa.Column(
            "decision",
            sa.String(length=16),
            sa.CheckConstraint(_DECISIONS, name="ck_model_versions_decision"),
            nullable=True,
        ),
    )
    op.add_column("model_versions", sa.Column("decision_reason", sa.Text(), nullable=True))
    op.add_column("model_versions", sa.Column("evaluation", sa.JSON(), nullable=True))
    op.add_column("model_versions", sa.Column("requested_by", sa.String(length=200), nullable=True))
    op.add_column("recognitions", sa.Column("known", sa.Boolean(), nullable=True))
    versions = sa.table(
        "model_versions", sa.column("decision", sa.String), sa.column("decision_reason", sa.Text)
    )
    op.execute(
        versions.update().values(
            decision="promoted",
            decision_reason="learned before revision 0004: activated on learning, not gated",
        )
    )


def downgrade() -> None:
    """Drop what :func:`upgrade` added (changes, tombstones and decisions are lost)."""
    with op.batch_alter_table("recognitions", recreate="never") as batch:
        batch.drop_column("known")
    with op.batch_alter_table("model_versions", recreate="never") as batch:
        batch.drop_column("requested_by")
        batch.drop_column("evaluation")
        batch.drop_column("decision_reason")
        batch.drop_column("decision")
    op.drop_index("ix_examples_recognition_id", table_name="examples")
    with op.batch_alter_table("examples", recreate="never") as batch:
        batch.drop_column("recognition_id")
        batch.drop_column("deleted_at")
    with op.batch_alter_table("categories", recreate="never") as batch:
        batch.drop_column("deleted_at")
    op.drop_index("ix_category_changes_applied_version", table_name="category_changes")
    op.drop_table("category_changes")
