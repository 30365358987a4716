"""Measurement: static int8 per-view features with 8-bit and with 7-bit
(``reduce_range``) weights, on this CPU, against fp32.

On x86 CPUs without VNNI ONNX Runtime's int8 convolutions sum pairs of uint8 x int8 products in
saturating 16 bits; 7-bit weights keep those sums in range
(``models.backbone.runtimes.int8_reduce_range``).
Both variants are calibrated as ``den3d serve`` calibrates them (rendered shapes); the 8-bit one
is built by switching ``int8_reduce_range`` off for its build. Prints, per variant, top-1
agreement of a fp32-fitted nearest-class-mean probe with fp32's answers (COIL-100: one training
triplet per object at angle 0, 12 test triplets per object), the top-1 of that probe and of one
re-fitted on the variant's own features, the lowest / 1st-percentile / mean cosine of a test
triplet's features to fp32's, and interleaved median ``embed_triplets`` latency at batch 1 and 8
beside the bench yardstick (stacked fp32). The weight range chosen here is the one this CPU's
kernel class gets (``cpu_int8_kernels``); on a VNNI CPU both variants are measured all the same.

    .venv/bin/python docs/bench/int8_weight_range.py [REPEATS] [coil-100|coil-20]

COIL-20 is the project's dev set (12 training and 12 other triplets per object there, as in
``per_view_runtimes.py``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

import models.backbone.runtimes as backbone_module
from models.backbone import Backbone, build_backbone, cpu_int8_kernels
from models.views import ViewTriplet
from tooling.bench.common import coil20_views

sys.path.insert(0, str(Path(__file__).parent))
from per_view_runtimes import FUSION, ROOT, report_agreement, time_interleaved, triplets

RUNTIME = "onnxruntime-int8-static"


def build_int8(reduce_range: bool) -> Backbone:
    real = backbone_module.int8_reduce_range
    backbone_module.int8_reduce_range = lambda kernels: reduce_range
    try:
        return build_backbone(runtime=RUNTIME, fusion=FUSION)
    finally:
        backbone_module.int8_reduce_range = real


def main(repeats: int, dataset: str) -> None:
    torch.set_num_threads(2)
    print(f"load average before: {os.getloadavg()}; int8 kernels of this CPU: {cpu_int8_kernels()}")
    train, train_y = triplets(dataset, "train")
    test, test_y = triplets(dataset, "test")
    configs: dict[str, Backbone] = {
        "fp32": build_backbone(runtime="onnxruntime", fusion=FUSION),
        "int8, 8-bit weights": build_int8(False),
        "int8, 7-bit weights (reduce_range)": build_int8(True),
    }
    print(f"{dataset}: {len(test)} test triplets, {len(set(test_y))} objects")
    report_agreement(configs, (train, train_y), (test, test_y))
    yardstick = build_backbone(runtime="onnxruntime", fusion="stacked")
    grey = [ViewTriplet.from_images(coil20_views(ROOT, o, 12)) for o in range(1, 9)]
    timed = {"yardstick: stacked fp32": (yardstick, grey)}
    timed.update({name: (bb, test[:8]) for name, bb in configs.items()})
    time_interleaved(timed, repeats)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main(
        int(sys.argv[1]) if len(sys.argv) > 1 else 20,
        sys.argv[2] if len(sys.argv) > 2 else "coil-100",
    )
