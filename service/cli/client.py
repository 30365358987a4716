"""Python client of the den3d HTTP API answering with the server's pydantic models.

The transport is the light client's (``clients/python``, package :mod:`den3d_client`): the
same two clients, retry policy, idempotency keys, request encoding and errors, only the
results differ: here they are :mod:`service.api.schemas` models, as the ``den3d`` CLI, the
benches and the tests use them::

    from service.cli.client import Den3dClient

    with Den3dClient("http://127.0.0.1:8000", api_key="...") as den3d:
        seen = den3d.recognize(cloud=points)          # an (N, 3) array, or a .npy path
        if not seen.known:
            den3d.teach("mug", cloud=points, wait=True)

A robot or script that does not run the server wants :mod:`den3d_client` itself (it installs
with httpx alone). The exceptions are :mod:`den3d_client`'s own classes, so ``except
service.cli.client.Den3dAPIError`` catches errors of either client.
"""

from __future__ import annotations

from den3d_client import (
    DEFAULT_URL,
    FINISHED,
    BatchItem,
    CloudSource,
    Den3dAPIError,
    Den3dClientError,
    Den3dConnectionError,
    Results,
    RetryPolicy,
    ViewSource,
    json_examples,
    multipart_views,
    retry_after_s,
)
from den3d_client.client import AsyncClient, SyncClient
from service.api.schemas import (
    BatchItemOut,
    Category,
    Change,
    ChangeAccepted,
    ExampleList,
    Health,
    Job,
    ModelList,
    ModelVersionDetail,
    Ready,
    RecentRecognition,
    Recognition,
    TeachAccepted,
)

__all__ = [
    "DEFAULT_URL",
    "FINISHED",
    "SERVER_MODELS",
    "AsyncDen3dClient",
    "BatchItem",
    "CloudSource",
    "Den3dAPIError",
    "Den3dClient",
    "Den3dClientError",
    "Den3dConnectionError",
    "RetryPolicy",
    "ViewSource",
    "json_examples",
    "multipart_views",
    "retry_after_s",
]

SERVER_MODELS = Results(
    recognition=Recognition.model_validate,
    batch_result=BatchItemOut.model_validate,
    teach_accepted=TeachAccepted.model_validate,
    recent_recognition=RecentRecognition.model_validate,
    change_accepted=ChangeAccepted.model_validate,
    change=Change.model_validate,
    example_list=ExampleList.model_validate,
    model_list=ModelList.model_validate,
    model_detail=ModelVersionDetail.model_validate,
    job=Job.model_validate,
    category=Category.model_validate,
    health=Health.model_validate,
    ready=Ready.model_validate,
)
"""The results of this module's clients: the pydantic models the server answers with."""


class Den3dClient(
    SyncClient[
        Recognition,
        BatchItemOut,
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
    """A blocking den3d client (:class:`den3d_client.SyncClient`) with pydantic results."""

    results = SERVER_MODELS


class AsyncDen3dClient(
    AsyncClient[
        Recognition,
        BatchItemOut,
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

    results = SERVER_MODELS
