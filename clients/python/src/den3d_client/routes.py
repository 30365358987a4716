"""Each API call as an :class:`ApiRequest`, independent of sync/async transport.

Both clients build their requests here, so every rule (idempotency keys, percent-encoded path
segments, argument checks before anything is sent) is written once.
"""

from __future__ import annotations

import urllib.parse
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from den3d_client.encoding import (
    BatchItem,
    CloudSource,
    ViewSource,
    batch_item,
    cloud_body,
    json_examples,
    multipart_views,
)


@dataclass
class ApiRequest:
    """One API call: what to send, and how the transport should treat it."""

    method: str
    path: str
    params: dict[str, Any] | None = None
    json: Any = None
    content: bytes | None = None
    files: dict[str, tuple[str, bytes, str]] | None = None
    data: dict[str, str] | None = None
    headers: dict[str, str] = field(default_factory=dict)
    waits: bool = False  # the server may block (?wait=true): use the long read timeout
    accept: tuple[int, ...] = ()  # non-2xx statuses that still carry the answer (readyz 503)

    def kwargs(self, base_headers: dict[str, str]) -> dict[str, Any]:
        out: dict[str, Any] = {"params": self.params, "headers": {**base_headers, **self.headers}}
        if self.json is not None:
            out["json"] = self.json
        if self.content is not None:
            out["content"] = self.content
        if self.files is not None:
            out["files"] = self.files
        if self.data is not None:
            out["data"] = self.data
        return out


def idempotency(key: str | None) -> dict[str, str]:
    """The ``Idempotency-Key`` header: the caller's key, else a fresh one for this call."""
    return {"Idempotency-Key": key or f"den3d-client-{uuid.uuid4()}"}


def recognize(
    views: Sequence[ViewSource] | None, cloud: CloudSource | None, top_k: int
) -> ApiRequest:
    if (views is None) == (cloud is None):
        raise ValueError("recognize needs exactly one of views=... or cloud=...")
    if cloud is not None:
        body, media = cloud_body(cloud)
        return ApiRequest(
            "POST",
            "/v1/recognize/cloud",
            params={"top_k": top_k},
            content=body,
            headers={"Content-Type": media},
        )
    assert views is not None
    return ApiRequest(
        "POST", "/v1/recognize", params={"top_k": top_k}, files=multipart_views(views)
    )


def recognize_batch(items: Sequence[BatchItem], top_k: int) -> ApiRequest:
    if not items:
        raise ValueError("recognize_batch needs at least one item")
    body = {"items": [batch_item(item) for item in items], "top_k": top_k}
    return ApiRequest("POST", "/v1/recognize/batch", json=body)


def teach(
    label: str,
    views: Sequence[ViewSource] | None,
    examples: Sequence[Sequence[ViewSource]] | None,
    cloud: CloudSource | None,
    wait: bool,
    key: str | None,
) -> ApiRequest:
    given = [x is not None for x in (views, examples, cloud)]
    if sum(given) != 1:
        raise ValueError("teach needs exactly one of views=..., examples=[...] or cloud=...")
    params: dict[str, Any] = {"wait": "true"} if wait else {}
    headers = idempotency(key)
    if cloud is not None:
        body, media = cloud_body(cloud)
        return ApiRequest(
            "POST",
            "/v1/teach/cloud",
            params={**params, "label": label},
            content=body,
            headers={**headers, "Content-Type": media},
            waits=wait,
        )
    if views is not None:
        return ApiRequest(
            "POST",
            "/v1/teach",
            params=params,
            files=multipart_views(views),
            data={"label": label},
            headers=headers,
            waits=wait,
        )
    assert examples is not None
    body_json = {"label": label, "examples": json_examples(examples)}
    return ApiRequest(
        "POST", "/v1/teach", params=params, json=body_json, headers=headers, waits=wait
    )


def correct(recognition_id: str, label: str, wait: bool, key: str | None) -> ApiRequest:
    return ApiRequest(
        "POST",
        "/v1/correct",
        params={"wait": "true"} if wait else {},
        json={"recognition_id": recognition_id, "label": label},
        headers=idempotency(key),
        waits=wait,
    )


def segment(value: str, what: str) -> str:
    """One path segment, percent-encoded (``/`` too): a name can never reach another route."""
    if not isinstance(value, str):
        raise TypeError(f"{what} must be a string, got {type(value).__name__}")
    if not value:
        raise ValueError(f"{what} must not be empty")
    quoted = urllib.parse.quote(value, safe="")
    # "." and ".." would be resolved away as dot-segments (/v1/categories/../merge).
    return quoted.replace(".", "%2E") if quoted in (".", "..") else quoted


def version(number: int) -> int:
    if isinstance(number, bool) or not isinstance(number, int) or number < 1:
        raise ValueError(f"a model version is a positive integer, got {number!r}")
    return number


def limit(limit: int, offset: int = 0) -> dict[str, Any]:
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise ValueError(f"limit must be a positive integer, got {limit!r}")
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise ValueError(f"offset must be a non-negative integer, got {offset!r}")
    return {"limit": limit, "offset": offset} if offset else {"limit": limit}


def get(path: str, params: dict[str, Any] | None = None) -> ApiRequest:
    return ApiRequest("GET", path, params=params)


def recognition_views(recognition_id: str) -> ApiRequest:
    return get(f"/v1/recognitions/{segment(recognition_id, 'recognition id')}/views.png")


def recognitions(count: int) -> ApiRequest:
    return get("/v1/recognitions", limit(count))


def change(
    method: str,
    path: str,
    *,
    purge: bool = False,
    wait: bool = False,
    json: Any = None,
    key: str | None = None,
) -> ApiRequest:
    """A change of what den3d knows (admin): ``?purge``, ``?wait``, retry-safe."""
    params: dict[str, Any] = {}
    if purge:
        params["purge"] = "true"
    if wait:
        params["wait"] = "true"
    return ApiRequest(method, path, params=params, json=json, headers=idempotency(key), waits=wait)


def forget_category(name: str, purge: bool, wait: bool, key: str | None) -> ApiRequest:
    path = f"/v1/categories/{segment(name, 'category name')}"
    return change("DELETE", path, purge=purge, wait=wait, key=key)


def rename_category(name: str, new_name: str, wait: bool, key: str | None) -> ApiRequest:
    path = f"/v1/categories/{segment(name, 'category name')}"
    segment(new_name, "new name")  # the same checks; it travels in the body
    return change("PATCH", path, wait=wait, json={"name": new_name}, key=key)


def merge_category(name: str, into: str, wait: bool, key: str | None) -> ApiRequest:
    path = f"/v1/categories/{segment(name, 'category name')}/merge"
    segment(into, "category to merge into")
    if into == name:
        raise ValueError(f"cannot merge {name!r} into itself")
    return change("POST", path, wait=wait, json={"into": into}, key=key)


def learn_category(name: str, wait: bool) -> ApiRequest:
    path = f"/v1/categories/{segment(name, 'category name')}/learn"
    return ApiRequest("POST", path, params={"wait": "true"} if wait else {}, waits=wait)


def category_examples(name: str, count: int, offset: int) -> ApiRequest:
    return get(f"/v1/categories/{segment(name, 'category name')}/examples", limit(count, offset))


def example_views(example_id: str) -> ApiRequest:
    return get(f"/v1/examples/{segment(example_id, 'example id')}/views.png")


def forget_example(example_id: str, purge: bool, wait: bool, key: str | None) -> ApiRequest:
    path = f"/v1/examples/{segment(example_id, 'example id')}"
    return change("DELETE", path, purge=purge, wait=wait, key=key)


def forget_teach(teach_id: str, purge: bool, wait: bool, key: str | None) -> ApiRequest:
    path = f"/v1/teaches/{segment(teach_id, 'teach id')}"
    return change("DELETE", path, purge=purge, wait=wait, key=key)


def forget_correction(recognition_id: str, purge: bool, wait: bool, key: str | None) -> ApiRequest:
    path = f"/v1/recognitions/{segment(recognition_id, 'recognition id')}/correction"
    return change("DELETE", path, purge=purge, wait=wait, key=key)


def changes(count: int) -> ApiRequest:
    return get("/v1/changes", limit(count))


def models(count: int, offset: int) -> ApiRequest:
    return get("/v1/models", {"limit": count, "offset": offset})


def model(number: int) -> ApiRequest:
    return get(f"/v1/models/{int(number)}")


def activate(number: int) -> ApiRequest:
    return ApiRequest("POST", f"/v1/models/{int(number)}/activate")


def discard(number: int) -> ApiRequest:
    return ApiRequest("POST", f"/v1/models/{version(number)}/discard")


def pin(number: int) -> ApiRequest:
    return ApiRequest("POST", f"/v1/models/{version(number)}/pin")


def unpin(number: int) -> ApiRequest:
    return ApiRequest("DELETE", f"/v1/models/{version(number)}/pin")


def job(job_id: str) -> ApiRequest:
    return get(f"/v1/jobs/{segment(job_id, 'job id')}")


def jobs(count: int, status: str | None) -> ApiRequest:
    return get("/v1/jobs", {"limit": count, **({"status": status} if status else {})})


def categories() -> ApiRequest:
    return get("/v1/categories")


def health() -> ApiRequest:
    return get("/healthz")


def ready() -> ApiRequest:
    """Readiness, also when not ready (503 is an answer here, not an error)."""
    return ApiRequest("GET", "/readyz", accept=(503,))
