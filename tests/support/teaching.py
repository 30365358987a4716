"""Teach and learn a few categories in-process, for tests that need a model to ask.

Over HTTP (a ``TestClient`` of the service app, the worker run in the test's process):
:func:`teach_synthetic` stores synthetic triplets of one category, :func:`learned` teaches three
categories (ring, box, cone) and runs the worker. On a bare :class:`Den3dService`:
:func:`learn` runs a learning worker until no job is left and refreshes the registry.
"""

from __future__ import annotations

from fastapi.testclient import TestClient

from service.learning.worker import LearningWorker
from service.runtime.core import Den3dService
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import TEACH, multipart, run_worker


def teach_synthetic(client: TestClient, label: str, category: int, n: int = 2) -> None:
    for variant in range(n):
        r = client.post(
            "/v1/teach",
            data={"label": label},
            files=multipart(synthetic_triplet(category, variant)),
            headers=TEACH,
        )
        assert r.status_code == 202, r.text


def learned(client: TestClient) -> None:
    for i, label in enumerate(["ring", "box", "cone"]):
        teach_synthetic(client, label, i)
    run_worker(client)


def learn(core: Den3dService) -> None:
    worker = LearningWorker(
        core.settings,
        core.sessions,
        feature_identity=core.feature_identity,
        feature_dim=core.backbone.feature_dim,
        worker_id="core-test",
    )
    while worker.run_once():
        pass
    core.registry.refresh()
