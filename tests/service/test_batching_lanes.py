"""Micro-batcher lanes: side-by-side backbone calls under concurrency, inline when alone."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from service.batching import MicroBatcher

SIDE = 8


def views(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, SIDE, SIDE, generator=gen) * 2 - 1


class Calls:
    """Shared record of every embed call: which function, which thread, how many at once."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.log: list[tuple[str, str, int]] = []
        self.running = 0
        self.most_at_once = 0


def embed_fn(
    name: str, calls: Calls, cost_s: float, fail_on: float | None = None
) -> Callable[[torch.Tensor], np.ndarray]:
    def embed(batch: torch.Tensor) -> np.ndarray:
        with calls.lock:
            calls.log.append((name, threading.current_thread().name, int(batch.shape[0])))
            calls.running += 1
            calls.most_at_once = max(calls.most_at_once, calls.running)
        try:
            time.sleep(cost_s)
            if fail_on is not None and bool((batch == fail_on).any()):
                raise ValueError("bad views")
            return batch.mean(dim=(2, 3)).numpy().astype(np.float32)
        finally:
            with calls.lock:
                calls.running -= 1

    return embed


def test_a_lone_caller_runs_inline_on_the_full_backbone_not_a_lane() -> None:
    calls = Calls()
    lanes = [embed_fn(f"lane{i}", calls, 0.0) for i in range(2)]
    batcher = MicroBatcher(embed_fn("full", calls, 0.0), max_size=8, max_wait_ms=50, lanes=lanes)
    assert batcher.lanes == 2
    for i in range(3):
        features, stats = batcher.embed(views(1, i))
        np.testing.assert_array_equal(features, views(1, i).mean(dim=(2, 3)).numpy())
        assert stats.batch_size == 1 and stats.queue_ms == 0
    assert [(fn, thread) for fn, thread, _ in calls.log] == [
        ("full", threading.current_thread().name)
    ] * 3
    batcher.close()


def test_concurrent_callers_use_both_lanes_side_by_side_and_never_more() -> None:
    calls = Calls()
    lanes = [embed_fn(f"lane{i}", calls, 0.02) for i in range(2)]
    batcher = MicroBatcher(embed_fn("full", calls, 0.02), max_size=4, max_wait_ms=5, lanes=lanes)
    inputs = [views(1 + i % 2, seed=i) for i in range(48)]

    def call(i: int) -> bool:
        features, _ = batcher.embed(inputs[i])
        return bool(np.array_equal(features, inputs[i].mean(dim=(2, 3)).numpy()))

    with ThreadPoolExecutor(8) as pool:
        assert all(pool.map(call, range(len(inputs)), timeout=60))
    batcher.close()
    used = {fn for fn, _, _ in calls.log}
    assert {"lane0", "lane1"} <= used, calls.log  # both lanes did work
    # Each lane's calls ran on that lane's own batching thread.
    for fn, thread, _ in calls.log:
        if fn != "full":
            assert thread == f"den3d-micro-batcher-{fn[-1]}", (fn, thread)
    assert calls.most_at_once == 2  # two calls overlapped, never three
    assert max(n for _, _, n in calls.log) <= 4
    assert sum(n for _, _, n in calls.log) == sum(int(x.shape[0]) for x in inputs)


def test_a_failing_batch_in_a_lane_fails_only_the_faulty_request() -> None:
    calls = Calls()
    poison = 5.0  # outside [-1, 1]: only the faulty request's views hold it
    lanes = [embed_fn(f"lane{i}", calls, 0.01, fail_on=poison) for i in range(2)]
    full = embed_fn("full", calls, 0.01, fail_on=poison)
    batcher = MicroBatcher(full, max_size=8, max_wait_ms=5, lanes=lanes)
    inputs = [views(1, seed=i) for i in range(12)]
    inputs[7] = torch.full((1, 3, SIDE, SIDE), poison)

    def call(i: int) -> str:
        try:
            batcher.embed(inputs[i])
        except ValueError as exc:
            return str(exc)
        return "ok"

    with ThreadPoolExecutor(6) as pool:
        outcomes = list(pool.map(call, range(len(inputs)), timeout=60))
    batcher.close()
    assert outcomes[7] == "bad views"
    assert outcomes[:7] + outcomes[8:] == ["ok"] * 11


def test_close_drains_every_lane_and_later_calls_run_inline() -> None:
    calls = Calls()
    lanes = [embed_fn(f"lane{i}", calls, 0.01) for i in range(3)]
    batcher = MicroBatcher(embed_fn("full", calls, 0.01), max_size=8, max_wait_ms=5, lanes=lanes)
    with ThreadPoolExecutor(6) as pool:
        futures = [pool.submit(batcher.embed, views(1, i)) for i in range(18)]
        time.sleep(0.005)
        batcher.close()
        assert all(f.result(timeout=10)[0].shape == (1, 3) for f in futures)
    assert not any(t.is_alive() for t in threading.enumerate() if t.name.startswith("den3d-micro"))
    features, stats = batcher.embed(views(1, 99))
    assert features.shape == (1, 3) and stats.queue_ms == 0


def test_the_service_asks_for_lanes_only_when_configured() -> None:
    from models.backbone import build_backbone
    from service.core import backbone_lanes
    from service.settings import Settings

    threads = torch.get_num_threads()
    try:
        bb = build_backbone(image_size=128, runtime="onnxruntime", num_threads=1)
        assert backbone_lanes(bb, Settings()) == []  # default: one call at a time, as before
        assert len(backbone_lanes(bb, Settings(backbone_lanes=3))) == 3
        no_batching = Settings(backbone_lanes=3, batch_max_size=1)
        assert backbone_lanes(bb, no_batching) == []
        eager = build_backbone(image_size=128, runtime="eager", num_threads=1)
        assert backbone_lanes(eager, Settings(backbone_lanes=2)) == []  # torch: one pool
    finally:
        torch.set_num_threads(threads)
