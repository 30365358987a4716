"""The micro-batcher runs a lone request inline; concurrent ones still share batches."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from service.runtime.batching import MicroBatcher

SIDE = 8


def views(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, SIDE, SIDE, generator=gen) * 2 - 1


class ThreadRecorder:
    """Row means; records which thread ran each call, its size, and overlapping calls."""

    def __init__(self, cost_s: float) -> None:
        self.cost_s = cost_s
        self.calls: list[tuple[str, int]] = []
        self.lock = threading.Lock()
        self.running = 0
        self.most_at_once = 0

    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        with self.lock:
            self.calls.append((threading.current_thread().name, int(batch.shape[0])))
            self.running += 1
            self.most_at_once = max(self.most_at_once, self.running)
        time.sleep(self.cost_s)
        with self.lock:
            self.running -= 1
        return batch.mean(dim=(2, 3)).numpy().astype(np.float32)


def test_a_lone_caller_runs_its_call_in_its_own_thread() -> None:
    fake = ThreadRecorder(cost_s=0.0)
    batcher = MicroBatcher(fake, max_size=8, max_wait_ms=50)
    for i in range(3):
        features, stats = batcher.embed(views(1, i))
        assert stats.batch_size == 1 and stats.queue_ms == 0 and features.shape == (1, 3)
    assert [name for name, _ in fake.calls] == [threading.current_thread().name] * 3
    batcher.close()


def test_requests_arriving_during_an_inline_call_are_batched_after_it_never_beside_it() -> None:
    fake = ThreadRecorder(cost_s=0.05)
    batcher = MicroBatcher(fake, max_size=8, max_wait_ms=20)
    inputs = [views(1, seed=i) for i in range(8)]
    with ThreadPoolExecutor(8, thread_name_prefix="caller") as pool:
        first = pool.submit(batcher.embed, inputs[0])  # finds the batcher idle: inline
        time.sleep(0.015)  # the others arrive while it runs ...
        rest = [pool.submit(batcher.embed, x) for x in inputs[1:]]
        results = [first.result(timeout=10)] + [f.result(timeout=10) for f in rest]
    for x, (features, _) in zip(inputs, results, strict=True):
        np.testing.assert_array_equal(features, x.mean(dim=(2, 3)).numpy())
    assert fake.calls[0] == ("caller_0", 1), fake.calls
    # ... queue for the batching thread, which runs them together once the inline call ends.
    assert fake.calls[1:] == [("den3d-micro-batcher", 7)], fake.calls
    assert fake.most_at_once == 1  # never two backbone calls at once
    batcher.close()


def test_many_callers_many_rounds_all_answered_correctly_one_call_at_a_time() -> None:
    fake = ThreadRecorder(cost_s=0.001)
    batcher = MicroBatcher(fake, max_size=4, max_wait_ms=2)
    inputs = [views(1 + i % 3, seed=i) for i in range(160)]

    def call(i: int) -> bool:
        features, _ = batcher.embed(inputs[i])
        return bool(np.array_equal(features, inputs[i].mean(dim=(2, 3)).numpy()))

    with ThreadPoolExecutor(16) as pool:
        assert all(pool.map(call, range(len(inputs)), timeout=60))
    assert sum(n for _, n in fake.calls) == sum(int(x.shape[0]) for x in inputs)
    assert max(n for _, n in fake.calls) <= 4
    assert fake.most_at_once == 1
    batcher.close()


def test_an_inline_call_that_fails_raises_to_its_caller_and_frees_the_batcher() -> None:
    calls = {"n": 0}

    def flaky(batch: torch.Tensor) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] == 1:
            raise ValueError("bad views")
        return batch.mean(dim=(2, 3)).numpy()

    batcher = MicroBatcher(flaky, max_size=8, max_wait_ms=5)
    try:
        batcher.embed(views(1, 0))
    except ValueError as exc:
        assert "bad views" in str(exc)
    else:
        raise AssertionError("the inline call's error was swallowed")
    features, _ = batcher.embed(views(1, 1))  # not left busy
    assert features.shape == (1, 3)
    results = []
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda i: batcher.embed(views(1, i))[0].shape, range(4)))
    assert results == [(1, 3)] * 4
    batcher.close()
