"""Moving a store to a new feature pipeline without going dark.

When the configured pipeline (``DEN3D_VIEW_FUSION``, an int8 ``DEN3D_BACKBONE_RUNTIME``) differs
from the one the active version was learned with:

1. the API keeps serving the active version with its own pipeline (service/runtime/pipelines.py);
2. the learning worker queues a job that re-embeds the kept originals with the new pipeline
   (service/learning/reembed.py), learns a fresh head on every example and scores it through the
   promotion gate against the active head, which reads the same held-out examples embedded
   with its own pipeline (:class:`OtherPipelineHead`);
3. once that head is promoted, every API process swaps it in and releases the old pipeline.

Until then ``/readyz`` and the dashboard show :func:`upgrade_status`. Examples stored without
their original views cannot be re-embedded: then nothing is re-embedded automatically and the
status says why and names ``den3d reembed``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from sqlalchemy.orm import Session

from models.den import DenHead
from storage import example_repository, job_repository, model_repository
from storage.example_repository import IdentityCount
from storage.tables import Decision, JobStatus

UpgradeState = Literal["re-embedding", "learning", "held", "blocked"]


@dataclass(frozen=True)
class UpgradeStatus:
    """Where a move to the configured feature pipeline stands (the ``Upgrade`` schema)."""

    state: UpgradeState
    serving_version: int
    serving_pipeline: str
    target_pipeline: str
    examples: int
    reembedded: int
    detail: str


def blocked_reason(
    counts: Sequence[IdentityCount], target: str, *, serving_version: int, keep_setting: str
) -> str | None:
    """Why the stored examples cannot be moved to ``target`` automatically; None if they can.

    Some examples of another pipeline kept no original views while others did: re-embedding
    the others alone would learn a head without them, which only an operator may decide.
    """
    others = [c for c in counts if c.identity != target]
    without = sum(c.without_views for c in others)
    kept = sum(c.with_views for c in others)
    if not without or not kept:
        return None
    return (
        f"{without} stored examples kept no original views, so they cannot be re-embedded "
        f"for the new feature pipeline and nothing is re-embedded automatically; version "
        f"{serving_version} keeps serving with the pipeline it was learned with. Run "
        f"`den3d reembed` to re-embed the {kept} that kept theirs (a head is then learned "
        f"without the others), or set {keep_setting} to stay on the old pipeline"
    )


def upgrade_status(
    session: Session,
    *,
    serving_version: int,
    serving_pipeline: str,
    target_pipeline: str,
    keep_setting: str,
) -> UpgradeStatus:
    """What the move from ``serving_pipeline`` (the active version's) to ``target_pipeline``
    is doing, read from the examples' identities and the versions learned for the target."""
    counts = example_repository.identity_counts(session)
    total = sum(c.total for c in counts)
    done = sum(c.total for c in counts if c.identity == target_pipeline)
    left = sum(c.with_views for c in counts if c.identity != target_pipeline)

    def status(state: UpgradeState, detail: str) -> UpgradeStatus:
        return UpgradeStatus(
            state, serving_version, serving_pipeline, target_pipeline, total, done, detail
        )

    blocked = blocked_reason(
        counts, target_pipeline, serving_version=serving_version, keep_setting=keep_setting
    )
    if blocked is not None:
        return status("blocked", blocked)
    newest = model_repository.newest_of_identity(session, target_pipeline, above=serving_version)
    failed = _last_failure(session)
    if failed is not None:
        return status(
            "re-embedding" if left else "learning",
            f"the last upgrade job failed ({failed}); version {serving_version} keeps serving "
            "with its own pipeline, and the next teach or worker start tries again (the "
            "worker's log says more; `den3d reembed` re-embeds by hand)",
        )
    if left:
        return status(
            "re-embedding",
            f"re-embedding the stored examples for the new feature pipeline ({done} of {total} "
            f"done); version {serving_version} keeps serving with the pipeline it was learned "
            "with until a head learned on them is promoted",
        )
    if not done and total:
        return status(
            "blocked",
            f"none of the {total} stored examples kept its original views, so none can be "
            "re-embedded for the new feature pipeline (`den3d reembed` re-embeds kept "
            f"originals only); version {serving_version} keeps serving with its own pipeline. "
            f"Teach the categories again, or set {keep_setting} to stay on the old pipeline",
        )
    if newest is not None and newest.decision in (Decision.HELD.value, Decision.CANDIDATE.value):
        return status(
            "held",
            f"version {newest.version}, learned on the re-embedded examples, was "
            f"{newest.decision} by the promotion gate ({newest.decision_reason}); version "
            f"{serving_version} keeps serving with its own pipeline: activate version "
            f"{newest.version} to finish the upgrade, or teach and a new head is learned",
        )
    return status(
        "learning",
        f"{done} of {total} examples are re-embedded for the new feature pipeline; a head is "
        f"learned on them and goes through the promotion gate, and version {serving_version} "
        "keeps serving with its own pipeline until it is promoted",
    )


def _last_failure(session: Session) -> str | None:
    """The first line of the newest job's error, when the newest job failed."""
    newest = job_repository.list_jobs(session, limit=1)
    if not newest or newest[0].status != JobStatus.FAILED.value:
        return None
    return (newest[0].error or "no error recorded").splitlines()[0][:300]


class OtherPipelineHead:
    """The active head of another feature pipeline, as the promotion gate calls it.

    The gate hands both heads the same held-out rows, embedded with the new pipeline. This head
    answers each row it was given the old pipeline's features of (``rows``: the new row's bytes
    -> the same example's old-pipeline features) with the wrapped head; a row it has none of
    gets equal probabilities (the old head cannot read the new features: no opinion).
    """

    def __init__(self, head: DenHead, rows: Mapping[bytes, np.ndarray]) -> None:
        self.head = head
        self._rows = dict(rows)

    @property
    def categories(self) -> list[str]:
        return list(self.head.categories)

    @property
    def num_categories(self) -> int:
        return int(self.head.num_categories)

    @property
    def feature_dim(self) -> int:
        return int(self.head.feature_dim)

    def predict(self, features: np.ndarray) -> np.ndarray:
        x = np.asarray(features, dtype=np.float32)
        n = self.num_categories
        out = np.full((len(x), n), 1.0 / max(n, 1), dtype=np.float32)
        known = [i for i, row in enumerate(x) if row.tobytes() in self._rows]
        if known:
            old = np.stack([self._rows[x[i].tobytes()] for i in known])
            out[known] = self.head.predict(old)
        return out


def lost_categories(candidate: DenHead, active: DenHead, live: Sequence[str]) -> list[str]:
    """Categories the active head knows, that still have live examples, the candidate lacks."""
    kept = set(candidate.categories)
    alive = set(live)
    return sorted(c for c in active.categories if c not in kept and c in alive)
