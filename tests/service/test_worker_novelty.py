"""What the worker keeps between versions: novelty blocks (only when the category's stored
examples allow it) and the gate's held-out rows."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from models.novelty import NoveltyModel, NoveltyParams
from service.learning.worker import _kept_blocks
from storage import example_repository, model_repository
from tests.service.conftest import ADMIN, make_worker, service_of
from tests.support.teaching import teach_synthetic

DIM = 16


def _model(per_category: dict[str, int], params: NoveltyParams) -> NoveltyModel:
    rng = np.random.default_rng(0)
    features = {c: rng.normal(size=(n, DIM)) for c, n in per_category.items()}
    ids = {c: [f"{c}-{i}" for i in range(n)] for c, n in per_category.items()}
    return NoveltyModel.fit(features, params, ids=ids)


def test_unchanged_categories_keep_their_blocks() -> None:
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 3, "b": 6}, params)
    stored = {"a": ["a-0", "a-1", "a-2"], "b": [f"b-{i}" for i in range(8)]}  # b: 2 more
    assert set(_kept_blocks(model, params, stored, changed=set())) == {"a", "b"}
    assert set(_kept_blocks(model, params, stored, changed={"a"})) == {"b"}


def test_a_forgotten_or_missing_example_drops_the_block() -> None:
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 3, "b": 3}, params)
    stored = {"a": ["a-0", "a-2"], "b": ["b-0", "b-1", "b-2"]}  # a-1 was forgotten
    assert set(_kept_blocks(model, params, stored, changed=set())) == {"b"}
    assert set(_kept_blocks(model, params, {"b": stored["b"]}, changed=set())) == {"b"}


def test_a_block_smaller_than_a_fresh_draw_is_drawn_again() -> None:
    # More examples stored than the block holds while the bank has room (a rollback to a
    # version from before they were learned): the new bank takes them in.
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 2, "b": 2}, params)
    stored = {"a": ["a-0", "a-1", "a-9"], "b": ["b-0", "b-1"]}
    assert set(_kept_blocks(model, params, stored, changed=set())) == {"b"}
    smaller = NoveltyParams(bank_per_category=1)  # the setting was lowered: redraw all
    assert _kept_blocks(model, smaller, stored, changed=set()) == {}


def test_another_calibration_rule_or_no_parent_keeps_nothing() -> None:
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 3, "b": 3}, params)
    stored = {"a": ["a-0", "a-1", "a-2"], "b": ["b-0", "b-1", "b-2"]}
    other = NoveltyParams(bank_per_category=4, calibration="leave-one-out")
    assert _kept_blocks(model, other, stored, changed=set()) == {}
    ncm = NoveltyParams(bank_per_category=4, kind="ncm")  # held-out scores are per kind
    assert _kept_blocks(model, ncm, stored, changed=set()) == {}
    assert _kept_blocks(None, params, stored, changed=set()) == {}


def test_the_gate_reads_each_held_out_row_once_per_worker(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Issue 13 (scale): the held-out rows of 1,000 categories were read again every job.
    svc = service_of(client)
    worker = make_worker(client, "cache-test")
    asked: list[list[str]] = []
    real = example_repository.load_rows

    def recording(session: Any, ids: Any) -> Any:
        asked.append(list(ids))
        return real(session, ids)

    monkeypatch.setattr(example_repository, "load_rows", recording)

    def gate_reads() -> list[set[str]]:
        with svc.sessions() as session:
            held = example_repository.held_out_ids(session, svc.backbone.identity, per_category=9)
        every = {i for v in held.values() for i in v}
        return [set(ids) for ids in asked if ids and set(ids) <= every]

    teach_synthetic(client, "ring", 0, n=5)  # the 5th example of a category is held out
    teach_synthetic(client, "box", 1, n=5)
    assert worker.run_once()
    assert len(gate_reads()) == 1 and len(gate_reads()[0]) == 2  # both new rows
    for category, label in enumerate(["cone", "disc"], start=2):
        teach_synthetic(client, label, category, n=5)
        asked.clear()
        assert worker.run_once()
        with svc.sessions() as session:
            held = example_repository.held_out_ids(session, svc.backbone.identity, per_category=9)
        assert gate_reads() == [set(held[label])], label  # only the new category's row
    cached = worker._held_out()
    assert sorted(cached) == ["box", "cone", "disc", "ring"]
    with svc.sessions() as session:
        rows = example_repository.held_out_features(session, svc.backbone.identity, per_category=9)
    for name, features in rows.items():
        assert (cached[name] == features).all()
    gone = held["box"][0]
    assert client.delete(f"/v1/examples/{gone}", headers=ADMIN).status_code == 202
    assert sorted(worker._held_out()) == ["cone", "disc", "ring"]  # a forgotten row leaves
    assert gone not in worker._held_rows


def test_the_next_job_learns_on_from_the_version_just_written_without_reading_it(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = service_of(client)
    worker = make_worker(client, "cache-test")
    teach_synthetic(client, "ring", 0)
    teach_synthetic(client, "box", 1)
    assert worker.run_once()
    reads: list[int] = []
    real = model_repository.get_version

    def recording(session: Any, version: int, **kwargs: Any) -> Any:
        if threading.current_thread() is threading.main_thread():  # the worker's, not the API's
            reads.append(version)
        return real(session, version, **kwargs)

    monkeypatch.setattr(model_repository, "get_version", recording)
    teach_synthetic(client, "cone", 2)
    assert worker.run_once()
    assert reads == []  # the head and novelty model came from memory
    svc.registry.refresh()
    current = svc.registry.current
    assert current is not None and sorted(current.head.categories) == ["box", "cone", "ring"]
    assert current.novelty is not None and sorted(current.novelty.categories) == [
        "box",
        "cone",
        "ring",
    ]
    # another worker (nothing in memory) reads the active version from the database
    other = make_worker(client, "fresh")
    teach_synthetic(client, "disc", 3)
    reads.clear()  # the refresh above read it too
    assert other.run_once()
    assert reads == [current.version]
