"""Stored jobs and model versions as the API's schemas (:mod:`service.schemas`).

Kept apart from :mod:`service.core` so that the database-only CLI commands (``den3d models
list``, ``den3d jobs list``) need not import torch and the models package to print rows.
"""

from __future__ import annotations

from typing import Any

from service.schemas import Job, ModelVersion


def job_record(job: Any) -> Job:
    """A stored job (``storage.tables.Job``) as the API shows it."""
    return Job.model_validate(job, from_attributes=True)


def version_record(row: Any) -> ModelVersion:
    """A stored model version (``storage.tables.ModelVersion``) as the API lists it."""
    return ModelVersion.model_validate(row, from_attributes=True)
