"""Worker heartbeats (which learning workers are alive) and the outcome of a succeeded job.

Upgrades a database made by revision 0001 in place: every row is kept. ``jobs.outcome`` is
filled in for jobs that already succeeded, from what the worker wrote then (a version means
"learned"; the message of the first-category case means "waiting for a second category").
``ADD COLUMN`` is used on both engines rather than a batch rebuild: rebuilding ``jobs`` on
SQLite would drop a table that ``examples`` references while foreign keys are enforced.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_OUTCOMES = "outcome IN ('learned', 'waiting_for_second_category', 'nothing_to_learn')"


def upgrade() -> None:
    """Add ``worker_heartbeats`` and ``jobs.outcome`` (back-filled for finished jobs)."""
    op.create_table(
        "worker_heartbeats",
        sa.Column("worker_id", sa.String(length=200), nullable=False),
        sa.Column("host", sa.String(length=255), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("job_id", sa.String(length=36), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_beat_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("state IN ('idle', 'busy')", name="ck_worker_heartbeats_state"),
        sa.PrimaryKeyConstraint("worker_id", name="pk_worker_heartbeats"),
    )
    op.create_index("ix_worker_heartbeats_last_beat_at", "worker_heartbeats", ["last_beat_at"])
    op.add_column(
        "jobs",
        sa.Column(
            "outcome",
            sa.String(length=32),
            sa.CheckConstraint(_OUTCOMES, name="ck_jobs_outcome"),
            nullable=True,
        ),
    )
    jobs = sa.table(
        "jobs",
        sa.column("status", sa.String),
        sa.column("kind", sa.String),
        sa.column("result_version", sa.Integer),
        sa.column("message", sa.Text),
        sa.column("outcome", sa.String),
    )
    succeeded_learn = sa.and_(jobs.c.status == "succeeded", jobs.c.kind == "learn")
    op.execute(
        jobs.update()
        .where(succeeded_learn, jobs.c.result_version.is_not(None))
        .values(outcome="learned")
    )
    op.execute(
        jobs.update()
        .where(
            succeeded_learn,
            jobs.c.result_version.is_(None),
            jobs.c.message.like("a model needs two categories%"),
        )
        .values(outcome="waiting_for_second_category")
    )
    op.execute(
        jobs.update()
        .where(succeeded_learn, jobs.c.outcome.is_(None))
        .values(outcome="nothing_to_learn")
    )


def downgrade() -> None:
    """Drop what :func:`upgrade` added (the outcome values are lost)."""
    with op.batch_alter_table("jobs", recreate="never") as batch:
        batch.drop_column("outcome")
    op.drop_index("ix_worker_heartbeats_last_beat_at", table_name="worker_heartbeats")
    op.drop_table("worker_heartbeats")
