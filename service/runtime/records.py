"""What the runtime answers with: jobs, model versions, categories, changes, examples and
recognitions as plain records, read from the database rows.

The HTTP layer turns each into its response schema (``Schema.model_validate(record,
from_attributes=True)``, :mod:`service.api.schemas`); the CLI prints them the same way. Nothing
here knows about HTTP, and the database-only CLI commands (``den3d models list``) can read them
without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from storage.tables import CategoryChange


@dataclass(frozen=True)
class JobRecord:
    id: str
    kind: str
    status: str
    base_version: int | None
    result_version: int | None
    outcome: str | None
    attempts: int
    error: str | None
    message: str | None
    report: dict[str, Any] | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None

    @classmethod
    def of(cls, row: Any) -> JobRecord:
        """A stored job (``storage.tables.Job``)."""
        return cls(
            id=row.id,
            kind=row.kind,
            status=row.status,
            base_version=row.base_version,
            result_version=row.result_version,
            outcome=row.outcome,
            attempts=row.attempts,
            error=row.error,
            message=row.message,
            report=row.report,
            created_at=row.created_at,
            started_at=row.started_at,
            finished_at=row.finished_at,
        )


@dataclass(frozen=True)
class ChangeRecord:
    """A change to what den3d knows, asked for by someone: it makes a new version."""

    id: int
    kind: str
    category: str
    target: str | None
    example_ids: list[str]
    purge: bool
    examples_affected: int
    requested_by: str
    created_at: datetime
    job_id: str | None
    applied_version: int | None

    @classmethod
    def of(cls, row: CategoryChange) -> ChangeRecord:
        return cls(
            id=row.id,
            kind=row.kind,
            category=row.category,
            target=row.target,
            example_ids=list(row.example_ids or []),
            purge=bool(row.purge),
            examples_affected=row.examples_affected,
            requested_by=row.requested_by,
            created_at=row.created_at,
            job_id=row.job_id,
            applied_version=row.applied_version,
        )


@dataclass(frozen=True)
class VersionRecord:
    """A stored model version as listed (no head bytes)."""

    version: int
    parent_version: int | None
    categories: list[str]
    hidden_sizes: list[int]
    params: int
    validation_accuracy: float | None
    backbone_identity: str
    head_sha256: str
    job_id: str | None
    created_at: datetime
    decision: str | None
    decision_reason: str | None
    pinned: bool
    pruned_at: datetime | None

    @classmethod
    def of(cls, row: Any) -> VersionRecord:
        """A stored model version (``storage.tables.ModelVersion``)."""
        return cls(
            version=row.version,
            parent_version=row.parent_version,
            categories=list(row.categories),
            hidden_sizes=list(row.hidden_sizes),
            params=row.params,
            validation_accuracy=row.validation_accuracy,
            backbone_identity=row.backbone_identity,
            head_sha256=row.head_sha256,
            job_id=row.job_id,
            created_at=row.created_at,
            decision=row.decision,
            decision_reason=row.decision_reason,
            pinned=bool(row.pinned),
            pruned_at=row.pruned_at,
        )


@dataclass(frozen=True)
class VersionDetail(VersionRecord):
    """A version with what it learned, how it was judged and what it applies."""

    active: bool = False
    report: dict[str, Any] | None = None
    novelty: dict[str, Any] | None = None
    evaluation: dict[str, Any] | None = None
    changes: list[ChangeRecord] = field(default_factory=list)
    learned_by: str | None = None
    shadow: dict[str, Any] | None = None


@dataclass(frozen=True)
class VersionList:
    active_version: int | None
    versions: list[VersionRecord]


@dataclass(frozen=True)
class CategoryRecord:
    name: str
    example_count: int
    first_taught_at: datetime | None
    created_at: datetime
    output_index: int | None
    #: ``learned``, ``pending`` or ``not_learned`` (None: no training example)
    state: str | None
    note: str | None


@dataclass(frozen=True)
class ExampleRecord:
    id: str
    source: str
    held_out: bool
    created_at: datetime
    learned_version: int | None
    recognition_id: str | None
    views_url: str | None
    teach_id: str | None


@dataclass(frozen=True)
class ExamplePage:
    category: str
    total: int
    examples: list[ExampleRecord]


@dataclass(frozen=True)
class RecognitionRecord:
    """A stored recognition, as the recent-recognitions list shows it."""

    id: str
    label: str
    confidence: float
    known: bool | None
    model_version: int | None
    created_at: datetime
    views_url: str | None
