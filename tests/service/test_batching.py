"""Micro-batching of concurrent recognize requests: same answers, shared calls, isolated errors."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from models.backbone import Backbone, build_backbone
from models.views import ViewTriplet, stack_tensors
from service.runtime.batching import MicroBatcher
from service.runtime.core import RecognitionResult
from tests.conftest import coil20_triplet
from tests.service.conftest import TEACH, multipart, run_worker, service_of

SIDE = 32
T = TypeVar("T")


def views(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, SIDE, SIDE, generator=gen) * 2 - 1


class Recorder:
    """A stand-in backbone: row means, a fixed cost per call, and a log of call sizes."""

    def __init__(self, cost_s: float = 0.02) -> None:
        self.cost_s = cost_s
        self.calls: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        if torch.isnan(batch).any():
            raise ValueError("NaN in the views")
        with self.lock:
            self.calls.append(int(batch.shape[0]))
        time.sleep(self.cost_s)
        return batch.mean(dim=(2, 3)).numpy().astype(np.float32)


@pytest.fixture
def batcher_factory() -> Iterator[Callable[..., MicroBatcher]]:
    made: list[MicroBatcher] = []

    def make(fn: Callable[[torch.Tensor], np.ndarray], **kw: float) -> MicroBatcher:
        b = MicroBatcher(
            fn, max_size=int(kw.get("max_size", 8)), max_wait_ms=kw.get("max_wait_ms", 20.0)
        )
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def concurrently(fn: Callable[[int], T], n: int) -> list[T | Exception]:
    """Run fn(0..n-1) in n threads released together; results in order (exceptions returned)."""
    barrier = threading.Barrier(n)

    def call(i: int) -> T | Exception:
        barrier.wait(timeout=10)
        try:
            return fn(i)
        except Exception as exc:
            return exc

    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(call, range(n), timeout=60))


def test_concurrent_calls_share_backbone_calls_and_get_their_own_rows(
    batcher_factory: Callable[..., MicroBatcher],
) -> None:
    fake = Recorder()
    batcher = batcher_factory(fake, max_size=8, max_wait_ms=50)
    inputs = [views(1 + i % 2, seed=i) for i in range(8)]  # 1- and 2-triplet requests
    results = concurrently(lambda i: batcher.embed(inputs[i]), 8)
    for x, result in zip(inputs, results, strict=True):
        assert isinstance(result, tuple), result
        features, stats = result
        np.testing.assert_array_equal(features, x.mean(dim=(2, 3)).numpy())
        assert stats.batch_size >= x.shape[0] and stats.embed_ms > 0 and stats.queue_ms >= 0
    assert sum(fake.calls) == sum(x.shape[0] for x in inputs)
    assert len(fake.calls) < 8  # shared calls, not one per request
    assert max(fake.calls) <= 8  # a batch never exceeds max_size triplets


def test_real_backbone_gives_the_same_features_batched_and_alone(
    backbone: Backbone, coil20: Path, batcher_factory: Callable[..., MicroBatcher]
) -> None:
    triplets = [
        stack_tensors([ViewTriplet.from_images(coil20_triplet(coil20, obj, 12))])
        for obj in range(1, 9)
    ]
    alone = [backbone.embed(t) for t in triplets]
    batcher = batcher_factory(backbone.embed, max_size=8, max_wait_ms=200)
    results = concurrently(lambda i: batcher.embed(triplets[i]), 8)
    sizes = []
    for ref, result in zip(alone, results, strict=True):
        assert isinstance(result, tuple), result
        np.testing.assert_allclose(result[0], ref, rtol=1e-4, atol=1e-5)
        sizes.append(result[1].batch_size)
    assert max(sizes) > 1  # they really were embedded together


def test_per_view_fusion_batches_three_views_per_triplet(
    coil20: Path, batcher_factory: Callable[..., MicroBatcher]
) -> None:
    """A per-view fusion's (n, 3, 3, S, S) requests share one backbone call of 3 x (triplets)
    views and each caller gets its own pooled rows, equal to embedding it alone."""
    bb = build_backbone(image_size=128, num_threads=1, fusion="per-view-max-colour")
    fusion = bb.fusion
    triplets = [
        ViewTriplet.from_images(coil20_triplet(coil20, obj, 12), colour=True) for obj in range(1, 7)
    ]
    alone = [bb.embed_triplets([t]) for t in triplets]
    calls: list[int] = []

    def counting(batch: torch.Tensor) -> np.ndarray:
        calls.append(int(batch.shape[0]) * int(batch.shape[1]))  # backbone inputs this call
        return bb.embed_fused(batch)

    batcher = batcher_factory(counting, max_size=8, max_wait_ms=200)
    results = concurrently(lambda i: batcher.embed(fusion.batch([triplets[i]])), 6)
    for ref, result in zip(alone, results, strict=True):
        assert isinstance(result, tuple), result
        assert result[0].shape == (1, 1280)
        np.testing.assert_allclose(result[0], ref, rtol=1e-4, atol=1e-5)
    assert sum(calls) == 6 * 3 and max(calls) > 3  # several triplets' views in one call


def test_one_bad_request_fails_alone(batcher_factory: Callable[..., MicroBatcher]) -> None:
    fake = Recorder()
    batcher = batcher_factory(fake, max_size=8, max_wait_ms=50)
    inputs = [views(1, seed=i) for i in range(6)]
    inputs[3] = torch.full((1, 3, SIDE, SIDE), float("nan"))
    results = concurrently(lambda i: batcher.embed(inputs[i]), 6)
    assert isinstance(results[3], ValueError) and "NaN" in str(results[3])
    for i, result in enumerate(results):
        if i != 3:
            assert isinstance(result, tuple), result
            np.testing.assert_array_equal(result[0], inputs[i].mean(dim=(2, 3)).numpy())
    # The batcher keeps working after the failure.
    features, _ = batcher.embed(inputs[0])
    np.testing.assert_array_equal(features, inputs[0].mean(dim=(2, 3)).numpy())


def test_a_lone_client_does_not_wait_for_company(
    batcher_factory: Callable[..., MicroBatcher],
) -> None:
    batcher = batcher_factory(Recorder(cost_s=0.0), max_size=8, max_wait_ms=500)
    batcher.embed(views(1, 0))
    t0 = time.perf_counter()
    for i in range(5):
        _, stats = batcher.embed(views(1, i))
        assert stats.batch_size == 1
    # Five sequential calls; waiting for company would cost 5 x 500 ms.
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("size", [0, 1])
def test_size_0_or_1_disables_batching(size: int) -> None:
    fake = Recorder(cost_s=0.0)
    batcher = MicroBatcher(fake, max_size=size, max_wait_ms=50)
    assert not batcher.enabled and batcher._thread is None
    features, stats = batcher.embed(views(2, 0))
    assert features.shape == (2, 3) and stats.batch_size == 2 and fake.calls == [2]
    batcher.close()


def test_close_finishes_queued_work_and_later_calls_run_inline() -> None:
    fake = Recorder(cost_s=0.05)
    batcher = MicroBatcher(fake, max_size=4, max_wait_ms=5)
    inputs = [views(1, seed=i) for i in range(12)]
    done: list[tuple[np.ndarray, object]] = []
    with ThreadPoolExecutor(12) as pool:
        futures = [pool.submit(batcher.embed, x) for x in inputs]
        time.sleep(0.02)
        closer = threading.Thread(target=batcher.close)
        closer.start()
        for f in futures:
            done.append(f.result(timeout=30))  # no caller is left hanging
        closer.join(timeout=30)
    assert not closer.is_alive()
    assert batcher._thread is not None and not batcher._thread.is_alive()
    for x, result in zip(inputs, done, strict=True):
        assert isinstance(result, tuple)
        np.testing.assert_array_equal(result[0], x.mean(dim=(2, 3)).numpy())
    features, _ = batcher.embed(inputs[0])  # after close: inline, still correct
    np.testing.assert_array_equal(features, inputs[0].mean(dim=(2, 3)).numpy())
    batcher.close()  # idempotent


def test_service_recognize_answers_the_same_batched_and_unbatched(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    batched = make_client(batch_max_size=8, batch_max_wait_ms=200)
    for obj in (1, 2, 3):
        for start in (0, 4, 8):
            r = batched.post(
                "/v1/teach",
                data={"label": f"obj{obj}"},
                files=multipart(coil20_triplet(coil20, obj, start)),
                headers=TEACH,
            )
            assert r.status_code == 202, r.text
    run_worker(batched)
    unbatched = make_client(batch_max_size=0)
    unbatched_svc = service_of(unbatched)
    unbatched_svc.registry.refresh()
    svc = service_of(batched)
    triplets = [
        svc.triplet_from_images(coil20_triplet(coil20, 1 + i % 3, 12 + i)) for i in range(8)
    ]
    results = concurrently(lambda i: svc.recognize(triplets[i], top_k=3), 8)
    sizes = []
    for triplet, result in zip(triplets, results, strict=True):
        alone = unbatched_svc.recognize(triplet, top_k=3)
        assert isinstance(result, RecognitionResult), result
        assert result.label == alone.label
        assert result.confidence == pytest.approx(alone.confidence, abs=1e-4)
        assert [s.label for s in result.top_k] == [s.label for s in alone.top_k]
        assert alone.timings_ms["batch_size"] == 1
        sizes.append(result.timings_ms["batch_size"])
    assert max(sizes) > 1


def test_decode_and_embed_run_off_the_event_loop(
    make_client: Callable[..., TestClient], coil20: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    for obj in (1, 2):
        r = client.post(
            "/v1/teach",
            data={"label": f"obj{obj}"},
            files=multipart(coil20_triplet(coil20, obj, 0)),
            headers=TEACH,
        )
        assert r.status_code == 202, r.text
    run_worker(client)
    svc = service_of(client)
    on_loop: list[bool] = []

    def running_loop() -> bool:
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return False
        return True

    decode, embed = svc.triplet_from_images, svc.batcher.embed

    def checked_decode(images: list[bytes]) -> ViewTriplet:
        on_loop.append(running_loop())
        return decode(images)

    def checked_embed(views: torch.Tensor) -> Any:
        on_loop.append(running_loop())
        return embed(views)

    monkeypatch.setattr(svc, "triplet_from_images", checked_decode)
    monkeypatch.setattr(svc.batcher, "embed", checked_embed)
    backbone_before = svc.backbone
    for start in (12, 13):
        r = client.post(
            "/v1/recognize", files=multipart(coil20_triplet(coil20, 1, start)), headers=TEACH
        )
        assert r.status_code == 200, r.text
    assert on_loop == [False] * 4  # decode + embed per request, both in the threadpool
    assert svc.backbone is backbone_before  # loaded once, never per request
