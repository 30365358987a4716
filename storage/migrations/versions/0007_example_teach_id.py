"""Examples remember the teach that stored them: ``examples.teach_id``.

One teach (or correct) request stores one or several examples; forgetting that request's
examples is one change and one new version (``DELETE /v1/teaches/{teach_id}``) instead of one
per example. New examples get the id the teach answers with. Examples stored before this
revision are grouped as they were stored: one request wrote its examples in one statement
with one ``created_at`` and one category, so the examples sharing both (and their source) get
the smallest of their ids as the teach id.

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add the column and its index; group the stored examples by the request that wrote them."""
    # A plain ADD COLUMN: SQLite adds it in place (a batch would copy every row and blob).
    op.add_column("examples", sa.Column("teach_id", sa.String(length=36), nullable=True))
    op.create_index("ix_examples_teach_id", "examples", ["teach_id"])
    op.execute(
        "UPDATE examples SET teach_id = (SELECT MIN(same.id) FROM examples AS same "
        "WHERE same.category_id = examples.category_id "
        "AND same.created_at = examples.created_at AND same.source = examples.source)"
    )


def downgrade() -> None:
    """Drop them."""
    op.drop_index("ix_examples_teach_id", table_name="examples")
    with op.batch_alter_table("examples") as batch:
        batch.drop_column("teach_id")
