"""den3d_client.results: answers parse into frozen dataclasses, leniently where servers evolve."""

from __future__ import annotations

import dataclasses
from datetime import UTC, datetime
from typing import Any

import httpx
import pytest

from den3d_client import (
    DATACLASSES,
    BatchResult,
    Den3dAPIError,
    Den3dClient,
    Den3dClientError,
    Job,
    ModelVersionDetail,
    Problem,
    Ready,
    Recognition,
    TeachAccepted,
)
from den3d_client.results import AnswerError, decode

RECOGNITION: dict[str, Any] = {
    "label": "mug",
    "confidence": 0.91,
    "known": True,
    "novelty": 0.12,
    "novelty_threshold": 0.3,
    "top_k": [{"label": "mug", "score": 0.91}, {"label": "cup", "score": 1}],
    "model_version": 3,
    "recognition_id": "rec-1",
    "timings_ms": {"embed": 12.5},
}
JOB: dict[str, Any] = {
    "id": "j1",
    "kind": "learn",
    "status": "succeeded",
    "base_version": None,
    "result_version": 1,
    "outcome": "learned",
    "attempts": 1,
    "error": None,
    "message": None,
    "report": {"epochs": 3},
    "created_at": "2024-05-01T10:00:00Z",
    "started_at": "2024-05-01T10:00:01+00:00",
    "finished_at": None,
}


def client_answering(status: int, body: Any) -> Den3dClient:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(status, json=body)

    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://den3d")
    return Den3dClient(http=http, sleep=lambda _s: None)


def test_a_recognition_parses_into_frozen_typed_fields() -> None:
    seen = decode(Recognition, RECOGNITION)
    assert seen.label == "mug" and seen.known and seen.model_version == 3
    assert [s.label for s in seen.top_k] == ["mug", "cup"]
    assert isinstance(seen.top_k[1].score, float)  # a JSON integer is a float field's value
    with pytest.raises(dataclasses.FrozenInstanceError):
        seen.label = "cup"  # type: ignore[misc]


def test_fields_a_newer_server_adds_are_ignored_and_optional_ones_may_be_missing() -> None:
    newer = {**RECOGNITION, "explanation": {"saliency": [1, 2]}, "novelty": None}
    del newer["recognition_id"], newer["novelty_threshold"]
    newer["top_k"] = [{"label": "mug", "score": 0.9, "calibrated": 0.8}]
    seen = decode(Recognition, newer)
    assert seen.recognition_id is None and seen.novelty is None and seen.top_k[0].score == 0.9
    # Enumerations are strings: a job status the client does not know yet still parses.
    assert decode(Job, {**JOB, "status": "cancelled"}).status == "cancelled"


def test_dates_nested_results_and_json_reports() -> None:
    accepted = decode(
        TeachAccepted, {"job_id": "j1", "category": "mug", "examples_stored": 2, "job": JOB}
    )
    assert accepted.job is not None and accepted.job.created_at == datetime(
        2024, 5, 1, 10, tzinfo=UTC
    )
    assert accepted.job.report == {"epochs": 3} and accepted.job.finished_at is None
    item = decode(
        BatchResult,
        {"error": {"title": "Unprocessable", "status": 422, "detail": "too few points"}},
    )
    assert item.result is None and item.error == Problem(
        title="Unprocessable", status=422, detail="too few points"
    )
    ready = decode(
        Ready,
        {
            "status": "ready",
            "database": True,
            "backbone": "onnx",
            "active_version": 2,
            "learning": {"status": "ok", "jobs_queued": 0},
        },
    )
    assert ready.learning is not None and ready.learning.jobs_queued == 0
    assert ready.recent_recognitions == 0  # the schema's default


def test_a_missing_required_field_or_a_wrong_type_names_the_field() -> None:
    broken = dict(RECOGNITION)
    del broken["label"]
    with pytest.raises(AnswerError, match=r"Recognition: the required field 'label' is missing"):
        decode(Recognition, broken)
    with pytest.raises(AnswerError, match=r"Recognition\.top_k\[0\]\.score: expected float"):
        decode(Recognition, {**RECOGNITION, "top_k": [{"label": "mug", "score": "high"}]})
    with pytest.raises(AnswerError, match=r"Recognition\.known: expected bool, got number"):
        decode(Recognition, {**RECOGNITION, "known": 1})
    with pytest.raises(AnswerError, match=r"Job\.created_at: not an ISO 8601 date-time"):
        decode(Job, {**JOB, "created_at": "yesterday"})
    with pytest.raises(AnswerError, match="expected an object, got array"):
        decode(Recognition, [RECOGNITION])


def test_the_client_turns_an_unreadable_answer_into_a_client_error() -> None:
    broken = {k: v for k, v in RECOGNITION.items() if k != "model_version"}
    client = client_answering(200, broken)
    with pytest.raises(
        Den3dClientError,
        match=r"unexpected answer from /v1/recognize/cloud "
        r"\(200\): Recognition: the required field 'model_version' is missing",
    ):
        client.recognize(cloud=b"\x00" * 12)
    with pytest.raises(Den3dClientError, match="expected an object with an array 'jobs'"):
        client_answering(200, {"jobs": {}}).jobs()


def test_error_answers_raise_the_problem_as_a_dataclass() -> None:
    problem = {
        "type": "about:blank",
        "title": "Conflict",
        "status": 409,
        "detail": "no model",
        "instance": "/v1/recognize/cloud",
        "hint": "teach two categories",
    }
    with pytest.raises(Den3dAPIError) as caught:
        client_answering(409, problem).recognize(cloud=b"\x00" * 12)
    assert caught.value.status == 409 and caught.value.problem.instance == "/v1/recognize/cloud"
    assert isinstance(caught.value.problem, Problem)


def test_model_details_keep_their_reports_as_json() -> None:
    detail = {
        "version": 2,
        "parent_version": 1,
        "categories": ["a", "b"],
        "hidden_sizes": [64],
        "params": 1000,
        "validation_accuracy": None,
        "backbone_identity": "b",
        "head_sha256": "h",
        "job_id": None,
        "created_at": "2024-05-01T10:00:00",
        "active": True,
        "report": None,
        "evaluation": {"held_out_rows": 4},
        "changes": [],
        "future_field": 1,
    }
    model = decode(ModelVersionDetail, detail)
    assert model.categories == ("a", "b") and model.evaluation == {"held_out_rows": 4}
    assert model.novelty is None and model.decision is None


def test_every_result_kind_has_a_parser() -> None:
    assert all(callable(getattr(DATACLASSES, f.name)) for f in dataclasses.fields(DATACLASSES))
