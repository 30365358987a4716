"""Stored jobs and model versions as the plain dicts the API and the CLI show.

Kept apart from :mod:`service.core` so that the database-only CLI commands (``den3d models
list``, ``den3d jobs list``) need not import torch and the models package to print rows.
"""

from __future__ import annotations

from typing import Any


def job_to_dict(job: Any) -> dict[str, Any]:
    return {
        "id": job.id,
        "kind": job.kind,
        "status": job.status,
        "base_version": job.base_version,
        "result_version": job.result_version,
        "outcome": job.outcome,
        "attempts": job.attempts,
        "error": job.error,
        "message": job.message,
        "report": job.report,
        "created_at": job.created_at,
        "started_at": job.started_at,
        "finished_at": job.finished_at,
    }


def version_to_dict(row: Any) -> dict[str, Any]:
    return {
        "version": row.version,
        "parent_version": row.parent_version,
        "categories": list(row.categories),
        "hidden_sizes": list(row.hidden_sizes),
        "params": row.params,
        "validation_accuracy": row.validation_accuracy,
        "backbone_identity": row.backbone_identity,
        "head_sha256": row.head_sha256,
        "job_id": row.job_id,
        "created_at": row.created_at,
    }
