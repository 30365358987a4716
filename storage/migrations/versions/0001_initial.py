"""Initial schema: categories, examples, model versions, jobs, idempotency, recognitions.

Hand-written to match ``storage/tables.py``; ``tests/storage/test_migrations.py`` checks that
the migrated database and the ORM metadata do not drift apart.

Revision ID: 0001
Revises:
Create Date: 2025-01-01
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _tz() -> sa.DateTime:
    # storage.tables.UTCDateTime stores through DateTime(timezone=True).
    return sa.DateTime(timezone=True)


def upgrade() -> None:
    """Create every table of the first release."""
    op.create_table(
        "categories",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("first_taught_at", _tz(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_categories"),
        sa.UniqueConstraint("name", name="uq_categories_name"),
    )
    op.create_table(
        "model_versions",
        sa.Column("version", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("parent_version", sa.Integer(), nullable=True),
        sa.Column("head", sa.LargeBinary(), nullable=False),
        sa.Column("head_sha256", sa.String(length=64), nullable=False),
        sa.Column("backbone_identity", sa.String(length=256), nullable=False),
        sa.Column("categories", sa.JSON(), nullable=False),
        sa.Column("hidden_sizes", sa.JSON(), nullable=False),
        sa.Column("params", sa.Integer(), nullable=False),
        sa.Column("validation_accuracy", sa.Double(), nullable=True),
        sa.Column("report", sa.JSON(), nullable=False),
        sa.Column("job_id", sa.String(length=36), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.ForeignKeyConstraint(
            ["parent_version"],
            ["model_versions.version"],
            name="fk_model_versions_parent_version_model_versions",
        ),
        sa.PrimaryKeyConstraint("version", name="pk_model_versions"),
        sqlite_autoincrement=True,
    )
    op.create_table(
        "active_version",
        sa.Column("id", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("updated_at", _tz(), nullable=False),
        sa.Column("updated_by", sa.String(length=200), nullable=False),
        sa.CheckConstraint("id = 1", name="ck_active_version_singleton"),
        sa.ForeignKeyConstraint(
            ["version"], ["model_versions.version"], name="fk_active_version_version_model_versions"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_active_version"),
    )
    op.create_table(
        "jobs",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("base_version", sa.Integer(), nullable=True),
        sa.Column("result_version", sa.Integer(), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("max_attempts", sa.Integer(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("report", sa.JSON(), nullable=True),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("worker_id", sa.String(length=200), nullable=True),
        sa.Column("lease_expires_at", _tz(), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("started_at", _tz(), nullable=True),
        sa.Column("finished_at", _tz(), nullable=True),
        sa.CheckConstraint("kind IN ('learn', 'reembed')", name="ck_jobs_kind"),
        sa.CheckConstraint(
            "status IN ('queued', 'running', 'succeeded', 'failed')", name="ck_jobs_status"
        ),
        sa.ForeignKeyConstraint(
            ["base_version"], ["model_versions.version"], name="fk_jobs_base_version_model_versions"
        ),
        sa.ForeignKeyConstraint(
            ["result_version"],
            ["model_versions.version"],
            name="fk_jobs_result_version_model_versions",
        ),
        sa.PrimaryKeyConstraint("id", name="pk_jobs"),
    )
    op.create_index("ix_jobs_status_created_at", "jobs", ["status", "created_at"])
    op.create_table(
        "examples",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("category_id", sa.Integer(), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("views", sa.LargeBinary(), nullable=True),
        sa.Column("views_media_type", sa.String(length=128), nullable=True),
        sa.Column("features", sa.LargeBinary(), nullable=False),
        sa.Column("feature_dim", sa.Integer(), nullable=False),
        sa.Column("feature_identity", sa.String(length=256), nullable=False),
        sa.Column("split", sa.String(length=8), nullable=False),
        sa.Column("idempotency_key", sa.String(length=200), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.Column("learned_version", sa.Integer(), nullable=True),
        sa.Column("job_id", sa.String(length=36), nullable=True),
        sa.CheckConstraint("source IN ('teach', 'correct', 'import')", name="ck_examples_source"),
        sa.CheckConstraint("split IN ('train', 'val')", name="ck_examples_split"),
        sa.CheckConstraint("feature_dim > 0", name="ck_examples_feature_dim_positive"),
        sa.ForeignKeyConstraint(
            ["category_id"], ["categories.id"], name="fk_examples_category_id_categories"
        ),
        sa.ForeignKeyConstraint(
            ["learned_version"],
            ["model_versions.version"],
            name="fk_examples_learned_version_model_versions",
        ),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], name="fk_examples_job_id_jobs"),
        sa.PrimaryKeyConstraint("id", name="pk_examples"),
    )
    op.create_index(
        "ix_examples_category_id_feature_identity", "examples", ["category_id", "feature_identity"]
    )
    op.create_index(
        "ix_examples_feature_identity_learned_version",
        "examples",
        ["feature_identity", "learned_version"],
    )
    op.create_table(
        "idempotency_records",
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("scope", sa.String(length=32), nullable=False),
        sa.Column("request_sha256", sa.String(length=64), nullable=False),
        sa.Column("response", sa.JSON(), nullable=False),
        sa.Column("status_code", sa.Integer(), nullable=False),
        sa.Column("created_at", _tz(), nullable=False),
        sa.PrimaryKeyConstraint("key", "scope", name="pk_idempotency_records"),
    )
    op.create_table(
        "recognitions",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("features", sa.LargeBinary(), nullable=False),
        sa.Column("feature_dim", sa.Integer(), nullable=False),
        sa.Column("feature_identity", sa.String(length=256), nullable=False),
        sa.Column("views_png", sa.LargeBinary(), nullable=True),
        sa.Column("label", sa.String(length=64), nullable=False),
        sa.Column("confidence", sa.Double(), nullable=False),
        sa.Column("model_version", sa.Integer(), nullable=True),
        sa.Column("created_at", _tz(), nullable=False),
        sa.ForeignKeyConstraint(
            ["model_version"],
            ["model_versions.version"],
            name="fk_recognitions_model_version_model_versions",
        ),
        sa.PrimaryKeyConstraint("id", name="pk_recognitions"),
    )
    op.create_index("ix_recognitions_created_at", "recognitions", ["created_at"])


def downgrade() -> None:
    """Drop every table (children before parents)."""
    op.drop_index("ix_recognitions_created_at", table_name="recognitions")
    op.drop_table("recognitions")
    op.drop_table("idempotency_records")
    op.drop_index("ix_examples_feature_identity_learned_version", table_name="examples")
    op.drop_index("ix_examples_category_id_feature_identity", table_name="examples")
    op.drop_table("examples")
    op.drop_index("ix_jobs_status_created_at", table_name="jobs")
    op.drop_table("jobs")
    op.drop_table("active_version")
    op.drop_table("model_versions")
    op.drop_table("categories")
