"""The micro-batcher has no thread of its own: callers lead batches in turn."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from service.batching import MicroBatcher

SIDE = 8


def views(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, SIDE, SIDE, generator=gen) * 2 - 1


class ThreadRecorder:
    """Row means; records which thread ran each call and its size."""

    def __init__(self, cost_s: float) -> None:
        self.cost_s = cost_s
        self.calls: list[tuple[str, int]] = []
        self.lock = threading.Lock()

    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        with self.lock:
            self.calls.append((threading.current_thread().name, int(batch.shape[0])))
        time.sleep(self.cost_s)
        return batch.mean(dim=(2, 3)).numpy().astype(np.float32)


def test_a_lone_caller_runs_its_batch_in_its_own_thread() -> None:
    fake = ThreadRecorder(cost_s=0.0)
    batcher = MicroBatcher(fake, max_size=8, max_wait_ms=50)
    before = threading.active_count()
    for i in range(3):
        features, stats = batcher.embed(views(1, i))
        assert stats.batch_size == 1 and features.shape == (1, 3)
    assert [name for name, _ in fake.calls] == [threading.current_thread().name] * 3
    assert threading.active_count() == before  # no batching thread was started
    batcher.close()


def test_batches_run_in_the_callers_threads_and_fill_up() -> None:
    fake = ThreadRecorder(cost_s=0.03)
    batcher = MicroBatcher(fake, max_size=8, max_wait_ms=20)
    inputs = [views(1, seed=i) for i in range(9)]
    with ThreadPoolExecutor(9, thread_name_prefix="caller") as pool:
        first = pool.submit(batcher.embed, inputs[0])  # leads a batch of one
        time.sleep(0.01)  # the others arrive while it runs ...
        rest = [pool.submit(batcher.embed, x) for x in inputs[1:]]
        results = [first.result(timeout=10)] + [f.result(timeout=10) for f in rest]
    for x, (features, _) in zip(inputs, results, strict=True):
        np.testing.assert_array_equal(features, x.mean(dim=(2, 3)).numpy())
    assert all(name.startswith("caller") for name, _ in fake.calls), fake.calls
    # ... and are taken together as the next batch, led by one of them.
    assert [n for _, n in fake.calls] == [1, 8], fake.calls
    assert batcher.idle
    batcher.close()


def test_many_callers_many_rounds_all_answered_correctly() -> None:
    fake = ThreadRecorder(cost_s=0.001)
    batcher = MicroBatcher(fake, max_size=4, max_wait_ms=2)
    inputs = [views(1 + i % 3, seed=i) for i in range(160)]

    def call(i: int) -> bool:
        features, stats = batcher.embed(inputs[i])
        assert stats.batch_size <= 4 + 2  # a 3-row request may lead a batch alone
        return bool(np.array_equal(features, inputs[i].mean(dim=(2, 3)).numpy()))

    with ThreadPoolExecutor(16) as pool:
        assert all(pool.map(call, range(len(inputs)), timeout=60))
    assert sum(n for _, n in fake.calls) == sum(int(x.shape[0]) for x in inputs)
    assert max(n for _, n in fake.calls) <= 4
    assert batcher.idle
    batcher.close()


def test_a_batch_that_dies_answers_every_caller() -> None:
    """Not an Exception (that is retried request by request): the callers still get an error
    rather than waiting forever, and the batcher keeps working."""

    class Stop(BaseException):
        pass

    calls = {"n": 0}

    def flaky(batch: torch.Tensor) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] == 2:
            raise Stop
        time.sleep(0.03)
        return batch.mean(dim=(2, 3)).numpy()

    batcher = MicroBatcher(flaky, max_size=8, max_wait_ms=5)
    outcomes: list[str] = []

    def call(i: int) -> None:
        try:
            batcher.embed(views(1, i))
            outcomes.append("ok")
        except Stop:
            outcomes.append("stop")  # the leader of the dying batch
        except RuntimeError as exc:
            outcomes.append(f"error: {exc}")

    threads = [threading.Thread(target=call, args=(i,)) for i in range(4)]
    threads[0].start()
    time.sleep(0.01)
    for t in threads[1:]:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert not any(t.is_alive() for t in threads)
    assert outcomes.count("ok") == 1 and outcomes.count("stop") == 1
    assert outcomes.count("error: the micro-batch stopped") == 2
    features, _ = batcher.embed(views(1, 9))
    assert features.shape == (1, 3) and batcher.idle
    batcher.close()
