"""The client's methods for issue 12's routes against a fake transport (no server).

What each call puts on the wire (method, percent-encoded path, query, body, Idempotency-Key,
timeout), how answers parse into the schemas, the retry rules on DELETE / PATCH, and that the
sync and async clients send the very same requests.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

import httpx
import pytest

from service.api.schemas import (
    Change,
    ChangeAccepted,
    ExampleList,
    ModelVersionDetail,
    RecentRecognition,
)
from service.cli.client import AsyncDen3dClient, Den3dAPIError, Den3dClient, Den3dConnectionError

KEY = "admin-key-0000-0001"
NOW = "2026-03-01T12:00:00Z"
JOB = {
    "id": "job-1",
    "kind": "learn",
    "status": "succeeded",
    "base_version": 2,
    "result_version": 3,
    "outcome": "learned",
    "attempts": 1,
    "error": None,
    "message": None,
    "report": None,
    "created_at": NOW,
    "started_at": NOW,
    "finished_at": NOW,
}
CHANGE = {
    "id": 7,
    "kind": "forget_category",
    "category": "mug",
    "target": None,
    "example_ids": [],
    "purge": False,
    "examples_affected": 4,
    "requested_by": "api:admin",
    "created_at": NOW,
    "job_id": "job-1",
    "applied_version": None,
}
ACCEPTED = {"change": CHANGE, "job": None, "replayed": False}
EXAMPLES = {
    "category": "coffee mug",
    "total": 2,
    "examples": [
        {
            "id": "ex-1",
            "source": "teach",
            "held_out": False,
            "created_at": NOW,
            "learned_version": 2,
            "recognition_id": None,
            "views_url": "/v1/examples/ex-1/views.png",
        },
        {
            "id": "ex-2",
            "source": "correct",
            "held_out": True,
            "created_at": NOW,
            "learned_version": None,
            "recognition_id": "rec-9",
            "views_url": None,
        },
    ],
}
RECOGNITIONS = {
    "recognitions": [
        {
            "id": "rec-9",
            "label": "mug",
            "confidence": 0.91,
            "known": True,
            "model_version": 2,
            "created_at": NOW,
            "views_url": "/v1/recognitions/rec-9/views.png",
        },
        {
            "id": "rec-8",
            "label": "duck",
            "confidence": 0.4,
            "known": None,
            "model_version": None,
            "created_at": NOW,
            "views_url": None,
        },
    ]
}
DETAIL = {
    "version": 3,
    "parent_version": 2,
    "categories": ["duck", "mug"],
    "hidden_sizes": [256],
    "params": 1000,
    "validation_accuracy": 1.0,
    "backbone_identity": "efficientnet-lite0:x",
    "head_sha256": "ab" * 32,
    "job_id": "job-1",
    "created_at": NOW,
    "decision": "discarded",
    "decision_reason": "discarded by api:admin",
    "active": False,
    "report": None,
    "evaluation": {
        "held_out_rows": 4,
        "candidate": {
            "version": None,
            "accuracy": 0.75,
            "old_accuracy": 0.5,
            "per_category": {"duck": {"n": 2, "accuracy": 0.5}, "mug": {"n": 2, "accuracy": 1}},
        },
        "active": {
            "version": 2,
            "accuracy": 1.0,
            "old_accuracy": 1.0,
            "per_category": {"duck": {"n": 2, "accuracy": 1.0}},
        },
        "old_drop_points": 50.0,
        "categories_without_held_out": [],
        "policy": "auto",
        "max_old_drop_points": 5.0,
    },
    "changes": [CHANGE],
    "learned_by": "api:teach",
    "shadow": {"compared": 10, "agreement": 0.9, "active_version": 2},
}
PNG = b"\x89PNG\r\n\x1a\n-montage-"


Handler = Callable[[httpx.Request], httpx.Response]


def answering(body: Any, status: int = 200) -> Handler:
    def handler(request: httpx.Request) -> httpx.Response:
        if isinstance(body, bytes):
            return httpx.Response(status, content=body, headers={"Content-Type": "image/png"})
        return httpx.Response(status, json=body)

    return handler


def sync_client(
    handler: Handler, **kw: Any
) -> tuple[Den3dClient, list[httpx.Request], list[float]]:
    seen: list[httpx.Request] = []

    def record(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return handler(request)

    waits: list[float] = []
    http = httpx.Client(transport=httpx.MockTransport(record), base_url="http://den3d")
    return Den3dClient(api_key=KEY, http=http, sleep=waits.append, **kw), seen, waits


def wire(request: httpx.Request) -> tuple[str, str, dict[str, str], Any]:
    """What matters of a request: method, raw (still encoded) path, query, JSON body."""
    path, _, _query = request.url.raw_path.decode("ascii").partition("?")
    body = json.loads(request.content) if request.content else None
    return request.method, path, dict(request.url.params), body


#: (method, args, kwargs, answer, expected wire, result type)
CALLS: list[tuple[str, tuple[Any, ...], dict[str, Any], Any, tuple[Any, ...], type | None]] = [
    (
        "forget_category",
        ("mug",),
        {},
        ACCEPTED,
        ("DELETE", "/v1/categories/mug", {}, None),
        ChangeAccepted,
    ),
    (
        "forget_category",
        ("coffee mug/large ü",),
        {"purge": True, "wait": True},
        {**ACCEPTED, "job": JOB},
        (
            "DELETE",
            "/v1/categories/coffee%20mug%2Flarge%20%C3%BC",
            {"purge": "true", "wait": "true"},
            None,
        ),
        ChangeAccepted,
    ),
    (
        "rename_category",
        ("mug?", "cup #2"),
        {},
        ACCEPTED,
        ("PATCH", "/v1/categories/mug%3F", {}, {"name": "cup #2"}),
        ChangeAccepted,
    ),
    (
        "rename_category",
        ("mug", "cup"),
        {"wait": True},
        ACCEPTED,
        ("PATCH", "/v1/categories/mug", {"wait": "true"}, {"name": "cup"}),
        ChangeAccepted,
    ),
    (
        "merge_category",
        ("..", "cup"),
        {"wait": True},
        ACCEPTED,
        ("POST", "/v1/categories/%2E%2E/merge", {"wait": "true"}, {"into": "cup"}),
        ChangeAccepted,
    ),
    (
        "category_examples",
        ("coffee mug",),
        {},
        EXAMPLES,
        ("GET", "/v1/categories/coffee%20mug/examples", {"limit": "50"}, None),
        ExampleList,
    ),
    (
        "category_examples",
        ("100%",),
        {"limit": 5, "offset": 10},
        EXAMPLES,
        ("GET", "/v1/categories/100%25/examples", {"limit": "5", "offset": "10"}, None),
        ExampleList,
    ),
    (
        "example_views",
        ("ex-1",),
        {},
        PNG,
        ("GET", "/v1/examples/ex-1/views.png", {}, None),
        None,
    ),
    (
        "forget_example",
        ("ex/1",),
        {"purge": True},
        ACCEPTED,
        ("DELETE", "/v1/examples/ex%2F1", {"purge": "true"}, None),
        ChangeAccepted,
    ),
    (
        "forget_correction",
        ("rec-9",),
        {"wait": True},
        ACCEPTED,
        ("DELETE", "/v1/recognitions/rec-9/correction", {"wait": "true"}, None),
        ChangeAccepted,
    ),
    (
        "changes",
        (),
        {"limit": 3},
        {"changes": [CHANGE, {**CHANGE, "id": 6, "kind": "rename", "target": "cup"}]},
        ("GET", "/v1/changes", {"limit": "3"}, None),
        list,
    ),
    (
        "recognitions",
        (),
        {},
        RECOGNITIONS,
        ("GET", "/v1/recognitions", {"limit": "50"}, None),
        list,
    ),
    (
        "discard",
        (3,),
        {},
        DETAIL,
        ("POST", "/v1/models/3/discard", {}, None),
        ModelVersionDetail,
    ),
    ("pin", (3,), {}, DETAIL, ("POST", "/v1/models/3/pin", {}, None), ModelVersionDetail),
    ("unpin", (3,), {}, DETAIL, ("DELETE", "/v1/models/3/pin", {}, None), ModelVersionDetail),
]
IDS = [f"{c[0]}-{i}" for i, c in enumerate(CALLS)]


@pytest.mark.parametrize(("method", "args", "kwargs", "answer", "expected", "kind"), CALLS, ids=IDS)
def test_each_method_sends_what_the_route_expects(
    method: str,
    args: tuple[Any, ...],
    kwargs: dict[str, Any],
    answer: Any,
    expected: tuple[Any, ...],
    kind: type | None,
) -> None:
    client, seen, _ = sync_client(answering(answer), timeout_s=3, wait_timeout_s=99)
    result = getattr(client, method)(*args, **kwargs)
    assert len(seen) == 1
    request = seen[0]
    assert wire(request) == expected
    assert request.headers["Authorization"] == f"Bearer {KEY}"
    changes = expected[0] in ("DELETE", "PATCH") or method == "merge_category"
    changes = changes and method not in ("pin", "unpin")  # setting a flag: repeatable as is
    # Changes carry an Idempotency-Key; reads do not need one.
    assert ("Idempotency-Key" in request.headers) == changes
    # ?wait=true may block on the server: the long read timeout, as teach does (otherwise a
    # passed-in httpx client keeps its own).
    waits = kwargs.get("wait", False)
    assert (request.extensions["timeout"]["read"] == 99) == waits
    if kind is None:
        assert result == PNG
    else:
        assert isinstance(result, kind)


def test_answers_parse_into_the_schemas() -> None:
    client, _, _ = sync_client(answering({**ACCEPTED, "job": JOB, "replayed": True}))
    accepted = client.forget_category("mug", wait=True)
    assert accepted.replayed and accepted.job is not None and accepted.job.result_version == 3
    assert accepted.change.kind == "forget_category" and accepted.change.examples_affected == 4

    client, _, _ = sync_client(answering(EXAMPLES))
    listed = client.category_examples("coffee mug")
    assert listed.total == 2 and [e.held_out for e in listed.examples] == [False, True]
    assert listed.examples[0].views_url == "/v1/examples/ex-1/views.png"
    assert listed.examples[1].recognition_id == "rec-9"

    client, _, _ = sync_client(answering(RECOGNITIONS))
    recent = client.recognitions()
    assert all(isinstance(r, RecentRecognition) for r in recent)
    assert [(r.id, r.known) for r in recent] == [("rec-9", True), ("rec-8", None)]

    client, _, _ = sync_client(answering({"changes": [CHANGE]}))
    assert client.changes() == [Change.model_validate(CHANGE)]

    client, _, _ = sync_client(answering(DETAIL))
    detail = client.discard(3)
    assert detail.decision == "discarded" and detail.evaluation is not None
    assert detail.evaluation.old_drop_points == 50.0
    assert detail.evaluation.candidate.per_category["duck"].accuracy == 0.5
    assert detail.shadow is not None and detail.shadow.agreement == 0.9
    assert detail.changes[0].id == 7 and detail.learned_by == "api:teach"


def test_delete_and_patch_are_retried_with_one_idempotency_key() -> None:
    answers: list[httpx.Response | Exception] = [
        httpx.Response(
            503,
            json={"title": "Unavailable", "status": 503, "detail": "busy"},
            headers={"Retry-After": "1"},
        ),
        httpx.ConnectError("connection reset"),
        httpx.Response(202, json=ACCEPTED),
    ]

    def handler(request: httpx.Request) -> httpx.Response:
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    client, seen, waits = sync_client(handler)
    assert client.forget_category("mug", purge=True).change.id == 7
    assert len(seen) == 3 and waits[0] == 1.0 and len(waits) == 2
    assert len({r.headers["Idempotency-Key"] for r in seen}) == 1
    assert all(r.method == "DELETE" and r.url.params["purge"] == "true" for r in seen)

    answers[:] = [httpx.ConnectError("down"), httpx.Response(202, json=ACCEPTED)]
    client, seen, _ = sync_client(handler)
    client.rename_category("mug", "cup", idempotency_key="ops-rename-1")
    assert [r.headers["Idempotency-Key"] for r in seen] == ["ops-rename-1"] * 2
    assert all(json.loads(r.content) == {"name": "cup"} for r in seen)


def test_a_replayed_change_answers_200_and_says_so() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(
            200, json={**ACCEPTED, "replayed": True}, headers={"Idempotent-Replayed": "true"}
        )

    client, _, _ = sync_client(handler)
    assert client.forget_category("mug").replayed is True


@pytest.mark.parametrize(
    ("status", "detail"),
    [
        (404, "no category named 'mug'"),
        (409, "a category named 'cup' exists: merge 'mug' into it instead"),
        (403, "this operation needs the 'admin' role"),
    ],
)
def test_errors_raise_the_problem_with_its_detail(status: int, detail: str) -> None:
    problem = {"title": "Error", "status": status, "detail": detail}
    client, seen, waits = sync_client(answering(problem, status))
    with pytest.raises(Den3dAPIError) as caught:
        client.rename_category("mug", "cup")
    assert caught.value.status == status and caught.value.detail == detail
    assert len(seen) == 1 and waits == []  # a client error is never retried
    assert KEY not in str(caught.value)


def test_an_unreachable_server_names_the_route_but_never_the_key() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused")

    client, seen, _ = sync_client(handler)
    with pytest.raises(Den3dConnectionError) as caught:
        client.forget_example("ex-1")
    assert "DELETE" in str(caught.value) and "/v1/examples/ex-1" in str(caught.value)
    assert KEY not in str(caught.value) and len(seen) == 4


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda c: c.forget_category(""), "category name must not be empty"),
        (lambda c: c.rename_category("mug", ""), "new name must not be empty"),
        (lambda c: c.merge_category("mug", "mug"), "cannot merge 'mug' into itself"),
        (lambda c: c.merge_category("mug", ""), "must not be empty"),
        (lambda c: c.forget_example(""), "example id must not be empty"),
        (lambda c: c.forget_correction(""), "recognition id must not be empty"),
        (lambda c: c.example_views(""), "example id must not be empty"),
        (lambda c: c.category_examples("mug", limit=0), "limit must be a positive integer"),
        (lambda c: c.category_examples("mug", offset=-1), "offset must be a non-negative"),
        (lambda c: c.changes(limit=0), "limit must be a positive integer"),
        (lambda c: c.recognitions(limit=-5), "limit must be a positive integer"),
        (lambda c: c.discard(0), "a model version is a positive integer"),
        (lambda c: c.discard("3"), "a model version is a positive integer"),
        (lambda c: c.discard(True), "a model version is a positive integer"),
    ],
)
def test_bad_arguments_are_refused_before_any_request(
    call: Callable[[Den3dClient], Any], message: str
) -> None:
    client, seen, _ = sync_client(answering(ACCEPTED))
    with pytest.raises(ValueError, match=message):
        call(client)
    assert seen == []


def test_a_name_that_is_not_a_string_is_a_type_error() -> None:
    client, seen, _ = sync_client(answering(ACCEPTED))
    with pytest.raises(TypeError, match="category name must be a string"):
        client.forget_category(3)  # type: ignore[arg-type]
    assert seen == []


def test_an_answer_that_is_not_the_schema_is_a_clear_client_error() -> None:
    from service.cli.client import Den3dClientError

    client, _, _ = sync_client(answering({"changes": "nope"}))
    with pytest.raises(Den3dClientError, match="unexpected answer from /v1/changes"):
        client.changes()


def test_the_async_client_sends_the_same_requests() -> None:
    async def one(method: str, args: Any, kwargs: Any, answer: Any, kind: Any) -> Any:
        seen: list[httpx.Request] = []
        handler = answering(answer)

        def record(request: httpx.Request) -> httpx.Response:
            seen.append(request)
            return handler(request)

        transport = httpx.MockTransport(record)
        async with httpx.AsyncClient(transport=transport, base_url="http://den3d") as http:
            client = AsyncDen3dClient(api_key=KEY, http=http)
            result = await getattr(client, method)(*args, **kwargs)
        assert (result == PNG) if kind is None else isinstance(result, kind)
        assert len(seen) == 1
        return wire(seen[0])

    async def run_all() -> list[tuple[Any, ...]]:
        return [await one(m, a, kw, answer, kind) for m, a, kw, answer, _, kind in CALLS]

    assert asyncio.run(run_all()) == [c[4] for c in CALLS]


def test_async_changes_share_the_retry_rules() -> None:
    answers = [
        httpx.Response(
            429,
            json={"title": "Too many", "status": 429, "detail": "slow down"},
            headers={"Retry-After": "2"},
        ),
        httpx.Response(202, json=ACCEPTED),
    ]
    seen: list[httpx.Request] = []
    waits: list[float] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return answers.pop(0)

    async def fake_sleep(s: float) -> None:
        waits.append(s)

    async def scenario() -> ChangeAccepted:
        transport = httpx.MockTransport(handler)
        async with httpx.AsyncClient(transport=transport, base_url="http://den3d") as http:
            client = AsyncDen3dClient(api_key=KEY, http=http, sleep=fake_sleep)
            return await client.merge_category("mug", "cup")

    assert asyncio.run(scenario()).change.id == 7
    assert waits == [2.0] and len({r.headers["Idempotency-Key"] for r in seen}) == 1
