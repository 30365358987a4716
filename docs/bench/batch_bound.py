"""Scratch timing (issue 13): the backbone-only bound of the batch target.

One backbone call embedding 8 triplets against 8 calls of one triplet, with the service's
per-view-max-colour fusion on ONNX Runtime fp32 with 2 threads: 30 interleaved rounds,
medians. ``POST /v1/recognize/batch`` cannot beat this ratio by more than the per-call overhead
it saves.

    .venv/bin/python docs/bench/batch_bound.py
"""

from __future__ import annotations

import statistics
import time

import torch

from models.backbone import build_backbone

ROUNDS = 30


def main() -> None:
    bb = build_backbone(runtime="onnxruntime", num_threads=2, fusion="per-view-max-colour")
    batch = torch.rand(8, 3, 3, 128, 128) * 2 - 1  # 8 triplets of three colour views
    for _ in range(3):  # warm-up
        bb.embed_fused(batch)
        bb.embed_fused(batch[:1])
    one, eight = [], []
    for _ in range(ROUNDS):
        t = time.perf_counter()
        bb.embed_fused(batch)
        eight.append(time.perf_counter() - t)
        t = time.perf_counter()
        for i in range(8):
            bb.embed_fused(batch[i : i + 1])
        one.append(time.perf_counter() - t)
    b, s = statistics.median(eight) * 1000, statistics.median(one) * 1000
    print(f"one call of 8 triplets {b:.1f} ms, 8 calls of 1 triplet {s:.1f} ms, ratio {b / s:.2f}")


if __name__ == "__main__":
    main()
