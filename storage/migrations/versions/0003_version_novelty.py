"""A model version's novelty model: the calibrated "I don't know" of that head.

Upgrades a database made by revision 0002 in place: every version is kept and keeps serving;
versions learned before this revision have no novelty model (NULL) and answer ``known`` by the
softmax rule they were served with until a new version is learned.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add ``model_versions.novelty`` (safetensors bytes), its digest and its summary."""
    op.add_column("model_versions", sa.Column("novelty", sa.LargeBinary(), nullable=True))
    op.add_column(
        "model_versions", sa.Column("novelty_sha256", sa.String(length=64), nullable=True)
    )
    op.add_column("model_versions", sa.Column("novelty_summary", sa.JSON(), nullable=True))


def downgrade() -> None:
    """Drop the novelty columns (the versions' heads are untouched)."""
    with op.batch_alter_table("model_versions", recreate="never") as batch:
        batch.drop_column("novelty_summary")
        batch.drop_column("novelty_sha256")
        batch.drop_column("novelty")
