"""``den3d bench backbone``: the backbone's CPU runtimes side by side (latency, agreement).

Builds EfficientNet-Lite0 once per runtime (:data:`models.backbone.RUNTIMES`) in this process,
embeds the COIL-20 triplets (train starts 0-11, test starts 12-23, 240 + 240) and reports

* build seconds, median latency of ``Backbone.embed`` for batch 1 and batch 8 (ms, and ms per
  triplet), over ``--repeats`` calls after a warm-up, the runtimes taking turns call by call;
* **top-1 agreement with eager**: a nearest-class-mean probe (cosine) fitted on *eager* train
  features classifies each runtime's test features; agreement = share of test triplets given
  the same class as eager features get (an existing head keeps working iff this is ~100 %), and
  that probe's accuracy; plus the largest feature difference and the lowest cosine similarity;
* for feature-changing (int8) runtimes, also the accuracy of a probe re-fitted on their own
  features (what a head re-learned after ``den3d reembed`` could reach).

Static int8 is calibrated on 32 *train* triplets. ``compile`` is opt-in (``--runtimes all``):
inductor compiles for minutes on 2 cores. The torch thread count is ``--threads`` (ONNX Runtime
follows it).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tooling.bench.common import coil20_views, print_table, write_json

DEFAULT_RUNTIMES = (
    "eager",
    "channels-last",
    "torchscript",
    "onnxruntime",
    "onnxruntime-int8-dynamic",
    "onnxruntime-int8-static",
    "openvino",
    "openvino-bf16",
)


def load_coil20(root: Path, objects: int) -> tuple[Any, np.ndarray, Any, np.ndarray]:
    """(train views, train labels, test views, test labels) as stacked tensors."""
    from models.views import ViewTriplet, stack_tensors

    def split(starts: range) -> tuple[Any, np.ndarray]:
        triplets, labels = [], []
        for obj in range(1, objects + 1):
            for start in starts:
                triplets.append(ViewTriplet.from_images(coil20_views(root, obj, start)))
                labels.append(obj)
        return stack_tensors(triplets), np.array(labels)

    train, train_y = split(range(0, 12))
    test, test_y = split(range(12, 24))
    return train, train_y, test, test_y


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def ncm_fit(features: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    classes = np.unique(labels)
    means = np.stack([_unit(features[labels == c]).mean(0) for c in classes])
    return classes, _unit(means)


def ncm_predict(model: tuple[np.ndarray, np.ndarray], features: np.ndarray) -> np.ndarray:
    classes, means = model
    return classes[np.argmax(_unit(features) @ means.T, axis=1)]


def interleaved_latency_ms(backbones: dict[str, Any], batch: Any, repeats: int) -> dict[str, float]:
    """Median ``embed`` ms per runtime, the runtimes taking turns call by call.

    Round-robin rather than one block per runtime: on shared cores the load drifts over
    seconds, and each runtime should see the same drift.
    """
    times: dict[str, list[float]] = {name: [] for name in backbones}
    for bb in backbones.values():
        bb.embed(batch)  # warm this batch shape
    for _ in range(repeats):
        for name, bb in backbones.items():
            t0 = time.perf_counter()
            bb.embed(batch)
            times[name].append((time.perf_counter() - t0) * 1000)
    return {name: round(statistics.median(t), 2) for name, t in times.items()}


def run(args: argparse.Namespace) -> int:
    import torch

    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    runtimes = _checked_runtimes(args.runtimes)
    torch.set_num_threads(args.threads)
    train, train_y, test, test_y = load_coil20(root, args.objects)
    results, backbones = _build_and_compare(runtimes, train, train_y, test, test_y)
    _add_latency(results, backbones, test, args.repeats)
    print()
    _print_results(results)
    eligible = [n for n, r in results.items() if r["top1_agreement_percent"] > 99.5]
    best = min(eligible, key=lambda n: results[n]["batch1_ms"] + results[n]["batch8_ms"] / 8)
    print(f"\nfastest runtime changing < 0.5 points of top-1: {best}")
    write_json(
        args.out,
        {
            "command": " ".join(["den3d", *sys.argv[1:]]),
            "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "threads": args.threads,
            "objects": args.objects,
            "test_triplets": len(test_y),
            "runtimes": results,
            "fastest_within_0_5_points": best,
        },
    )
    if args.out:
        print(f"written to {args.out}")
    return 0


def _checked_runtimes(requested: list[str]) -> list[str]:
    """The runtimes to measure (``all`` expanded), eager, the reference, first if not asked.

    "openvino-bf16" is left out of the default list and of ``all`` on a CPU without bfloat16
    (it cannot be built there); asked for by name, it is kept and its build error explains.
    """
    from models.backbone import RUNTIMES, cpu_computes_bf16

    runtimes = list(RUNTIMES) if requested == ["all"] else requested
    unknown = [r for r in runtimes if r not in RUNTIMES]
    if unknown:
        raise SystemExit(f"unknown runtimes {unknown}; known: {', '.join(RUNTIMES)}, or all")
    implicit = requested in (["all"], list(DEFAULT_RUNTIMES))
    if implicit and not cpu_computes_bf16():
        print("openvino-bf16 left out: OpenVINO is missing or this CPU has no bfloat16")
        runtimes = [r for r in runtimes if r != "openvino-bf16"]
    if "eager" not in runtimes:
        runtimes.insert(0, "eager")  # the reference
    return runtimes


def _build_and_compare(
    runtimes: list[str], train: Any, train_y: np.ndarray, test: Any, test_y: np.ndarray
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Build each runtime, embed train and test, compare with eager: (rows, backbones)."""
    from models.backbone import RUNTIMES, build_backbone

    results: dict[str, dict[str, Any]] = {}
    reference: dict[str, Any] = {}
    backbones: dict[str, Any] = {}
    for name in runtimes:
        t0 = time.perf_counter()
        bb = backbones[name] = build_backbone(runtime=name, batch_size=32, calibration=train[:32])
        build_s = round(time.perf_counter() - t0, 1)
        f_train, f_test = bb.embed(train), bb.embed(test)
        row: dict[str, Any] = {
            "build_s": build_s,
            "changes_identity": RUNTIMES[name].changes_features,
            "identity": bb.identity,
        }
        if name == "eager":
            reference = {"probe": ncm_fit(f_train, train_y), "test": f_test}
            reference["pred"] = ncm_predict(reference["probe"], f_test)
        pred = ncm_predict(reference["probe"], f_test)
        own = ncm_predict(ncm_fit(f_train, train_y), f_test)
        cos = np.sum(_unit(f_test) * _unit(reference["test"]), axis=1)
        row.update(
            top1_agreement_percent=round(100 * float(np.mean(pred == reference["pred"])), 2),
            top1_eager_probe_percent=round(100 * float(np.mean(pred == test_y)), 2),
            top1_own_probe_percent=round(100 * float(np.mean(own == test_y)), 2),
            max_abs_diff=float(np.abs(f_test - reference["test"]).max()),
            min_cosine=round(float(cos.min()), 6),
        )
        results[name] = row
        print(
            f"{name}: built in {build_s} s, agreement {row['top1_agreement_percent']} %", flush=True
        )
    return results, backbones


def _add_latency(
    results: dict[str, dict[str, Any]], backbones: dict[str, Any], test: Any, repeats: int
) -> None:
    """Batch-1 and batch-8 median latencies into each runtime's row."""
    batch1, batch8 = test[:1], test[:8]
    one = interleaved_latency_ms(backbones, batch1, repeats)
    eight = interleaved_latency_ms(backbones, batch8, max(3, repeats // 4))
    for name, row in results.items():
        row.update(
            batch1_ms=one[name],
            batch8_ms=eight[name],
            batch8_ms_per_triplet=round(eight[name] / 8, 2),
        )


def _print_results(results: dict[str, dict[str, Any]]) -> None:
    eager_ms = results["eager"]["batch1_ms"]
    print_table(
        [
            "runtime",
            "build s",
            "batch 1 ms",
            "batch 8 ms",
            "ms/triplet @8",
            "vs eager @1",
            "agree %",
            "top-1 % (eager probe)",
            "top-1 % (own probe)",
            "max |diff|",
            "new identity",
        ],
        [
            [
                n,
                r["build_s"],
                r["batch1_ms"],
                r["batch8_ms"],
                r["batch8_ms_per_triplet"],
                f"{eager_ms / r['batch1_ms']:.2f}x",
                r["top1_agreement_percent"],
                r["top1_eager_probe_percent"],
                r["top1_own_probe_percent"],
                f"{r['max_abs_diff']:.2g}",
                "yes" if r["changes_identity"] else "no",
            ]
            for n, r in results.items()
        ],
    )


def _runtimes(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-20", help="COIL-20 folder")
    p.add_argument(
        "--runtimes",
        type=_runtimes,
        default=list(DEFAULT_RUNTIMES),
        help="comma-separated (default: all but compile), or 'all'",
    )
    p.add_argument("--objects", type=int, default=20, help="COIL-20 objects (12+12 triplets each)")
    p.add_argument("--threads", type=int, default=2, help="torch / ONNX Runtime threads")
    p.add_argument("--repeats", type=int, default=30, help="timed calls per runtime and batch")
    p.add_argument("--out", default="docs/bench/backbone.json", help="JSON results file")
