"""Version retention: pinned versions, and versions whose weights were pruned.

Upgrades a database made by revision 0004 in place: every version keeps its weights, and
nothing is pinned or pruned by the upgrade itself. From then on the worker keeps the weights
(head and novelty blobs) of the newest ``DEN3D_VERSION_KEEP_WEIGHTS`` versions, the active one,
the pinned ones and those waiting for an admin (held, candidate); older versions keep their row
(categories, report, evaluation, digest: the history) but their blobs are emptied and
``pruned_at`` says when. At 1,000 categories a version is tens of MB; without a bound the
database would grow with the square of the categories taught one by one.

- ``model_versions.pinned``: an admin asked to keep this version's weights (never pruned).
- ``model_versions.pruned_at``: when the retention policy removed its weights (NULL: kept).

``ADD COLUMN`` on both engines, as in revisions 0002 and 0004.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add ``model_versions.pinned`` (false for every existing version) and ``pruned_at``."""
    op.add_column(
        "model_versions",
        sa.Column("pinned", sa.Boolean(), nullable=False, server_default=sa.false()),
    )
    op.add_column(
        "model_versions", sa.Column("pruned_at", sa.DateTime(timezone=True), nullable=True)
    )


def downgrade() -> None:
    """Drop the two columns (pins are forgotten; pruned versions stay without weights)."""
    with op.batch_alter_table("model_versions", recreate="never") as batch:
        batch.drop_column("pruned_at")
        batch.drop_column("pinned")
