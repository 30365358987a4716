"""den3d-client: the light, typed Python client of the den3d HTTP API, for robots and scripts.

Needs only ``httpx``; numpy (clouds as arrays) and pillow (views as PIL images) are used when
the caller passes them, never imported otherwise::

    from den3d_client import Den3dClient

    with Den3dClient("http://127.0.0.1:8000", api_key="...") as den3d:
        seen = den3d.recognize(cloud="object.npy")    # or an (N, 3) array, or 3 views
        if not seen.known:
            den3d.teach("mug", cloud="object.npy", wait=True)

* Results are frozen dataclasses (:mod:`den3d_client.results`); fields a newer server adds are
  ignored, an answer missing a required field raises :class:`Den3dClientError`.
* Every error answer raises :class:`Den3dAPIError` carrying the RFC 9457 problem detail; a
  server that cannot be reached raises :class:`Den3dConnectionError`.
* 429 and 503 answers and connection failures are retried with exponential backoff and jitter,
  waiting what ``Retry-After`` asks (up to :attr:`RetryPolicy.max_wait_s`).
* ``teach``, ``correct`` and the changes of what den3d knows (admin) send an
  ``Idempotency-Key`` (a fresh one per call unless given), the same on each retry of that call,
  so a retried teach never stores an example twice. Names and ids in paths are
  percent-encoded (a category name may hold spaces, slashes or any unicode).

``url`` defaults to ``$DEN3D_URL`` (else ``http://127.0.0.1:8000``), ``api_key`` to
``$DEN3D_API_KEY``.
"""

from den3d_client.client import (
    DEFAULT_URL,
    FINISHED,
    AsyncClient,
    AsyncDen3dClient,
    Den3dClient,
    SyncClient,
)
from den3d_client.encoding import BatchItem, CloudSource, ViewSource, json_examples, multipart_views
from den3d_client.errors import Den3dAPIError, Den3dClientError, Den3dConnectionError
from den3d_client.results import (
    DATACLASSES,
    BatchResult,
    Category,
    Change,
    ChangeAccepted,
    ExampleList,
    Health,
    Job,
    LearnAccepted,
    Learning,
    ModelList,
    ModelVersion,
    ModelVersionDetail,
    Problem,
    Ready,
    RecentRecognition,
    Recognition,
    Results,
    ScoredLabel,
    StoredExample,
    TeachAccepted,
)
from den3d_client.retry import RetryPolicy, retry_after_s

__version__ = "0.1.0"

__all__ = [
    "DATACLASSES",
    "DEFAULT_URL",
    "FINISHED",
    "AsyncClient",
    "AsyncDen3dClient",
    "BatchItem",
    "BatchResult",
    "Category",
    "Change",
    "ChangeAccepted",
    "CloudSource",
    "Den3dAPIError",
    "Den3dClient",
    "Den3dClientError",
    "Den3dConnectionError",
    "ExampleList",
    "Health",
    "Job",
    "LearnAccepted",
    "Learning",
    "ModelList",
    "ModelVersion",
    "ModelVersionDetail",
    "Problem",
    "Ready",
    "RecentRecognition",
    "Recognition",
    "Results",
    "RetryPolicy",
    "ScoredLabel",
    "StoredExample",
    "SyncClient",
    "TeachAccepted",
    "ViewSource",
    "json_examples",
    "multipart_views",
    "retry_after_s",
]
