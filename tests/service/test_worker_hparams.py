"""A head stored by an older release of the preset learns its next task with today's kernels."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

import service.learning.worker as worker_module
from models.den import DenHead
from storage.tables import ModelVersion
from tests.service.conftest import run_worker, service_of, teach_synthetic


def _stored_head(client: TestClient, version: int) -> DenHead:
    with service_of(client).sessions() as session:
        row = session.scalars(select(ModelVersion).where(ModelVersion.version == version)).one()
        return DenHead.from_bytes(bytes(row.head))


def test_a_head_of_the_previous_fast_kernels_is_upgraded_by_its_next_task(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client(api_keys="")
    # The first version is learned as a session-15 release learned it: the old kernels.
    today = worker_module.hyper_parameters
    monkeypatch.setattr(
        worker_module,
        "hyper_parameters",
        lambda s: replace(today(s), output_skip_rows="all", adam="foreach"),
    )
    teach_synthetic(client, 0)
    teach_synthetic(client, 1)
    assert run_worker(client) >= 1
    first = _stored_head(client, 1)
    assert (first.hparams.output_skip_rows, first.hparams.adam) == ("all", "foreach")
    monkeypatch.setattr(worker_module, "hyper_parameters", today)
    teach_synthetic(client, 2)
    assert run_worker(client) == 1
    second = _stored_head(client, 2)
    assert second.categories == ["cat0", "cat1", "cat2"]
    assert (second.hparams.output_skip_rows, second.hparams.adam) == ("targets", "fused")
    assert second.hparams == replace(first.hparams, output_skip_rows="targets", adam="fused")


def test_a_paper_head_keeps_its_own_kernels(make_client: Callable[..., TestClient]) -> None:
    client = make_client(api_keys="", den_preset="paper")
    teach_synthetic(client, 0)
    teach_synthetic(client, 1)
    assert run_worker(client) >= 1
    teach_synthetic(client, 2)
    assert run_worker(client) == 1
    head = _stored_head(client, 2)
    assert head.categories == ["cat0", "cat1", "cat2"]
    assert (head.hparams.output_skip_rows, head.hparams.adam) == ("all", "foreach")
