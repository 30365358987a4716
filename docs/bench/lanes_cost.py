"""Scratch timing (issue 14): one two-thread ONNX Runtime call at a time vs two one-thread
calls side by side (the micro-batcher's lanes), views per second on this machine.

The exported EfficientNet-Lite0 (128 px), float32, spin-waiting off as the service runs it;
random inputs of B views, each configuration for 4 s, twice.

    .venv/bin/python docs/bench/lanes_cost.py [B ...]      # default: 3 12 24
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import onnxruntime as ort

from models.backbone import _export_onnx, build_backbone

SECONDS = 4.0


def session(model: bytes, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def side_by_side(sessions: list[ort.InferenceSession], x: np.ndarray) -> float:
    """Views per second with one thread per session calling it back to back."""
    counts = [0] * len(sessions)
    stop = time.perf_counter() + SECONDS

    def loop(i: int) -> None:
        while time.perf_counter() < stop:
            sessions[i].run(None, {"views": x})
            counts[i] += 1

    threads = [threading.Thread(target=loop, args=(i,)) for i in range(len(sessions))]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(counts) * len(x) / (time.perf_counter() - t0)


def main(batches: list[int]) -> None:
    network = build_backbone(runtime="eager", image_size=128).network
    model = _export_onnx(network, 128, "onnxruntime")
    two, lane_a, lane_b = session(model, 2), session(model, 1), session(model, 1)
    for b in batches:
        x = np.random.default_rng(0).uniform(-1, 1, (b, 3, 128, 128)).astype(np.float32)
        for s in (two, lane_a, lane_b):
            s.run(None, {"views": x})
        for _ in range(2):
            one_call = side_by_side([two], x)
            lanes = side_by_side([lane_a, lane_b], x)
            single = side_by_side([lane_a], x)
            print(
                f"B={b}: one 2-thread call at a time {one_call:.0f} views/s | two 1-thread "
                f"lanes {lanes:.0f} ({lanes / one_call:.2f}x) | one 1-thread call {single:.0f}",
                flush=True,
            )


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [3, 12, 24])
