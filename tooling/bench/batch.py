"""``den3d bench batch``: one ``POST /v1/recognize/batch`` of N triplets against N sequential
``POST /v1/recognize`` calls, on a real server on loopback (target: N = 8 within 0.5x).

Both sides send the same COIL-20 triplets as base64 JSON (the batch route takes JSON only, so
the single calls use the JSON body too: the comparison is of the calls, not of the encodings).
Rounds alternate batch and sequential so machine noise hits both; medians and their ratio are
printed, measured in this one run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

from service.cli.client import json_examples
from tooling.bench.common import coil20_views, print_table, real_server, write_json

TARGET_RATIO = 0.5


def run(args: argparse.Namespace) -> int:
    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    objects = list(range(1, args.categories + 1))
    with real_server() as server, server.client() as client:
        for obj in objects:
            body = {
                "label": f"obj{obj}",
                "examples": json_examples([coil20_views(root, obj, s) for s in (0, 6, 12)]),
            }
            client.post("/v1/teach?wait=true", json=body).raise_for_status()
        server.wait_active(client, len(objects) - 1)
        items = [
            json_examples([coil20_views(root, objects[i % len(objects)], 3 + i % 20)])[0]
            for i in range(args.items)
        ]
        for _ in range(args.warmup):
            client.post("/v1/recognize/batch", json={"items": items}).raise_for_status()
            client.post("/v1/recognize", json=items[0]).raise_for_status()
        batch_ms: list[float] = []
        seq_ms: list[float] = []
        errors = 0
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            r = client.post("/v1/recognize/batch", json={"items": items})
            batch_ms.append((time.perf_counter() - t0) * 1000)
            errors += r.status_code != 200 or any(i["error"] for i in r.json()["items"])
            t0 = time.perf_counter()
            for item in items:
                r = client.post("/v1/recognize", json=item)
                errors += r.status_code != 200
            seq_ms.append((time.perf_counter() - t0) * 1000)
    batch, seq = statistics.median(batch_ms), statistics.median(seq_ms)
    ratio = batch / seq
    result: dict[str, Any] = {
        "items": args.items,
        "rounds": args.rounds,
        "batch_median_ms": round(batch, 2),
        "sequential_median_ms": round(seq, 2),
        "ratio": round(ratio, 3),
        "errors": errors,
        "target_ratio": TARGET_RATIO,
        "target_met": ratio <= TARGET_RATIO and errors == 0,
    }
    print_table(
        ["figure", "median ms"],
        [
            [f"1 batch call of {args.items}", f"{batch:.1f}"],
            [f"{args.items} sequential calls", f"{seq:.1f}"],
            ["ratio", f"{ratio:.3f}x (target <= {TARGET_RATIO}x)"],
        ],
    )
    print("errors:", errors)
    print("target:", "met" if result["target_met"] else "MISSED")
    write_json(args.out, result)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-20", help="COIL-20 folder")
    p.add_argument("--categories", type=int, default=5, help="COIL-20 objects taught first")
    p.add_argument("--items", type=int, default=8, help="triplets per batch")
    p.add_argument("--rounds", type=int, default=30, help="measured rounds (batch + sequential)")
    p.add_argument("--warmup", type=int, default=3, help="unmeasured rounds first")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
