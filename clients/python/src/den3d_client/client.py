"""The two clients, :class:`Den3dClient` (sync) and :class:`AsyncDen3dClient` (asyncio).

The transport (one keep-alive httpx pool, timeouts, retries, problem errors) and every method
are written once, in :class:`SyncClient` and :class:`AsyncClient`, generic in their result
types: a concrete client names its :class:`~den3d_client.results.Results`. This package's
clients answer with its dataclasses; the den3d server package (``service.cli.client``) subclasses
the same bases with its pydantic models.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, Generic, TypeVar

import httpx

from den3d_client import routes
from den3d_client.encoding import BatchItem, CloudSource, ViewSource
from den3d_client.errors import Den3dAPIError, Den3dClientError, Den3dConnectionError
from den3d_client.results import (
    DATACLASSES,
    BatchResult,
    BatchResultT,
    Category,
    CategoryT,
    Change,
    ChangeAccepted,
    ChangeAcceptedT,
    ChangeT,
    ExampleList,
    ExampleListT,
    Health,
    HealthT,
    Job,
    JobT,
    LearnAccepted,
    ModelDetailT,
    ModelList,
    ModelListT,
    ModelVersionDetail,
    Problem,
    Ready,
    ReadyT,
    RecentRecognition,
    RecentRecognitionT,
    Recognition,
    RecognitionT,
    Results,
    TeachAccepted,
    TeachAcceptedT,
    decode,
)
from den3d_client.retry import RetryPolicy

DEFAULT_URL = "http://127.0.0.1:8000"
FINISHED = ("succeeded", "failed")
USER_AGENT = "den3d-client/1"

T = TypeVar("T")


def _resolve(url: str | None, api_key: str | None) -> tuple[str, str | None]:
    key = api_key if api_key is not None else os.environ.get("DEN3D_API_KEY")
    return (url or os.environ.get("DEN3D_URL") or DEFAULT_URL).rstrip("/"), key or None


def _problem(response: httpx.Response) -> Den3dAPIError:
    try:
        problem = decode(Problem, response.json())
    except ValueError:
        # Not from den3d itself (a proxy, a crashed worker): keep what it said, briefly.
        problem = Problem(
            title=response.reason_phrase or "HTTP error",
            status=response.status_code,
            detail=response.text[:500],
        )
    return Den3dAPIError(problem, response.headers)


def _one(response: httpx.Response, parse: Callable[[Any], T]) -> T:
    """The answer parsed into its result."""
    return _many(response, parse, None)[0]


def _many(response: httpx.Response, parse: Callable[[Any], T], key: str | None) -> list[T]:
    """A list answer ``{key: [...]}`` parsed item by item (``key`` None: the answer itself)."""
    try:
        data = response.json()
        if key is None:
            return [parse(data)]
        if not isinstance(data, dict) or not isinstance(data.get(key), list):
            raise ValueError(f"expected an object with an array {key!r}")
        return [parse(item) for item in data[key]]
    except (ValueError, TypeError, KeyError) as exc:
        raise Den3dClientError(
            f"unexpected answer from {response.request.url.path} ({response.status_code}): {exc}"
        ) from exc


class _Transport(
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
    """What both clients share: configuration, headers, timeouts, the retry decision."""

    results: Results[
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
    """How answers become results; each concrete client class sets it."""

    def _configure(
        self,
        url: str | None,
        api_key: str | None,
        timeout_s: float,
        wait_timeout_s: float,
        retry: RetryPolicy | None,
        owns_http: bool,
    ) -> None:
        self.url, self.api_key = _resolve(url, api_key)
        self.timeout = httpx.Timeout(timeout_s, connect=min(10.0, timeout_s))
        self.wait_timeout = httpx.Timeout(wait_timeout_s, connect=min(10.0, timeout_s))
        self.policy = retry or RetryPolicy()
        self._owns_http = owns_http
        # Sent per request: a passed-in httpx client stays as it is.
        self._headers = {"User-Agent": USER_AGENT, "Accept": "application/json"}
        if self.api_key:
            self._headers["Authorization"] = f"Bearer {self.api_key}"

    def _timeout(self, req: routes.ApiRequest) -> Any:
        # A passed-in client keeps its own timeouts, except for calls the server may hold open.
        if req.waits:
            return self.wait_timeout
        return self.timeout if self._owns_http else httpx.USE_CLIENT_DEFAULT

    def _retry_delay(
        self, req: routes.ApiRequest, outcome: httpx.Response | httpx.TransportError, retry: int
    ) -> float:
        """What to wait before the next try; raises when there is none."""
        if isinstance(outcome, httpx.TransportError):
            delay = self.policy.after_error(retry)
            if delay is None:
                raise Den3dConnectionError(
                    f"{req.method} {self.url}{req.path}: {outcome}"
                ) from outcome
            return delay
        delay = self.policy.after_response(outcome, retry)
        if delay is None:
            raise _problem(outcome)
        return delay


def _learn_accepted(data: Any) -> LearnAccepted:
    return decode(LearnAccepted, data)


def _done(req: routes.ApiRequest, response: httpx.Response) -> bool:
    return response.is_success or response.status_code in req.accept


# ---------------------------------------------------------------------------- sync
class SyncClient(
    _Transport[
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
        """``url``: default ``$DEN3D_URL``, else ``http://127.0.0.1:8000``; ``api_key``:
        default ``$DEN3D_API_KEY``; ``http``: an httpx client to use instead of a fresh pool
        (tests pass one in)."""
        self._configure(url, api_key, timeout_s, wait_timeout_s, retry, http is None)
        self._sleep = sleep
        self.http = http or httpx.Client(base_url=self.url, timeout=self.timeout)

    def __enter__(self: T) -> T:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._owns_http:
            self.http.close()

    def _send(self, req: routes.ApiRequest) -> httpx.Response:
        retry = 0
        while True:
            outcome: httpx.Response | httpx.TransportError
            try:
                outcome = self.http.request(
                    req.method, req.path, timeout=self._timeout(req), **req.kwargs(self._headers)
                )
            except httpx.TransportError as exc:
                outcome = exc
            else:
                if _done(req, outcome):
                    return outcome
            self._sleep(self._retry_delay(req, outcome, retry))
            retry += 1

    # ----------------------------------------------------------------- objects
    def recognize(
        self,
        views: Sequence[ViewSource] | None = None,
        *,
        cloud: CloudSource | None = None,
        top_k: int = 3,
    ) -> RecognitionT:
        """Recognize one object from 3 views (bytes, paths or PIL images) or a point cloud
        (an (N, 3) numpy array, rows ``[[x, y, z], ...]``, ``.npy`` / raw float32 bytes, or
        such a file)."""
        return _one(self._send(routes.recognize(views, cloud, top_k)), self.results.recognition)

    def recognize_batch(self, items: Sequence[BatchItem], *, top_k: int = 3) -> list[BatchResultT]:
        """Several objects of one frame in one call (each 3 views, or its points), answered in
        order: each has a ``result`` or its own ``error``."""
        req = routes.recognize_batch(items, top_k)
        return _many(self._send(req), self.results.batch_result, "items")

    def teach(
        self,
        label: str,
        views: Sequence[ViewSource] | None = None,
        *,
        examples: Sequence[Sequence[ViewSource]] | None = None,
        cloud: CloudSource | None = None,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAcceptedT:
        """Store one example (views or cloud) or several (examples) of ``label``, queue learning.

        ``wait=True`` blocks until the learning job ends (the answer then carries the job).
        """
        req = routes.teach(label, views, examples, cloud, wait, idempotency_key)
        return _one(self._send(req), self.results.teach_accepted)

    def correct(
        self,
        recognition_id: str,
        label: str,
        *,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAcceptedT:
        """Tell the service a kept recognition really was ``label``."""
        req = routes.correct(recognition_id, label, wait, idempotency_key)
        return _one(self._send(req), self.results.teach_accepted)

    def recognition_views(self, recognition_id: str) -> bytes:
        """The PNG of the three views the service used for a recognition."""
        return self._send(routes.recognition_views(recognition_id)).content

    def recognitions(self, *, limit: int = 50) -> list[RecentRecognitionT]:
        """The kept recognitions, newest first (``views_url`` names their views' PNG)."""
        req = routes.recognitions(limit)
        return _many(self._send(req), self.results.recent_recognition, "recognitions")

    # ----------------------------------------------------------------- changes (admin)
    def forget_category(
        self,
        name: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        """Forget a category: a new version without it. Its examples are tombstoned, or deleted
        outright with ``purge=True``. ``wait=True`` blocks until the learning job ends."""
        req = routes.forget_category(name, purge, wait, idempotency_key)
        return _one(self._send(req), self.results.change_accepted)

    def rename_category(
        self, name: str, new_name: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAcceptedT:
        """Rename a category (409 when ``new_name`` exists: merge instead)."""
        req = routes.rename_category(name, new_name, wait, idempotency_key)
        return _one(self._send(req), self.results.change_accepted)

    def merge_category(
        self, name: str, into: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAcceptedT:
        """Merge category ``name`` into ``into`` (its examples become ``into``'s)."""
        req = routes.merge_category(name, into, wait, idempotency_key)
        return _one(self._send(req), self.results.change_accepted)

    def learn_category(self, name: str, *, wait: bool = False) -> LearnAccepted:
        """Learn a category the active version lacks (its ``state`` is ``not_learned``, after a
        rollback) into the next version (admin)."""
        return _one(self._send(routes.learn_category(name, wait)), _learn_accepted)

    def category_examples(self, name: str, *, limit: int = 50, offset: int = 0) -> ExampleListT:
        """A category's stored examples (``views_url``: their views' PNG montage)."""
        req = routes.category_examples(name, limit, offset)
        return _one(self._send(req), self.results.example_list)

    def example_views(self, example_id: str) -> bytes:
        """The PNG montage of a stored example's three views."""
        return self._send(routes.example_views(example_id)).content

    def forget_example(
        self,
        example_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        """Forget one stored example (a new version learned without it)."""
        req = routes.forget_example(example_id, purge, wait, idempotency_key)
        return _one(self._send(req), self.results.change_accepted)

    def forget_teach(
        self,
        teach_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        """Undo a teach: forget every example it stored (``teach_id`` from its answer) in one
        change and one new version."""
        req = routes.forget_teach(teach_id, purge, wait, idempotency_key)
        return _one(self._send(req), self.results.change_accepted)

    def forget_correction(
        self,
        recognition_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        """Undo a wrong ``correct``: forget the examples it stored from ``recognition_id``."""
        req = routes.forget_correction(recognition_id, purge, wait, idempotency_key)
        return _one(self._send(req), self.results.change_accepted)

    def changes(self, *, limit: int = 50) -> list[ChangeT]:
        """The changes asked for, newest first."""
        return _many(self._send(routes.changes(limit)), self.results.change, "changes")

    # ----------------------------------------------------------------- ops
    def models(self, *, limit: int = 100, offset: int = 0) -> ModelListT:
        return _one(self._send(routes.models(limit, offset)), self.results.model_list)

    def model(self, version: int) -> ModelDetailT:
        return _one(self._send(routes.model(version)), self.results.model_detail)

    def activate(self, version: int) -> ModelDetailT:
        """Roll back or forward to ``version``, or promote a candidate / held one (admin)."""
        return _one(self._send(routes.activate(version)), self.results.model_detail)

    def discard(self, version: int) -> ModelDetailT:
        """Turn down a candidate or held version (admin; 409 for the active version)."""
        return _one(self._send(routes.discard(version)), self.results.model_detail)

    def pin(self, version: int) -> ModelDetailT:
        """Keep ``version``'s weights whatever the retention policy says (admin; 409 when
        they were already pruned)."""
        return _one(self._send(routes.pin(version)), self.results.model_detail)

    def unpin(self, version: int) -> ModelDetailT:
        """Let the retention policy prune ``version``'s weights again (admin)."""
        return _one(self._send(routes.unpin(version)), self.results.model_detail)

    def job(self, job_id: str) -> JobT:
        return _one(self._send(routes.job(job_id)), self.results.job)

    def jobs(self, *, limit: int = 50, status: str | None = None) -> list[JobT]:
        return _many(self._send(routes.jobs(limit, status)), self.results.job, "jobs")

    def wait_for_job(self, job_id: str, *, timeout_s: float = 120.0, poll_s: float = 0.25) -> JobT:
        """Poll until the job has succeeded or failed; ``TimeoutError`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if job.status in FINISHED:
                return job
            if time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s} s")
            self._sleep(poll_s)

    def categories(self) -> list[CategoryT]:
        return _many(self._send(routes.categories()), self.results.category, "categories")

    def health(self) -> HealthT:
        return _one(self._send(routes.health()), self.results.health)

    def ready(self) -> ReadyT:
        """Readiness, also when not ready (503 is an answer here, not an error)."""
        return _one(self._send(routes.ready()), self.results.ready)


# ---------------------------------------------------------------------------- async
class AsyncClient(
    _Transport[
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
    """The asyncio twin of :class:`SyncClient`: the same methods, awaited."""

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
        self._configure(url, api_key, timeout_s, wait_timeout_s, retry, http is None)
        self._sleep = sleep
        self.http = http or httpx.AsyncClient(base_url=self.url, timeout=self.timeout)

    async def __aenter__(self: T) -> T:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._owns_http:
            await self.http.aclose()

    async def _send(self, req: routes.ApiRequest) -> httpx.Response:
        retry = 0
        while True:
            outcome: httpx.Response | httpx.TransportError
            try:
                outcome = await self.http.request(
                    req.method, req.path, timeout=self._timeout(req), **req.kwargs(self._headers)
                )
            except httpx.TransportError as exc:
                outcome = exc
            else:
                if _done(req, outcome):
                    return outcome
            await self._sleep(self._retry_delay(req, outcome, retry))
            retry += 1

    async def recognize(
        self,
        views: Sequence[ViewSource] | None = None,
        *,
        cloud: CloudSource | None = None,
        top_k: int = 3,
    ) -> RecognitionT:
        req = routes.recognize(views, cloud, top_k)
        return _one(await self._send(req), self.results.recognition)

    async def recognize_batch(
        self, items: Sequence[BatchItem], *, top_k: int = 3
    ) -> list[BatchResultT]:
        req = routes.recognize_batch(items, top_k)
        return _many(await self._send(req), self.results.batch_result, "items")

    async def teach(
        self,
        label: str,
        views: Sequence[ViewSource] | None = None,
        *,
        examples: Sequence[Sequence[ViewSource]] | None = None,
        cloud: CloudSource | None = None,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAcceptedT:
        req = routes.teach(label, views, examples, cloud, wait, idempotency_key)
        return _one(await self._send(req), self.results.teach_accepted)

    async def correct(
        self,
        recognition_id: str,
        label: str,
        *,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> TeachAcceptedT:
        req = routes.correct(recognition_id, label, wait, idempotency_key)
        return _one(await self._send(req), self.results.teach_accepted)

    async def recognition_views(self, recognition_id: str) -> bytes:
        return (await self._send(routes.recognition_views(recognition_id))).content

    async def recognitions(self, *, limit: int = 50) -> list[RecentRecognitionT]:
        req = routes.recognitions(limit)
        return _many(await self._send(req), self.results.recent_recognition, "recognitions")

    async def forget_category(
        self,
        name: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        req = routes.forget_category(name, purge, wait, idempotency_key)
        return _one(await self._send(req), self.results.change_accepted)

    async def rename_category(
        self, name: str, new_name: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAcceptedT:
        req = routes.rename_category(name, new_name, wait, idempotency_key)
        return _one(await self._send(req), self.results.change_accepted)

    async def merge_category(
        self, name: str, into: str, *, wait: bool = False, idempotency_key: str | None = None
    ) -> ChangeAcceptedT:
        req = routes.merge_category(name, into, wait, idempotency_key)
        return _one(await self._send(req), self.results.change_accepted)

    async def learn_category(self, name: str, *, wait: bool = False) -> LearnAccepted:
        return _one(await self._send(routes.learn_category(name, wait)), _learn_accepted)

    async def category_examples(
        self, name: str, *, limit: int = 50, offset: int = 0
    ) -> ExampleListT:
        req = routes.category_examples(name, limit, offset)
        return _one(await self._send(req), self.results.example_list)

    async def example_views(self, example_id: str) -> bytes:
        return (await self._send(routes.example_views(example_id))).content

    async def forget_example(
        self,
        example_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        req = routes.forget_example(example_id, purge, wait, idempotency_key)
        return _one(await self._send(req), self.results.change_accepted)

    async def forget_teach(
        self,
        teach_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        req = routes.forget_teach(teach_id, purge, wait, idempotency_key)
        return _one(await self._send(req), self.results.change_accepted)

    async def forget_correction(
        self,
        recognition_id: str,
        *,
        purge: bool = False,
        wait: bool = False,
        idempotency_key: str | None = None,
    ) -> ChangeAcceptedT:
        req = routes.forget_correction(recognition_id, purge, wait, idempotency_key)
        return _one(await self._send(req), self.results.change_accepted)

    async def changes(self, *, limit: int = 50) -> list[ChangeT]:
        return _many(await self._send(routes.changes(limit)), self.results.change, "changes")

    async def models(self, *, limit: int = 100, offset: int = 0) -> ModelListT:
        return _one(await self._send(routes.models(limit, offset)), self.results.model_list)

    async def model(self, version: int) -> ModelDetailT:
        return _one(await self._send(routes.model(version)), self.results.model_detail)

    async def activate(self, version: int) -> ModelDetailT:
        return _one(await self._send(routes.activate(version)), self.results.model_detail)

    async def discard(self, version: int) -> ModelDetailT:
        return _one(await self._send(routes.discard(version)), self.results.model_detail)

    async def pin(self, version: int) -> ModelDetailT:
        return _one(await self._send(routes.pin(version)), self.results.model_detail)

    async def unpin(self, version: int) -> ModelDetailT:
        return _one(await self._send(routes.unpin(version)), self.results.model_detail)

    async def job(self, job_id: str) -> JobT:
        return _one(await self._send(routes.job(job_id)), self.results.job)

    async def jobs(self, *, limit: int = 50, status: str | None = None) -> list[JobT]:
        return _many(await self._send(routes.jobs(limit, status)), self.results.job, "jobs")

    async def wait_for_job(
        self, job_id: str, *, timeout_s: float = 120.0, poll_s: float = 0.25
    ) -> JobT:
        deadline = time.monotonic() + timeout_s
        while True:
            job = await self.job(job_id)
            if job.status in FINISHED:
                return job
            if time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s} s")
            await self._sleep(poll_s)

    async def categories(self) -> list[CategoryT]:
        return _many(await self._send(routes.categories()), self.results.category, "categories")

    async def health(self) -> HealthT:
        return _one(await self._send(routes.health()), self.results.health)

    async def ready(self) -> ReadyT:
        return _one(await self._send(routes.ready()), self.results.ready)


# ---------------------------------------------------------------------------- this package's
class Den3dClient(
    SyncClient[
        Recognition,
        BatchResult,
        TeachAccepted,
        RecentRecognition,
        ChangeAccepted,
        Change,
        ExampleList,
        ModelList,
        ModelVersionDetail,
        Job,
        Category,
        Health,
        Ready,
    ]
):
    """A blocking den3d client answering with :mod:`den3d_client.results` dataclasses."""

    results = DATACLASSES


class AsyncDen3dClient(
    AsyncClient[
        Recognition,
        BatchResult,
        TeachAccepted,
        RecentRecognition,
        ChangeAccepted,
        Change,
        ExampleList,
        ModelList,
        ModelVersionDetail,
        Job,
        Category,
        Health,
        Ready,
    ]
):
    """The asyncio twin of :class:`Den3dClient`: the same methods, awaited."""

    results = DATACLASSES
