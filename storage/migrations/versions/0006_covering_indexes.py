"""Covering indexes for the learner's per-job queries, so their cost stays flat at 1,000 categories.

SQLite stores a row's columns in order, and a large blob in a chain of overflow pages. A
query that reads a column stored *after* a blob walks that chain for every row it looks at:
``examples.split``, ``learned_version`` and ``deleted_at`` come after the ``views`` PNG triplet
and the features, ``model_versions.decision`` and ``pruned_at`` after the head and novelty
blobs. At 1,000 categories (7,000 examples, tens of versions of tens of MB) every learn job
paid for that several times: listing the example ids to sample took ~200 ms, counting them
~140 ms (``docs/bench/sqlite_scan_cost.py``). An index that holds every column such a query
needs is read instead of the rows (12 ms and 4 ms there). PostgreSQL keeps large values out of
line (TOAST), so there the indexes only help the planner.

- ``ix_examples_sampling``: ``(feature_identity, split, category_id, learned_version,
  deleted_at, id)``: the ids and counts per category that rehearsal, the novelty bank and the
  gate's held-out rows read.
- ``ix_model_versions_retention``: ``(decision, pinned, pruned_at)`` (the version is the row
  id on SQLite): the retention prune and the newest held / candidate version.

Only indexes: every version and example is kept as it is.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

EXAMPLE_COLUMNS = [
    "feature_identity",
    "split",
    "category_id",
    "learned_version",
    "deleted_at",
    "id",
]
VERSION_COLUMNS = ["decision", "pinned", "pruned_at"]


def upgrade() -> None:
    """Create the two indexes."""
    op.create_index("ix_examples_sampling", "examples", EXAMPLE_COLUMNS)
    op.create_index("ix_model_versions_retention", "model_versions", VERSION_COLUMNS)


def downgrade() -> None:
    """Drop them."""
    op.drop_index("ix_model_versions_retention", table_name="model_versions")
    op.drop_index("ix_examples_sampling", table_name="examples")
