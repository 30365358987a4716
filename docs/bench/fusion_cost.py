"""Scratch timing (issue 18): backbone cost per triplet, stacked vs per-view, ORT fp32/int8.

Interleaved calls (every configuration takes turns), median ms per call of
``Backbone.embed_triplets`` on COIL-100 colour triplets, batch 1 and batch 8 triplets, torch /
ONNX Runtime threads = 2. Static int8 is calibrated on 32 training triplets (angle 0).

    .venv/bin/python docs/bench/fusion_cost.py [REPEATS]
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch

from models.backbone import Backbone, build_backbone
from models.fusion import ViewFusion
from models.views import ViewTriplet

ROOT = Path("../shared/datasets/coil-100")


def triplet_files(obj: int, angle: int) -> list[bytes]:
    return [(ROOT / f"obj{obj}__{(angle + d) % 360}.png").read_bytes() for d in (0, 120, 240)]


def main(repeats: int) -> None:
    torch.set_num_threads(2)
    triplets = [ViewTriplet.from_images(triplet_files(o, 60), colour=True) for o in range(1, 9)]
    calib = [ViewTriplet.from_images(triplet_files(o, 0), colour=True) for o in range(1, 33)]
    configs: dict[tuple[str, str], Backbone] = {}
    for fusion in ("stacked", "per-view-max-colour"):
        views = ViewFusion(fusion).batch(calib)
        flat = views.reshape(-1, *views.shape[2:])
        for runtime in ("onnxruntime", "onnxruntime-int8-static"):
            configs[(fusion, runtime)] = build_backbone(
                runtime=runtime, fusion=fusion, calibration=flat
            )
    for n in (1, 8):
        batch = triplets[:n]
        times: dict[tuple[str, str], list[float]] = {k: [] for k in configs}
        for bb in configs.values():
            bb.embed_triplets(batch)
        for _ in range(repeats):
            for key, bb in configs.items():
                t0 = time.perf_counter()
                bb.embed_triplets(batch)
                times[key].append((time.perf_counter() - t0) * 1000)
        base = statistics.median(times[("stacked", "onnxruntime")])
        for (fusion, runtime), t in times.items():
            m = statistics.median(t)
            print(
                f"batch {n}: {fusion:22s} {runtime:25s} {m:8.2f} ms/call "
                f"{m / n:7.2f} ms/triplet {m / base:5.2f}x stacked fp32"
            )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 30)
