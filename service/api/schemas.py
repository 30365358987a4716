"""Pydantic models of the HTTP API (shared with the client library)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat

from models.limits import MAX_CATEGORY_NAME

#: Longest label (category name) a request may carry (torch-free :mod:`models.limits`).
MAX_LABEL_LENGTH = MAX_CATEGORY_NAME

#: Job and recognition ids: what the service hands out (UUIDs), bounded; anything else, a NUL or
#: a control character included, is refused before it reaches a database or a log line.
MAX_ID_LENGTH = 64
ID_PATTERN = rf"^[A-Za-z0-9-]{{1,{MAX_ID_LENGTH}}}$"


class Problem(BaseModel):
    """RFC 9457 problem details; every error response has this shape."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[dict[str, Any]] | None = None


class ViewsIn(BaseModel):
    """One object as three base64-encoded PNG/JPEG views, about 120 degrees apart."""

    model_config = ConfigDict(extra="forbid")
    views: list[str] = Field(..., description="base64 PNG/JPEG: view_0, view_1, view_2")


class RecognizeIn(ViewsIn):
    # strict: JSON true is not 1
    top_k: int = Field(3, ge=1, strict=True, description="how many ranked labels to return")


class TeachIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    label: str = Field(..., min_length=1, max_length=MAX_LABEL_LENGTH)
    examples: list[ViewsIn] = Field(..., min_length=1)


class CorrectIn(BaseModel):
    """Either a ``recognition_id`` the service kept, or the views themselves, plus the label."""

    model_config = ConfigDict(extra="forbid")
    label: str = Field(..., min_length=1, max_length=MAX_LABEL_LENGTH)
    recognition_id: str | None = Field(
        None,
        min_length=1,
        max_length=MAX_ID_LENGTH,
        pattern=ID_PATTERN,
        description="from /v1/recognize",
    )
    views: list[str] | None = None


class CloudIn(BaseModel):
    """One segmented object as N x 3 points (x, y, z), in any unit and any pose."""

    model_config = ConfigDict(extra="forbid")
    points: list[list[float]] = Field(..., description="[[x, y, z], ...]")
    top_k: int = Field(3, ge=1, strict=True, description="how many ranked labels to return")


class TeachCloudIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    label: str | None = Field(
        None, min_length=1, max_length=MAX_LABEL_LENGTH, description="or ?label="
    )
    points: list[list[float]] = Field(..., description="[[x, y, z], ...]")


class ScoredLabel(BaseModel):
    label: str
    score: float


class Recognition(BaseModel):
    label: str
    confidence: float
    known: bool = Field(
        ...,
        description="false when the object looks like no taught category (novelty above the "
        "version's calibrated threshold): ask to be taught; top_k is still given",
    )
    novelty: float | None = Field(
        None,
        description="1 - the largest cosine to a taught example (higher = more novel); null for "
        "versions learned before novelty models existed (they use the softmax threshold)",
    )
    novelty_threshold: float | None = Field(
        None, description="the version's calibrated threshold: known = novelty <= threshold"
    )
    top_k: list[ScoredLabel]
    model_version: int
    recognition_id: str | None = Field(
        None, description="pass to POST /v1/correct; null if it could not be stored"
    )
    timings_ms: dict[str, float]


class BatchItemIn(BaseModel):
    """One object of a frame: three base64 views, or a segmented point cloud."""

    model_config = ConfigDict(extra="forbid")
    # Types are part of the schema (strict numbers, rows of 3, strings), so a body that breaks
    # them is refused whole (422); what one object's sensor data can get wrong (not 3 views, a
    # view that does not decode, too few points) is that item's own error.
    views: list[str] | None = Field(
        None, description="base64 PNG/JPEG: view_0, view_1, view_2 (exactly 3)"
    )
    points: list[Annotated[list[StrictFloat], Field(min_length=3, max_length=3)]] | None = Field(
        None, description="[[x, y, z], ...]"
    )


class RecognizeBatchIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    items: list[BatchItemIn] = Field(..., min_length=1)
    top_k: int = Field(
        3, ge=1, strict=True, description="how many ranked labels to return per item"
    )


class BatchItemOut(BaseModel):
    """Exactly one of ``result`` and ``error``."""

    result: Recognition | None = None
    error: Problem | None = Field(None, description="why this item was not recognized")


class RecognizeBatchOut(BaseModel):
    items: list[BatchItemOut] = Field(..., description="in the order of the request's items")


JobStatus = Literal["queued", "running", "succeeded", "failed"]
JobOutcome = Literal["learned", "waiting_for_second_category", "nothing_to_learn"]


class Job(BaseModel):
    id: str
    kind: str
    status: JobStatus
    base_version: int | None
    result_version: int | None
    outcome: JobOutcome | None = Field(
        None,
        description=(
            "set when a learn job succeeded: learned (result_version is the new model), "
            "waiting_for_second_category (stored, nothing learned yet: a model needs two "
            "categories), nothing_to_learn (an earlier job learned its examples; "
            "result_version is the version that did)"
        ),
    )
    attempts: int
    error: str | None
    message: str | None
    report: dict[str, Any] | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class TeachAccepted(BaseModel):
    job_id: str
    category: str
    examples_stored: int
    teach_id: str | None = Field(
        None,
        description="this request's examples together: DELETE /v1/teaches/{teach_id} forgets "
        "them in one change (null for a teach stored before teaches had ids)",
    )
    job: Job | None = Field(None, description="the finished job, with ?wait=true")


#: What became of a learned version (revision 0004). ``promoted``: it went live (or was
#: activated by an admin later); ``held``: the ``auto`` policy kept it back because the old
#: categories' held-out accuracy dropped too far; ``candidate``: waiting for an admin (the
#: ``manual`` policy); ``discarded``: an admin turned it down. Null for versions learned before.
Decision = Literal["promoted", "held", "candidate", "discarded"]


class ModelVersion(BaseModel):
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
    decision: Decision | None = Field(
        None, description="promoted, held, candidate or discarded; null for versions before 0004"
    )
    decision_reason: str | None = None
    pinned: bool = Field(
        False, description="an admin pinned it: the retention policy never removes its weights"
    )
    pruned_at: datetime | None = Field(
        None,
        description="when the retention policy (DEN3D_VERSION_KEEP_WEIGHTS) removed its weights; "
        "its record stays, but it can no longer be activated. Null: its weights are kept",
    )


class NoveltySummary(BaseModel):
    """How a version says "I don't know" (models/novelty.py)."""

    kind: str
    threshold: float
    target_false_unknown_rate: float
    achieved_false_unknown_rate: float | None = Field(
        None, description="on the held-out calibration scores; null when uncalibrated"
    )
    calibration_rows: int
    calibrated: bool = Field(..., description="false: too few examples, a fallback threshold")
    calibration_rule: Literal["split", "leave-one-out"] = Field(
        "split",
        description="how banked examples were held out: split (each category split in two by "
        "similarity: new viewpoints) or leave-one-out (new instances); DEN3D_NOVELTY_CALIBRATION",
    )
    banked_examples: int


class CategoryScore(BaseModel):
    n: int = Field(..., description="held-out rows of this category")
    accuracy: float


class HeadScore(BaseModel):
    """One head's top-1 accuracy on the held-out rows."""

    version: int | None = Field(None, description="null: the candidate itself, not yet stored")
    accuracy: float | None = Field(None, description="all held-out rows; null when there are none")
    old_accuracy: float | None = Field(
        None, description="held-out rows of the categories the active version knew"
    )
    per_category: dict[str, CategoryScore] = Field(default_factory=dict)


class Evaluation(BaseModel):
    """A candidate scored against the active version on held-out rows no version trains on."""

    held_out_rows: int
    candidate: HeadScore
    active: HeadScore | None = Field(None, description="null for the first version")
    old_drop_points: float | None = Field(
        None, description="active minus candidate old-category accuracy, in points"
    )
    lost_rows: int | None = Field(
        None,
        description="old-category rows the active version got right and the candidate gets "
        "wrong, net of the reverse",
    )
    confusions: list[dict[str, Any]] = Field(
        default_factory=list,
        description="new categories whose held-out rows the candidate mostly answers as one "
        "old category: {category, answered_as, rows, of} (one object under two names?)",
    )
    look_alikes: list[dict[str, Any]] = Field(
        default_factory=list,
        description="categories whose new examples the active version, before learning them, "
        "answered as one other category, known and confidently: {category, looks_like, rows, "
        "known, of, new, held} (held: more than DEN3D_PROMOTION_LOOKALIKE_SHARE of them)",
    )
    categories_without_held_out: list[str] = Field(
        default_factory=list,
        description="too few examples to hold any out: not gated, taught more to be",
    )
    policy: Literal["auto", "manual"]
    max_old_drop_points: float


class ShadowScore(BaseModel):
    """Live recognitions this API process also answered with the candidate, off the request
    path (``DEN3D_SHADOW_FRACTION``)."""

    compared: int
    agreement: float | None = Field(None, description="share with the same top-1 label")
    active_version: int


class Change(BaseModel):
    """A change to what den3d knows, asked for by someone: it makes a new version."""

    id: int
    kind: Literal["forget_category", "rename", "merge", "forget_examples"]
    category: str = Field(..., description="the category it acts on (its name at the time)")
    target: str | None = Field(None, description="the new name (rename) or the merge target")
    example_ids: list[str] = Field(default_factory=list, description="forget_examples only")
    purge: bool = Field(False, description="examples deleted outright, not tombstoned")
    examples_affected: int
    requested_by: str
    created_at: datetime
    job_id: str | None
    applied_version: int | None = Field(None, description="the first version that applies it")


class ChangeAccepted(BaseModel):
    change: Change
    job: Job | None = Field(None, description="the finished job, with ?wait=true")
    replayed: bool = Field(False, description="the change had already been made: nothing new")


class ChangeList(BaseModel):
    changes: list[Change]


class RenameIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., min_length=1, max_length=MAX_LABEL_LENGTH)


class MergeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    into: str = Field(..., min_length=1, max_length=MAX_LABEL_LENGTH)


class StoredExample(BaseModel):
    id: str
    source: Literal["teach", "correct", "import"]
    held_out: bool = Field(..., description="kept for evaluating candidates; never trained on")
    created_at: datetime
    learned_version: int | None
    recognition_id: str | None = Field(None, description="the recognition a correct came from")
    views_url: str | None = Field(None, description="a PNG montage of its three views")
    teach_id: str | None = Field(
        None, description="the teach or correct that stored it (DELETE /v1/teaches/{teach_id})"
    )


class RecentRecognition(BaseModel):
    id: str
    label: str
    confidence: float
    known: bool | None = Field(None, description="null for recognitions stored before 0004")
    model_version: int | None
    created_at: datetime
    views_url: str | None = Field(None, description="the three views as one PNG, when kept")


class RecognitionList(BaseModel):
    recognitions: list[RecentRecognition]


class ExampleList(BaseModel):
    category: str
    total: int
    examples: list[StoredExample]


class ModelVersionDetail(ModelVersion):
    active: bool
    report: dict[str, Any] | None
    novelty: NoveltySummary | None = Field(
        None, description="null for versions learned before novelty models existed"
    )
    evaluation: Evaluation | None = Field(
        None, description="held-out scores against the version active when it was learned"
    )
    changes: list[Change] = Field(default_factory=list, description="the changes it applies")
    learned_by: str | None = Field(None, description="who asked for what it learned")
    shadow: ShadowScore | None = None


class ModelList(BaseModel):
    active_version: int | None
    versions: list[ModelVersion]


#: Where a category stands with the active version: ``learned`` (it has an output unit),
#: ``pending`` (examples waiting for a learn job, or for a second category), ``not_learned``
#: (its examples were learned only by versions that are not active, after a rollback: the next
#: version leaves it out unless asked to learn it, ``POST /v1/categories/{name}/learn``).
CategoryState = Literal["learned", "pending", "not_learned"]


class Category(BaseModel):
    name: str
    example_count: int
    first_taught_at: datetime | None
    created_at: datetime
    output_index: int | None = Field(None, description="output unit in the active head")
    state: CategoryState | None = Field(
        None, description="learned, pending or not_learned (null: no training example)"
    )
    note: str | None = Field(None, description="what a not_learned category's admin can do")


class LearnAccepted(BaseModel):
    """A category's stored examples were queued to be learned into the next version."""

    category: str
    examples_queued: int = Field(..., description="training examples the next version learns")
    job_id: str
    job: Job | None = Field(None, description="the finished job, with ?wait=true")


class JobList(BaseModel):
    jobs: list[Job]


class CategoryList(BaseModel):
    categories: list[Category]


class Health(BaseModel):
    status: str


class Learning(BaseModel):
    """The learning side of readiness; it never makes ``/readyz`` fail (recognize still works)."""

    status: Literal["ok", "degraded", "unknown"] = Field(
        ...,
        description=(
            "degraded: no learning worker alive (teaches queue, nothing is learned) or den3d "
            "serve gave up restarting its worker; unknown: not read from the database yet"
        ),
    )
    workers_alive: int | None = Field(None, description="workers with a recent heartbeat")
    workers_busy: int | None = None
    jobs_queued: int | None = None
    oldest_queued_job_age_s: float | None = Field(None, description="null when none waits")
    supervisor: Literal["running", "restarting", "given_up", "stopped"] | None = Field(
        None, description="this process's supervised worker (den3d serve); null in a fleet API"
    )
    worker_restarts: int | None = None
    detail: str | None = None
    read_age_s: float | None = Field(
        None, description="age of these numbers (one background read every learning_refresh_s)"
    )


class Upgrade(BaseModel):
    """A move to the configured feature pipeline while the active version serves with its own
    (service/learning/upgrade.py)."""

    state: Literal["re-embedding", "learning", "held", "blocked"] = Field(
        ...,
        description=(
            "re-embedding: the worker embeds the kept originals with the new pipeline; "
            "learning: a head is learned on them and gated; held: the gate held it (activate "
            "it to finish); blocked: examples kept no originals, see detail"
        ),
    )
    serving_version: int = Field(..., description="the active version, on its own pipeline")
    serving_pipeline: str = Field(..., description="its feature identity")
    target_pipeline: str = Field(..., description="the configured feature identity")
    examples: int = Field(..., description="live stored examples")
    reembedded: int = Field(..., description="of them, stored under the target pipeline")
    detail: str


class Ready(BaseModel):
    status: Literal["ready", "not ready"]
    database: bool
    backbone: str
    active_version: int | None
    detail: str | None = None
    learning: Learning | None = None
    upgrade: Upgrade | None = Field(
        None, description="null unless the active version reads another feature pipeline"
    )
    recent_recognitions: int = Field(
        0, description="recognitions in this process's window (the last 500 at most)"
    )
    recent_unknown_rate: float | None = Field(
        None, description="share of them answered known: false (the robot's ask rate)"
    )
