"""Python client of the den3d HTTP API, for robot bridges, scripts and the ``den3d`` CLI.

Two clients with the same methods, :class:`Den3dClient` (sync) and :class:`AsyncDen3dClient`
(asyncio), both on one keep-alive ``httpx`` connection pool::

    from service.client import Den3dClient

    with Den3dClient("http://127.0.0.1:8000", api_key="...") as den3d:
        seen = den3d.recognize(cloud=points)          # an (N, 3) array, or a .npy path
        if not seen.known:
            den3d.teach("mug", cloud=points, wait=True)

* Results are the pydantic models the server answers with (:mod:`service.schemas`).
* Every error answer raises :class:`Den3dAPIError` carrying the RFC 9457 problem detail; a
  server that cannot be reached raises :class:`Den3dConnectionError`.
* 429 and 503 answers and connection failures are retried with exponential backoff and jitter,
  waiting what ``Retry-After`` asks (up to :attr:`RetryPolicy.max_wait_s`).
* ``teach`` and ``correct`` send an ``Idempotency-Key`` (a fresh one per call unless given),
  the same on each retry of that call, so a retried teach never stores an example twice.
* The changes of what den3d knows (``forget_category``, ``rename_category``,
  ``merge_category``, ``forget_example``, ``forget_correction``; admin) are idempotent on the
  server (a repeated one answers ``replayed``), so they are retried like every other call; they
  send an ``Idempotency-Key`` too. Names and ids in paths are percent-encoded (a category name
  may hold spaces, slashes or any unicode).

``url`` defaults to ``$DEN3D_URL`` (else ``http://127.0.0.1:8000``), ``api_key`` to
``$DEN3D_API_KEY``.
"""

from __future__ import annotations

import asyncio
import base64
import email.utils
import io
import os
import random
import time
import urllib.parse
import uuid
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import httpx
import numpy as np
from pydantic import BaseModel, ValidationError

from service.schemas import (
    BatchItemOut,
    Category,
    CategoryList,
    Change,
    ChangeAccepted,
    ChangeList,
    ExampleList,
    Health,
    Job,
    JobList,
    ModelList,
    ModelVersionDetail,
    Problem,
    Ready,
    RecentRecognition,
    Recognition,
    RecognitionList,
    RecognizeBatchOut,
    TeachAccepted,
)

__all__ = [
    "DEFAULT_URL",
    "AsyncDen3dClient",
    "Den3dAPIError",
    "Den3dClient",
    "Den3dClientError",
    "Den3dConnectionError",
    "RetryPolicy",
    "json_examples",
    "multipart_views",
]

DEFAULT_URL = "http://127.0.0.1:8000"
FINISHED = ("succeeded", "failed")

ViewSource = bytes | str | Path
"""One encoded view: PNG/JPEG bytes or the path of such a file."""
CloudSource = np.ndarray | bytes | str | Path
"""A point cloud: an (N, 3) array, raw little-endian float32 bytes, or a .npy (or raw) file."""

M = TypeVar("M", bound=BaseModel)


class Den3dClientError(Exception):
    """Base class of everything the client raises on purpose."""


class Den3dAPIError(Den3dClientError):
    """The server answered with an error; :attr:`problem` is its RFC 9457 problem detail."""

    def __init__(self, problem: Problem, headers: httpx.Headers | None = None) -> None:
        super().__init__(f"{problem.status} {problem.title}: {problem.detail}")
        self.problem = problem
        self.status = problem.status
        self.detail = problem.detail
        self.headers = headers or httpx.Headers()


class Den3dConnectionError(Den3dClientError):
    """The server could not be reached (or stopped answering) after every retry."""


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently to retry 429 / 503 answers and connection failures."""

    attempts: int = 4
    """Tries in all, the first included (1 = never retry)."""
    backoff_s: float = 0.25
    """Wait before the first retry when the server gives no Retry-After; doubles each time."""
    max_backoff_s: float = 8.0
    """Longest computed backoff."""
    max_wait_s: float = 60.0
    """A Retry-After longer than this is not waited for: the error is raised at once."""
    statuses: frozenset[int] = field(default_factory=lambda: frozenset({429, 503}))
    """Answers worth retrying: rate limited, or temporarily unavailable."""

    def backoff(self, retry: int) -> float:
        """The ``retry``-th (0-based) computed wait: exponential with 50-100 % jitter."""
        base = min(self.max_backoff_s, self.backoff_s * 2**retry)
        return base * random.uniform(0.5, 1.0)


def retry_after_s(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds a ``Retry-After`` header asks for (delta-seconds or an HTTP date), else None."""
    if value is None or not value.strip():
        return None
    text = value.strip()
    if text.isdigit():
        return float(text)
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - (now or datetime.now(UTC))).total_seconds())


# ---------------------------------------------------------------------------- requests
@dataclass
class _Request:
    """One API call, independent of sync/async transport, so both clients share every rule."""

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


def _read_bytes(source: ViewSource | CloudSource) -> bytes:
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source)
    if isinstance(source, str | Path):
        return Path(source).read_bytes()
    raise TypeError(f"expected bytes or a file path, got {type(source).__name__}")


def _image_type(data: bytes) -> str:
    return "image/jpeg" if data[:3] == b"\xff\xd8\xff" else "image/png"


def _views(views: Sequence[ViewSource]) -> list[bytes]:
    if isinstance(views, bytes | str | Path) or len(views) != 3:
        raise ValueError("views must be a sequence of exactly 3 images (view_0, view_1, view_2)")
    return [_read_bytes(v) for v in views]


def multipart_views(views: Sequence[ViewSource]) -> dict[str, tuple[str, bytes, str]]:
    """A view triplet as the multipart files ``view_0..2`` of ``/v1/recognize`` and ``/v1/teach``.

    The one encoder of a triplet: the clients, the benches (tooling/) and the tests use it.
    """
    return {f"view_{i}": (f"view_{i}", v, _image_type(v)) for i, v in enumerate(_views(views))}


def json_examples(examples: Sequence[Sequence[ViewSource]]) -> list[dict[str, list[str]]]:
    """Triplets as the ``examples`` of a JSON ``/v1/teach`` body (base64 views)."""
    return [{"views": [base64.b64encode(v).decode("ascii") for v in _views(e)]} for e in examples]


def _cloud_body(cloud: CloudSource) -> tuple[bytes, str]:
    """The body and Content-Type of a point cloud (.npy keeps the caller's dtype and shape)."""
    if isinstance(cloud, np.ndarray):
        buf = io.BytesIO()
        np.save(buf, cloud, allow_pickle=False)
        return buf.getvalue(), "application/x-npy"
    if isinstance(cloud, str | Path):
        data = Path(cloud).read_bytes()
        is_npy = data[:6] == b"\x93NUMPY"
        return data, "application/x-npy" if is_npy else "application/octet-stream"
    return _read_bytes(cloud), "application/octet-stream"


def _recognize(
    views: Sequence[ViewSource] | None, cloud: CloudSource | None, top_k: int
) -> _Request:
    if (views is None) == (cloud is None):
        raise ValueError("recognize needs exactly one of views=... or cloud=...")
    if cloud is not None:
        body, media = _cloud_body(cloud)
        return _Request(
            "POST",
            "/v1/recognize/cloud",
            params={"top_k": top_k},
            content=body,
            headers={"Content-Type": media},
        )
    assert views is not None
    return _Request("POST", "/v1/recognize", params={"top_k": top_k}, files=multipart_views(views))


#: One object of a batch: 3 views (bytes or paths), or an (N, 3) array of points.
BatchItem = Sequence[ViewSource] | np.ndarray


def _recognize_batch(items: Sequence[BatchItem], top_k: int) -> _Request:
    if not items:
        raise ValueError("recognize_batch needs at least one item")
    body: list[dict[str, Any]] = []
    for item in items:
        if isinstance(item, np.ndarray):
            if item.ndim != 2 or item.shape[1] != 3:
                raise ValueError(f"a point-cloud item must be (N, 3), got {item.shape}")
            body.append({"points": np.asarray(item, dtype=np.float64).tolist()})
        else:
            body.append(json_examples([item])[0])
    return _Request("POST", "/v1/recognize/batch", json={"items": body, "top_k": top_k})


def _teach(
    label: str,
    views: Sequence[ViewSource] | None,
    examples: Sequence[Sequence[ViewSource]] | None,
    cloud: CloudSource | None,
    wait: bool,
    key: str | None,
) -> _Request:
    given = [x is not None for x in (views, examples, cloud)]
    if sum(given) != 1:
        raise ValueError("teach needs exactly one of views=..., examples=[...] or cloud=...")
    params: dict[str, Any] = {"wait": "true"} if wait else {}
    headers = {"Idempotency-Key": key or f"den3d-client-{uuid.uuid4()}"}
    if cloud is not None:
        body, media = _cloud_body(cloud)
        return _Request(
            "POST",
            "/v1/teach/cloud",
            params={**params, "label": label},
            content=body,
            headers={**headers, "Content-Type": media},
            waits=wait,
        )
    if views is not None:
        return _Request(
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
    return _Request("POST", "/v1/teach", params=params, json=body_json, headers=headers, waits=wait)


def _correct(recognition_id: str, label: str, wait: bool, key: str | None) -> _Request:
    return _Request(
        "POST",
        "/v1/correct",
        params={"wait": "true"} if wait else {},
        json={"recognition_id": recognition_id, "label": label},
        headers={"Idempotency-Key": key or f"den3d-client-{uuid.uuid4()}"},
        waits=wait,
    )


def _segment(value: str, what: str) -> str:
    """One path segment, percent-encoded (``/`` too): a name can never reach another route."""
    if not isinstance(value, str):
        raise TypeError(f"{what} must be a string, got {type(value).__name__}")
    if not value:
        raise ValueError(f"{what} must not be empty")
    quoted = urllib.parse.quote(value, safe="")
    # "." and ".." would be resolved away as dot-segments (/v1/categories/../merge).
    return quoted.replace(".", "%2E") if quoted in (".", "..") else quoted


def _version(version: int) -> int:
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"a model version is a positive integer, got {version!r}")
    return version


def _limit(limit: int, offset: int = 0) -> dict[str, Any]:
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise ValueError(f"limit must be a positive integer, got {limit!r}")
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise ValueError(f"offset must be a non-negative integer, got {offset!r}")
    return {"limit": limit, "offset": offset} if offset else {"limit": limit}


def _change(
    method: str,
    path: str,
    *,
    purge: bool = False,
    wait: bool = False,
    json: Any = None,
    key: str | None = None,
) -> _Request:
    """A change of what den3d knows (admin): ``?purge``, ``?wait``, retry-safe."""
    params: dict[str, Any] = {}
    if purge:
        params["purge"] = "true"
    if wait:
        params["wait"] = "true"
    return _Request(
        method,
        path,
        params=params,
        json=json,
        headers={"Idempotency-Key": key or f"den3d-client-{uuid.uuid4()}"},
        waits=wait,
    )


def _forget_category(name: str, purge: bool, wait: bool, key: str | None) -> _Request:
    path = f"/v1/categories/{_segment(name, 'category name')}"
    return _change("DELETE", path, purge=purge, wait=wait, key=key)


def _rename_category(name: str, new_name: str, wait: bool, key: str | None) -> _Request:
    path = f"/v1/categories/{_segment(name, 'category name')}"
    _segment(new_name, "new name")  # the same checks; it travels in the body
    return _change("PATCH", path, wait=wait, json={"name": new_name}, key=key)


def _merge_category(name: str, into: str, wait: bool, key: str | None) -> _Request:
    path = f"/v1/categories/{_segment(name, 'category name')}/merge"
    _segment(into, "category to merge into")
    if into == name:
        raise ValueError(f"cannot merge {name!r} into itself")
    return _change("POST", path, wait=wait, json={"into": into}, key=key)


def _category_examples(name: str, limit: int, offset: int) -> _Request:
    path = f"/v1/categories/{_segment(name, 'category name')}/examples"
    return _Request("GET", path, params=_limit(limit, offset))


def _forget_example(example_id: str, purge: bool, wait: bool, key: str | None) -> _Request:
    path = f"/v1/examples/{_segment(example_id, 'example id')}"
    return _change("DELETE", path, purge=purge, wait=wait, key=key)


def _forget_correction(recognition_id: str, purge: bool, wait: bool, key: str | None) -> _Request:
    path = f"/v1/recognitions/{_segment(recognition_id, 'recognition id')}/correction"
    return _change("DELETE", path, purge=purge, wait=wait, key=key)


def _problem(response: httpx.Response) -> Den3dAPIError:
    try:
        problem = Problem.model_validate(response.json())
    except (ValueError, ValidationError):
        # Not from den3d itself (a proxy, a crashed worker): keep what it said, briefly.
        problem = Problem(
            title=response.reason_phrase or "HTTP error",
            status=response.status_code,
            detail=response.text[:500],
        )
    return Den3dAPIError(problem, response.headers)


def _parse(response: httpx.Response, model: type[M]) -> M:
    try:
        return model.model_validate(response.json())
    except (ValueError, ValidationError) as exc:
        raise Den3dClientError(
            f"unexpected answer from {response.request.url.path} ({response.status_code}): {exc}"
        ) from exc


def _resolve(url: str | None, api_key: str | None) -> tuple[str, str | None]:
    key = api_key if api_key is not None else os.environ.get("DEN3D_API_KEY")
    return (url or os.environ.get("DEN3D_URL") or DEFAULT_URL).rstrip("/"), key or None


def _headers(api_key: str | None) -> dict[str, str]:
    headers = {"User-Agent": "den3d-client/1", "Accept": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    return headers


class _Policy:
    """The retry decision both clients share: what to wait before try ``retry + 1``, or None."""

    def __init__(self, retry: RetryPolicy) -> None:
        self.retry = retry

    def after_response(self, response: httpx.Response, retry: int) -> float | None:
        if response.status_code not in self.retry.statuses or retry + 1 >= self.retry.attempts:
            return None
        asked = retry_after_s(response.headers.get("Retry-After"))
        if asked is None:
            return self.retry.backoff(retry)
        return asked if asked <= self.retry.max_wait_s else None

    def after_error(self, retry: int) -> float | None:
        return self.retry.backoff(retry) if retry + 1 < self.retry.attempts else None


# ---------------------------------------------------------------------------- sync
class Den3dClient:
    """A blocking den3d client; thread-safe (httpx pools connections and keeps them alive)."""

    def __init__(
        self,
        url: str | None = None,
        api_key: str | None = None,
        *,
        timeout_s: float = 30.0,
        wait_timeout_s: float = 150.0,
        retry: RetryPolicy | None = None,
        http: httpx.Client | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        """``http``: an httpx client to use instead of a fresh pool (tests pass one in)."""
        self.url, self.api_key = _resolve(url, api_key)
        self.timeout = httpx.Timeout(timeout_s, connect=min(10.0, timeout_s))
        self.wait_timeout = httpx.Timeout(wait_timeout_s, connect=min(10.0, timeout_s))
        self.policy = _Policy(retry or RetryPolicy())
        self._sleep = sleep
        self._owns_http = http is None
        self.http = http or httpx.Client(base_url=self.url, timeout=self.timeout)
        self._headers = _headers(self.api_key)  # per request: a passed-in client stays as it is

    def __enter__(self) -> Den3dClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._owns_http:
            self.http.close()

    def _timeout(self, req: _Request) -> Any:
        # A passed-in client keeps its own timeouts, except for calls the server may hold open.
        if req.waits:
            return self.wait_timeout
        return self.timeout if self._owns_http else httpx.USE_CLIENT_DEFAULT

    def _send(self, req: _Request) -> httpx.Response:
        retry = 0
        while True:
            try:
                response = self.http.request(
                    req.method, req.path, timeout=self._timeout(req), **req.kwargs(self._headers)
                )
            except httpx.TransportError as exc:
                delay = self.policy.after_error(retry)
                if delay is None:
                    raise Den3dConnectionError(f"{req.method} {self.url}{req.path}: {exc}") from exc
            else:
                if response.is_success or response.status_code in req.accept:
                    return response
                delay = self.policy.after_response(response, retry)
                if delay is None:
                    raise _problem(response)
            self._sleep(delay)
            retry += 1

    def _call(self, req: _Request, model: type[M]) -> M:
        return _parse(self._send(req), model)

    # ----------------------------------------------------------------- objects
    def recognize(
        self,
        views: Sequence[ViewSource] | None = None,
        *,
        cloud: CloudSource | None = None,
        top_k: int = 3,
    ) -> Recognition:
        """Recognize one object from 3 views (bytes or paths) or a point cloud."""
        return self._call(_recognize(views, cloud, top_k), Recognition)

    def recognize_batch(self, items: Sequence[BatchItem], *, top_k: int = 3) -> list[BatchItemOut]:
        """Several objects of one frame in one call (each 3 views or an (N, 3) point array),
        answered in order: each has a ``result`` or its own ``error``."""
        return self._call(_recognize_batch(items, top_k), RecognizeBatchOut).items

    def teach(
        self,
        label: str,
        views: Sequence[ViewSource] | None = None,
        *,
        examples: Sequence[Sequence[ViewSource]] | None = None,
        cloud: CloudSource | None = None,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAccepted:
        """Store one example (views or cloud) or several (examples) of ``label``, queue learning.

        ``wait=True`` blocks until the learning job ends (the answer then carries the job).
        """
        return self._call(
            _teach(label, views, examples, cloud, wait, idempotency_key), TeachAccepted
        )

    def correct(
        self,
        recognition_id: str,
        label: str,
        *,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAccepted:
        """Tell the service a kept recognition really was ``label``."""
        return self._call(_correct(recognition_id, label, wait, idempotency_key), TeachAccepted)

    def recognition_views(self, recognition_id: str) -> bytes:
        """The PNG of the three views the service used for a recognition."""
        path = f"/v1/recognitions/{_segment(recognition_id, 'recognition id')}/views.png"
        return self._send(_Request("GET", path)).content

    def recognitions(self, *, limit: int = 50) -> list[RecentRecognition]:
        """The kept recognitions, newest first (``views_url`` names their views' PNG)."""
        req = _Request("GET", "/v1/recognitions", params=_limit(limit))
        return self._call(req, RecognitionList).recognitions

    # ----------------------------------------------------------------- changes (admin)
    def forget_category(
        self,
        name: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAccepted:
        """Forget a category: a new version without it. Its examples are tombstoned, or deleted
        outright with ``purge=True``. ``wait=True`` blocks until the learning job ends."""
        return self._call(_forget_category(name, purge, wait, idempotency_key), ChangeAccepted)

    def rename_category(
        self, name: str, new_name: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAccepted:
        """Rename a category (409 when ``new_name`` exists: merge instead)."""
        return self._call(_rename_category(name, new_name, wait, idempotency_key), ChangeAccepted)

    def merge_category(
        self, name: str, into: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAccepted:
        """Merge category ``name`` into ``into`` (its examples become ``into``'s)."""
        return self._call(_merge_category(name, into, wait, idempotency_key), ChangeAccepted)

    def category_examples(self, name: str, *, limit: int = 50, offset: int = 0) -> ExampleList:
        """A category's stored examples (``views_url``: their views' PNG montage)."""
        return self._call(_category_examples(name, limit, offset), ExampleList)

    def example_views(self, example_id: str) -> bytes:
        """The PNG montage of a stored example's three views."""
        path = f"/v1/examples/{_segment(example_id, 'example id')}/views.png"
        return self._send(_Request("GET", path)).content

    def forget_example(
        self,
        example_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAccepted:
        """Forget one stored example (a new version learned without it)."""
        return self._call(_forget_example(example_id, purge, wait, idempotency_key), ChangeAccepted)

    def forget_correction(
        self,
        recognition_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAccepted:
        """Undo a wrong ``correct``: forget the examples it stored from ``recognition_id``."""
        return self._call(
            _forget_correction(recognition_id, purge, wait, idempotency_key), ChangeAccepted
        )

    def changes(self, *, limit: int = 50) -> list[Change]:
        """The changes asked for, newest first."""
        return self._call(_Request("GET", "/v1/changes", params=_limit(limit)), ChangeList).changes

    # ----------------------------------------------------------------- ops
    def models(self, *, limit: int = 100, offset: int = 0) -> ModelList:
        return self._call(
            _Request("GET", "/v1/models", params={"limit": limit, "offset": offset}), ModelList
        )

    def model(self, version: int) -> ModelVersionDetail:
        return self._call(_Request("GET", f"/v1/models/{int(version)}"), ModelVersionDetail)

    def activate(self, version: int) -> ModelVersionDetail:
        """Roll back or forward to ``version``, or promote a candidate / held one (admin)."""
        return self._call(
            _Request("POST", f"/v1/models/{int(version)}/activate"), ModelVersionDetail
        )

    def discard(self, version: int) -> ModelVersionDetail:
        """Turn down a candidate or held version (admin; 409 for the active version)."""
        path = f"/v1/models/{_version(version)}/discard"
        return self._call(_Request("POST", path), ModelVersionDetail)

    def job(self, job_id: str) -> Job:
        return self._call(_Request("GET", f"/v1/jobs/{_segment(job_id, 'job id')}"), Job)

    def jobs(self, *, limit: int = 50, status: str | None = None) -> list[Job]:
        params: dict[str, Any] = {"limit": limit, **({"status": status} if status else {})}
        return self._call(_Request("GET", "/v1/jobs", params=params), JobList).jobs

    def wait_for_job(self, job_id: str, *, timeout_s: float = 120.0, poll_s: float = 0.25) -> Job:
        """Poll until the job has succeeded or failed; ``TimeoutError`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if job.status in FINISHED:
                return job
            if time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s} s")
            self._sleep(poll_s)

    def categories(self) -> list[Category]:
        return self._call(_Request("GET", "/v1/categories"), CategoryList).categories

    def health(self) -> Health:
        return self._call(_Request("GET", "/healthz"), Health)

    def ready(self) -> Ready:
        """Readiness, also when not ready (503 is an answer here, not an error)."""
        return self._call(_Request("GET", "/readyz", accept=(503,)), Ready)


# ---------------------------------------------------------------------------- async
class AsyncDen3dClient:
    """The asyncio twin of :class:`Den3dClient`: the same methods, awaited."""

    def __init__(
        self,
        url: str | None = None,
        api_key: str | None = None,
        *,
        timeout_s: float = 30.0,
        wait_timeout_s: float = 150.0,
        retry: RetryPolicy | None = None,
        http: httpx.AsyncClient | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        self.url, self.api_key = _resolve(url, api_key)
        self.timeout = httpx.Timeout(timeout_s, connect=min(10.0, timeout_s))
        self.wait_timeout = httpx.Timeout(wait_timeout_s, connect=min(10.0, timeout_s))
        self.policy = _Policy(retry or RetryPolicy())
        self._sleep = sleep
        self._owns_http = http is None
        self.http = http or httpx.AsyncClient(base_url=self.url, timeout=self.timeout)
        self._headers = _headers(self.api_key)

    async def __aenter__(self) -> AsyncDen3dClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._owns_http:
            await self.http.aclose()

    def _timeout(self, req: _Request) -> Any:
        # A passed-in client keeps its own timeouts, except for calls the server may hold open.
        if req.waits:
            return self.wait_timeout
        return self.timeout if self._owns_http else httpx.USE_CLIENT_DEFAULT

    async def _send(self, req: _Request) -> httpx.Response:
        retry = 0
        while True:
            try:
                response = await self.http.request(
                    req.method, req.path, timeout=self._timeout(req), **req.kwargs(self._headers)
                )
            except httpx.TransportError as exc:
                delay = self.policy.after_error(retry)
                if delay is None:
                    raise Den3dConnectionError(f"{req.method} {self.url}{req.path}: {exc}") from exc
            else:
                if response.is_success or response.status_code in req.accept:
                    return response
                delay = self.policy.after_response(response, retry)
                if delay is None:
                    raise _problem(response)
            await self._sleep(delay)
            retry += 1

    async def _call(self, req: _Request, model: type[M]) -> M:
        return _parse(await self._send(req), model)

    async def recognize(
        self,
        views: Sequence[ViewSource] | None = None,
        *,
        cloud: CloudSource | None = None,
        top_k: int = 3,
    ) -> Recognition:
        return await self._call(_recognize(views, cloud, top_k), Recognition)

    async def recognize_batch(
        self, items: Sequence[BatchItem], *, top_k: int = 3
    ) -> list[BatchItemOut]:
        return (await self._call(_recognize_batch(items, top_k), RecognizeBatchOut)).items

    async def teach(
        self,
        label: str,
        views: Sequence[ViewSource] | None = None,
        *,
        examples: Sequence[Sequence[ViewSource]] | None = None,
        cloud: CloudSource | None = None,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAccepted:
        return await self._call(
            _teach(label, views, examples, cloud, wait, idempotency_key), TeachAccepted
        )

    async def correct(
        self,
        recognition_id: str,
        label: str,
        *,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAccepted:
        return await self._call(
            _correct(recognition_id, label, wait, idempotency_key), TeachAccepted
        )

    async def recognition_views(self, recognition_id: str) -> bytes:
        path = f"/v1/recognitions/{_segment(recognition_id, 'recognition id')}/views.png"
        return (await self._send(_Request("GET", path))).content

    async def recognitions(self, *, limit: int = 50) -> list[RecentRecognition]:
        req = _Request("GET", "/v1/recognitions", params=_limit(limit))
        return (await self._call(req, RecognitionList)).recognitions

    async def forget_category(
        self,
        name: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAccepted:
        return await self._call(
            _forget_category(name, purge, wait, idempotency_key), ChangeAccepted
        )

    async def rename_category(
        self, name: str, new_name: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAccepted:
        return await self._call(
            _rename_category(name, new_name, wait, idempotency_key), ChangeAccepted
        )

    async def merge_category(
        self, name: str, into: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAccepted:
        return await self._call(_merge_category(name, into, wait, idempotency_key), ChangeAccepted)

    async def category_examples(
        self, name: str, *, limit: int = 50, offset: int = 0
    ) -> ExampleList:
        return await self._call(_category_examples(name, limit, offset), ExampleList)

    async def example_views(self, example_id: str) -> bytes:
        path = f"/v1/examples/{_segment(example_id, 'example id')}/views.png"
        return (await self._send(_Request("GET", path))).content

    async def forget_example(
        self,
        example_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAccepted:
        return await self._call(
            _forget_example(example_id, purge, wait, idempotency_key), ChangeAccepted
        )

    async def forget_correction(
        self,
        recognition_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAccepted:
        return await self._call(
            _forget_correction(recognition_id, purge, wait, idempotency_key), ChangeAccepted
        )

    async def changes(self, *, limit: int = 50) -> list[Change]:
        req = _Request("GET", "/v1/changes", params=_limit(limit))
        return (await self._call(req, ChangeList)).changes

    async def models(self, *, limit: int = 100, offset: int = 0) -> ModelList:
        return await self._call(
            _Request("GET", "/v1/models", params={"limit": limit, "offset": offset}), ModelList
        )

    async def model(self, version: int) -> ModelVersionDetail:
        return await self._call(_Request("GET", f"/v1/models/{int(version)}"), ModelVersionDetail)

    async def activate(self, version: int) -> ModelVersionDetail:
        return await self._call(
            _Request("POST", f"/v1/models/{int(version)}/activate"), ModelVersionDetail
        )

    async def discard(self, version: int) -> ModelVersionDetail:
        path = f"/v1/models/{_version(version)}/discard"
        return await self._call(_Request("POST", path), ModelVersionDetail)

    async def job(self, job_id: str) -> Job:
        return await self._call(_Request("GET", f"/v1/jobs/{_segment(job_id, 'job id')}"), Job)

    async def jobs(self, *, limit: int = 50, status: str | None = None) -> list[Job]:
        params: dict[str, Any] = {"limit": limit, **({"status": status} if status else {})}
        return (await self._call(_Request("GET", "/v1/jobs", params=params), JobList)).jobs

    async def wait_for_job(
        self, job_id: str, *, timeout_s: float = 120.0, poll_s: float = 0.25
    ) -> Job:
        deadline = time.monotonic() + timeout_s
        while True:
            job = await self.job(job_id)
            if job.status in FINISHED:
                return job
            if time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s} s")
            await self._sleep(poll_s)

    async def categories(self) -> list[Category]:
        return (await self._call(_Request("GET", "/v1/categories"), CategoryList)).categories

    async def health(self) -> Health:
        return await self._call(_Request("GET", "/healthz"), Health)

    async def ready(self) -> Ready:
        return await self._call(_Request("GET", "/readyz", accept=(503,)), Ready)
