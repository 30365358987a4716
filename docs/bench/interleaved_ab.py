"""Scratch A/B (issue 14): several ``den3d serve`` configurations at once, measured in turns.

Each argument after the first three is one server's ``DEN3D_*`` settings ("" for the
defaults; "K=V K=V" for more). Every server is started, taught 5 COIL-20 categories and warmed
up; then each round measures the yardstick (one stacked image through ONNX Runtime fp32, 2
threads) and every server at each client count for SECONDS, the order reversed every other
round. Prints each server's median over rounds, raw and as a ratio to the yardstick.
``CHECKOUT=PATH`` in a server's settings starts that server from another checkout of den3d
(a ``git worktree`` of the commit before a change, say): a before/after in one run.

    .venv/bin/python docs/bench/interleaved_ab.py 1,8 3 5 "" \
        "DEN3D_BACKBONE_RUNTIME=onnxruntime-int8-static"
    .venv/bin/python docs/bench/interleaved_ab.py 1,8 5 5 "CHECKOUT=/tmp/base" ""
"""

from __future__ import annotations

import statistics
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import psutil

from tooling.bench.common import real_server
from tooling.bench.recognize import Yardstick, closed_loop, png_requests, teach_categories

ROOT = Path("../shared/datasets/coil-20")


def main(clients: list[int], rounds: int, seconds: float, configs: list[dict[str, str]]) -> None:
    yardstick = Yardstick(ROOT, threads=2, repeats=20)
    results: dict[tuple[int, int], list[dict[str, Any]]] = {
        (i, n): [] for i in range(len(configs)) for n in clients
    }
    with ExitStack() as stack:
        servers = [
            stack.enter_context(
                real_server({k: v for k, v in c.items() if k != "CHECKOUT"}, cwd=c.get("CHECKOUT"))
            )
            for c in configs
        ]
        requests = png_requests(ROOT, 5)
        for server in servers:
            with server.client() as client:
                version = teach_categories(client, ROOT, range(1, 6))
                if version is not None:
                    server.wait_active(client, version)
            closed_loop(server.client, requests, 2, 2)
        for r in range(rounds):
            order = list(range(len(servers)))
            if r % 2:
                order.reverse()
            y = yardstick.measure(f"round {r}")
            for n in clients:
                for i in order:
                    process = psutil.Process(servers[i].proc.pid)
                    cpu = sum(process.cpu_times()[:2])
                    out = closed_loop(servers[i].client, requests, n, seconds)
                    out["cores"] = (sum(process.cpu_times()[:2]) - cpu) / out["seconds"]
                    out["yardstick"] = y
                    results[(i, n)].append(out)
                line = " | ".join(
                    f"{i}: {results[(i, n)][-1]['triplets_per_s']}/s "
                    f"p50 {results[(i, n)][-1]['latency_ms']['p50']} ms"
                    for i in range(len(servers))
                )
                print(f"round {r}, {n} client(s), yardstick b1 {y['batch1_ms']} ms: {line}")
    for n in clients:
        for i, config in enumerate(configs):
            rows = results[(i, n)]
            tps = statistics.median(x["triplets_per_s"] for x in rows)
            share = statistics.median(
                x["triplets_per_s"] / (8000 / x["yardstick"]["batch8_ms"]) for x in rows
            )
            p50 = statistics.median(x["latency_ms"]["p50"] for x in rows)
            p50x = statistics.median(
                x["latency_ms"]["p50"] / x["yardstick"]["batch1_ms"] for x in rows
            )
            print(
                f"{n} client(s), server {i} {config or '(defaults)'}: {tps} triplets/s "
                f"({share:.3f}x yardstick batch 8), p50 {p50} ms ({p50x:.2f}x batch 1)"
            )


if __name__ == "__main__":
    settings = [dict(kv.split("=", 1) for kv in a.split()) for a in sys.argv[4:]]
    main(
        [int(c) for c in sys.argv[1].split(",")],
        int(sys.argv[2]),
        float(sys.argv[3]),
        settings or [{}],
    )
