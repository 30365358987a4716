"""Measurement: which cheaper runtime is an option for per-view fusion?

COIL-20 or COIL-100, ``per-view-max-colour`` (the service default), ONNX Runtime fp32 vs
the given runtimes (default: static int8, OpenVINO fp32 and OpenVINO bfloat16), 2 threads:
top-1 agreement of a nearest-class-mean probe fitted on *fp32* train
features (12 triplets per object on COIL-20; on COIL-100 one, angle 0, which leaves many
test triplets near a decision boundary, so agreement is a sensitive test) applied to each
runtime's test features (12 other viewpoints per object), plus the lowest cosine similarity
of a runtime's test features to fp32's, as ``den3d bench backbone`` does for the stacked fusion;
the accuracy of a probe re-fitted on the runtime's own features; and interleaved median latency
of ``embed_triplets`` at batch 1 and 8, next to the bench yardstick (stacked fp32) measured in
the same loop.

Static int8 is built twice: as ``den3d serve`` builds it (``DEN3D_BACKBONE_RUNTIME=
onnxruntime-int8-static``: calibrated on rendered synthetic shapes) and calibrated on the
views of 32 train triplets.

    .venv/bin/python docs/bench/per_view_runtimes.py [REPEATS] [coil-20|coil-100] [RUNTIME,..]
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from models.backbone import Backbone, build_backbone
from models.fusion import ViewFusion
from models.views import ViewTriplet
from tooling.bench.backbone import _unit, ncm_fit, ncm_predict
from tooling.bench.common import coil20_views

DATASETS = Path("../shared/datasets")
ROOT = DATASETS / "coil-20"
FUSION = "per-view-max-colour"


def coil100_views(obj: int, angle: int) -> list[bytes]:
    """COIL-100 ``obj{obj}__{angle}``, +120 and +240 degrees (5-degree steps)."""
    root = DATASETS / "coil-100"
    return [(root / f"obj{obj}__{(angle + d) % 360}.png").read_bytes() for d in (0, 120, 240)]


def triplets(dataset: str, split: str) -> tuple[list[ViewTriplet], np.ndarray]:
    """(train or test triplets, labels): COIL-20 starts 0-11 / 12-23; COIL-100 angle 0 /
    angles 5, 15, .. 115."""
    out, labels = [], []
    if dataset == "coil-20":
        starts = range(0, 12) if split == "train" else range(12, 24)
        for obj in range(1, 21):
            for start in starts:
                views = coil20_views(ROOT, obj, start)
                out.append(ViewTriplet.from_images(views, colour=True))
                labels.append(obj)
    else:
        angles = range(0, 1) if split == "train" else range(5, 120, 10)
        for obj in range(1, 101):
            for angle in angles:
                out.append(ViewTriplet.from_images(coil100_views(obj, angle), colour=True))
                labels.append(obj)
    return out, np.array(labels)


def main(repeats: int, dataset: str, runtimes: list[str]) -> None:
    torch.set_num_threads(2)
    print(f"load average before: {os.getloadavg()}")
    train, train_y = triplets(dataset, "train")
    test, test_y = triplets(dataset, "test")
    views = ViewFusion(FUSION).batch(train[::8][:32])
    flat = views.reshape(-1, *views.shape[2:])
    configs: dict[str, Backbone] = {
        "fp32 (default)": build_backbone(runtime="onnxruntime", fusion=FUSION)
    }
    for runtime in runtimes:
        served = "int8-static, as served (calibrated on rendered shapes)"
        configs[served if runtime == "onnxruntime-int8-static" else runtime] = build_backbone(
            runtime=runtime, fusion=FUSION
        )
        if runtime == "onnxruntime-int8-static":
            configs["int8-static, calibrated on 32 train triplets"] = build_backbone(
                runtime=runtime, fusion=FUSION, calibration=flat
            )
    print(f"{dataset}: {len(test)} test triplets, {len(set(test_y))} objects")
    report_agreement(configs, (train, train_y), (test, test_y))
    yardstick = build_backbone(runtime="onnxruntime", fusion="stacked")
    grey = [ViewTriplet.from_images(coil20_views(ROOT, o, 12)) for o in range(1, 9)]
    timed: dict[str, tuple[Backbone, list[ViewTriplet]]] = {
        "yardstick: stacked fp32": (yardstick, grey),
        **{name: (bb, test[:8]) for name, bb in configs.items()},
    }
    time_interleaved(timed, repeats)
    print(f"load average after: {os.getloadavg()}")


def report_agreement(
    configs: dict[str, Backbone],
    train: tuple[list[ViewTriplet], np.ndarray],
    test: tuple[list[ViewTriplet], np.ndarray],
) -> None:
    """Per configuration: top-1 agreement of an NCM probe fitted on the first (reference)
    configuration's train features with the reference's test answers, that probe's top-1, the
    top-1 of a probe re-fitted on the configuration's own features, and the lowest, 1st
    percentile and mean cosine of a test triplet's features to the reference's."""
    feats = {
        name: (bb.embed_triplets(train[0]), bb.embed_triplets(test[0]))
        for name, bb in configs.items()
    }
    ref_train, ref_test = next(iter(feats.values()))
    probe = ncm_fit(ref_train, train[1])
    ref_pred = ncm_predict(probe, ref_test)
    for name, (f_train, f_test) in feats.items():
        pred = ncm_predict(probe, f_test)
        own = ncm_predict(ncm_fit(f_train, train[1]), f_test)
        cos = np.sum(_unit(f_test) * _unit(ref_test), axis=1)
        print(
            f"{name:46s} agree {100 * np.mean(pred == ref_pred):6.2f} %  top-1 (fp32 probe) "
            f"{100 * np.mean(pred == test[1]):6.2f} %  top-1 (own probe) "
            f"{100 * np.mean(own == test[1]):6.2f} %  cosine to fp32: min {cos.min():.4f} "
            f"p1 {np.percentile(cos, 1):.4f} mean {cos.mean():.4f}"
        )


def time_interleaved(timed: dict[str, tuple[Backbone, list[ViewTriplet]]], repeats: int) -> None:
    """Median ``embed_triplets`` latency at batch 1 and 8, the configurations interleaved, each
    beside the first entry (the yardstick) measured in the same loop."""
    for n in (1, 8):
        times: dict[str, list[float]] = {k: [] for k in timed}
        for bb, batch in timed.values():
            bb.embed_triplets(batch[:n])
        for _ in range(repeats):
            for key, (bb, batch) in timed.items():
                t0 = time.perf_counter()
                bb.embed_triplets(batch[:n])
                times[key].append((time.perf_counter() - t0) * 1000)
        base = statistics.median(next(iter(times.values())))
        for key, t in times.items():
            m = statistics.median(t)
            print(f"batch {n}: {key:46s} {m:8.2f} ms/call {m / base:5.2f}x yardstick")


if __name__ == "__main__":
    main(
        int(sys.argv[1]) if len(sys.argv) > 1 else 20,
        sys.argv[2] if len(sys.argv) > 2 else "coil-20",
        (
            sys.argv[3] if len(sys.argv) > 3 else "onnxruntime-int8-static,openvino,openvino-bf16"
        ).split(","),
    )
