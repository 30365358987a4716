"""What the den3d API answers, as frozen stdlib dataclasses, and how JSON becomes them.

The fields mirror the server's response schemas (``openapi.yaml``). Parsing is lenient where
servers evolve and strict where a robot would act on garbage:

* fields a newer server adds are ignored;
* a missing required field, or a value of the wrong JSON type, raises
  :class:`~den3d_client.errors.Den3dClientError` naming the field;
* enumerations (a job's ``status``, a version's ``decision``) are plain ``str``, so a value a
  newer server adds still parses;
* the larger reports of the model routes (``report``, ``novelty``, ``evaluation``, ``shadow``)
  stay plain JSON ``dict``\\ s: read them like the API's JSON (``openapi.yaml``).
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Generic, TypeVar

JSONObject = dict[str, Any]
"""A JSON object as ``json.loads`` gives it."""


class AnswerError(ValueError):
    """An answer that does not have the shape of its result (the client wraps it)."""


# ---------------------------------------------------------------------------- results
@dataclass(frozen=True, kw_only=True)
class Problem:
    """An RFC 9457 problem detail: why a call (or one batch item) failed."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: tuple[JSONObject, ...] | None = None
    """The request-validation errors of a 422, as the server lists them."""


@dataclass(frozen=True, kw_only=True)
class ScoredLabel:
    label: str
    score: float


@dataclass(frozen=True, kw_only=True)
class Recognition:
    """What den3d thinks one object is."""

    label: str
    confidence: float
    known: bool
    """False when the object looks like no taught category: ask to be taught."""
    novelty: float | None = None
    novelty_threshold: float | None = None
    top_k: tuple[ScoredLabel, ...]
    model_version: int
    recognition_id: str | None = None
    """Pass to ``correct``; None when the server could not keep the recognition."""
    timings_ms: dict[str, float]


@dataclass(frozen=True, kw_only=True)
class BatchResult:
    """One object of a ``recognize_batch``: exactly one of ``result`` and ``error``."""

    result: Recognition | None = None
    error: Problem | None = None


@dataclass(frozen=True, kw_only=True)
class Job:
    """A learning job. ``status``: queued, running, succeeded or failed."""

    id: str
    kind: str
    status: str
    base_version: int | None
    result_version: int | None
    outcome: str | None = None
    """learned, waiting_for_second_category or nothing_to_learn (when it succeeded)."""
    attempts: int
    error: str | None
    message: str | None
    report: JSONObject | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


@dataclass(frozen=True, kw_only=True)
class TeachAccepted:
    """A teach or correct was stored; ``job`` is the finished job with ``wait=True``."""

    job_id: str
    category: str
    examples_stored: int
    job: Job | None = None
    teach_id: str | None = None  # forget_teach(teach_id) undoes this request's examples


@dataclass(frozen=True, kw_only=True)
class LearnAccepted:
    """A category the active version lacks was queued to be learned into the next version.

    Both clients (this package's and ``service.cli.client``) answer with this dataclass."""

    category: str
    examples_queued: int
    job_id: str
    job: Job | None = None


@dataclass(frozen=True, kw_only=True)
class RecentRecognition:
    id: str
    label: str
    confidence: float
    known: bool | None = None
    model_version: int | None
    created_at: datetime
    views_url: str | None = None


@dataclass(frozen=True, kw_only=True)
class Change:
    """A change of what den3d knows. ``kind``: forget_category, rename, merge, forget_examples."""

    id: int
    kind: str
    category: str
    target: str | None = None
    example_ids: tuple[str, ...] = ()
    purge: bool = False
    examples_affected: int
    requested_by: str
    created_at: datetime
    job_id: str | None
    applied_version: int | None = None


@dataclass(frozen=True, kw_only=True)
class ChangeAccepted:
    change: Change
    job: Job | None = None
    replayed: bool = False
    """The change had already been made: nothing new."""


@dataclass(frozen=True, kw_only=True)
class StoredExample:
    id: str
    source: str
    held_out: bool
    created_at: datetime
    learned_version: int | None
    recognition_id: str | None = None
    views_url: str | None = None
    teach_id: str | None = None


@dataclass(frozen=True, kw_only=True)
class ExampleList:
    category: str
    total: int
    examples: tuple[StoredExample, ...]


@dataclass(frozen=True, kw_only=True)
class ModelVersion:
    """A learned head. ``decision``: promoted, held, candidate or discarded."""

    version: int
    parent_version: int | None
    categories: tuple[str, ...]
    hidden_sizes: tuple[int, ...]
    params: int
    validation_accuracy: float | None
    backbone_identity: str
    head_sha256: str
    job_id: str | None
    created_at: datetime
    decision: str | None = None
    decision_reason: str | None = None
    pinned: bool = False
    pruned_at: datetime | None = None  # the retention policy removed its weights (then)


@dataclass(frozen=True, kw_only=True)
class ModelVersionDetail(ModelVersion):
    """A version with its reports, kept as the API's JSON objects (see the module docstring)."""

    active: bool
    report: JSONObject | None
    novelty: JSONObject | None = None
    evaluation: JSONObject | None = None
    changes: tuple[Change, ...] = ()
    learned_by: str | None = None
    shadow: JSONObject | None = None


@dataclass(frozen=True, kw_only=True)
class ModelList:
    active_version: int | None
    versions: tuple[ModelVersion, ...]


@dataclass(frozen=True, kw_only=True)
class Category:
    name: str
    example_count: int
    first_taught_at: datetime | None
    created_at: datetime
    output_index: int | None = None
    state: str | None = None  # learned | pending | not_learned
    note: str | None = None  # what to do about a not_learned category


@dataclass(frozen=True, kw_only=True)
class Health:
    status: str


@dataclass(frozen=True, kw_only=True)
class Learning:
    """The learning side of readiness. ``status``: ok, degraded or unknown."""

    status: str
    workers_alive: int | None = None
    workers_busy: int | None = None
    jobs_queued: int | None = None
    oldest_queued_job_age_s: float | None = None
    supervisor: str | None = None
    worker_restarts: int | None = None
    detail: str | None = None
    read_age_s: float | None = None


@dataclass(frozen=True, kw_only=True)
class Ready:
    """Readiness (``status``: ready or not ready) and the version this process serves."""

    status: str
    database: bool
    backbone: str
    active_version: int | None
    detail: str | None = None
    learning: Learning | None = None
    recent_recognitions: int = 0
    recent_unknown_rate: float | None = None


# ---------------------------------------------------------------------------- parsing
T = TypeVar("T")


def decode(cls: type[T], data: Any) -> T:
    """``data`` (decoded JSON) as the dataclass ``cls``; :class:`AnswerError` when it is not."""
    return typing.cast(T, _value(cls, data, cls.__name__))


@functools.cache
def _fields(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    """(name, type, required) of each field, the string annotations resolved once."""
    hints = typing.get_type_hints(cls)
    return tuple(
        (
            f.name,
            hints[f.name],
            f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING,
        )
        for f in dataclasses.fields(cls)
    )


def _value(tp: Any, value: Any, where: str) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin is types.UnionType or origin is typing.Union:
        if value is None and type(None) in args:
            return None
        (inner,) = (a for a in args if a is not type(None))  # only `X | None` is used
        return _value(inner, value, where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise AnswerError(f"{where}: expected an object, got {_json_type(value)}")
        kwargs: dict[str, Any] = {}
        for name, field_type, required in _fields(tp):  # type: ignore[arg-type]
            if name in value:
                kwargs[name] = _value(field_type, value[name], f"{where}.{name}")
            elif required:
                raise AnswerError(f"{where}: the required field {name!r} is missing")
        return typing.cast(Any, tp)(**kwargs)
    if origin is tuple:
        if not isinstance(value, list):
            raise AnswerError(f"{where}: expected an array, got {_json_type(value)}")
        return tuple(_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise AnswerError(f"{where}: expected an object, got {_json_type(value)}")
        return {str(k): _value(args[1], v, f"{where}.{k}") for k, v in value.items()}
    return _scalar(tp, value, where)


def _scalar(tp: Any, value: Any, where: str) -> Any:
    if tp is datetime and isinstance(value, str):
        try:
            return datetime.fromisoformat(value)
        except ValueError as exc:
            raise AnswerError(f"{where}: not an ISO 8601 date-time: {value!r}") from exc
    if tp is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if tp is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if tp in (str, bool) and isinstance(value, tp):
        return value
    name = getattr(tp, "__name__", str(tp))
    raise AnswerError(f"{where}: expected {name}, got {_json_type(value)} {value!r:.80}")


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    names: dict[type, str] = {str: "string", list: "array", dict: "object"}
    return names.get(type(value), type(value).__name__)


# ---------------------------------------------------------------------------- pluggable parsing
RecognitionT = TypeVar("RecognitionT")
BatchResultT = TypeVar("BatchResultT")
TeachAcceptedT = TypeVar("TeachAcceptedT")
RecentRecognitionT = TypeVar("RecentRecognitionT")
ChangeAcceptedT = TypeVar("ChangeAcceptedT")
ChangeT = TypeVar("ChangeT")
ExampleListT = TypeVar("ExampleListT")
ModelListT = TypeVar("ModelListT")
ModelDetailT = TypeVar("ModelDetailT")
JobT = TypeVar("JobT", bound="HasStatus")
CategoryT = TypeVar("CategoryT")
HealthT = TypeVar("HealthT")
ReadyT = TypeVar("ReadyT")


class HasStatus(typing.Protocol):
    """What ``wait_for_job`` needs of a job."""

    @property
    def status(self) -> str: ...


@dataclass(frozen=True)
class Results(
    Generic[
        RecognitionT,
        BatchResultT,
        TeachAcceptedT,
        RecentRecognitionT,
        ChangeAcceptedT,
        ChangeT,
        ExampleListT,
        ModelListT,
        ModelDetailT,
        JobT,
        CategoryT,
        HealthT,
        ReadyT,
    ]
):
    """How a client turns each kind of answer (decoded JSON) into its result.

    The clients' transport is written once (:mod:`den3d_client.client`); a client class picks
    its result types with one of these. :data:`DATACLASSES` is this package's; the den3d server
    package plugs in its pydantic models. A parser raises ``ValueError`` (or ``TypeError``,
    ``KeyError``) for an answer it cannot read; the client turns that into
    :class:`~den3d_client.errors.Den3dClientError`. List answers (``{"jobs": [...]}``) are
    unwrapped by the client and parsed item by item.
    """

    recognition: Callable[[Any], RecognitionT]
    batch_result: Callable[[Any], BatchResultT]
    teach_accepted: Callable[[Any], TeachAcceptedT]
    recent_recognition: Callable[[Any], RecentRecognitionT]
    change_accepted: Callable[[Any], ChangeAcceptedT]
    change: Callable[[Any], ChangeT]
    example_list: Callable[[Any], ExampleListT]
    model_list: Callable[[Any], ModelListT]
    model_detail: Callable[[Any], ModelDetailT]
    job: Callable[[Any], JobT]
    category: Callable[[Any], CategoryT]
    health: Callable[[Any], HealthT]
    ready: Callable[[Any], ReadyT]


def _decoder(cls: type[T]) -> Callable[[Any], T]:
    return functools.partial(decode, cls)


DATACLASSES = Results(
    recognition=_decoder(Recognition),
    batch_result=_decoder(BatchResult),
    teach_accepted=_decoder(TeachAccepted),
    recent_recognition=_decoder(RecentRecognition),
    change_accepted=_decoder(ChangeAccepted),
    change=_decoder(Change),
    example_list=_decoder(ExampleList),
    model_list=_decoder(ModelList),
    model_detail=_decoder(ModelVersionDetail),
    job=_decoder(Job),
    category=_decoder(Category),
    health=_decoder(Health),
    ready=_decoder(Ready),
)
"""The results of :class:`~den3d_client.Den3dClient`: this module's dataclasses."""
