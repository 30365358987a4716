"""Scratch measurement (issue 14): CPU of each thread of the ``den3d serve`` API process while
closed-loop clients post PNG triplets (the ``den3d bench recognize`` client and server: 5
COIL-20 categories taught, loopback, a temporary SQLite database). ``DEN3D_*`` variables of
this shell reach the server.

    .venv/bin/python docs/bench/recognize_threads.py [CLIENTS,..] [SECONDS]   # default 1,8 8
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import psutil

from tooling.bench.common import real_server
from tooling.bench.recognize import closed_loop, png_requests, teach_categories

ROOT = Path("../shared/datasets/coil-20")


def main(clients: list[int], seconds: float) -> None:
    env = {k: v for k, v in os.environ.items() if k.startswith("DEN3D_")}
    with real_server(env) as server:
        with server.client() as client:
            version = teach_categories(client, ROOT, range(1, 6))
            if version is not None:
                server.wait_active(client, version)
        requests = png_requests(ROOT, 5)
        closed_loop(server.client, requests, 2, 2)  # warm-up
        process = psutil.Process(server.proc.pid)
        for n in clients:
            before = {t.id: t.user_time + t.system_time for t in process.threads()}
            t0 = time.perf_counter()
            out = closed_loop(server.client, requests, n, seconds)
            wall = time.perf_counter() - t0
            after = {t.id: t.user_time + t.system_time for t in process.threads()}
            served = out["triplets_per_s"] * out["seconds"]
            rows = sorted(((after[t] - before.get(t, 0.0), t) for t in after), reverse=True)
            total = sum(cpu for cpu, _ in rows)
            print(
                f"== {n} client(s): {out['triplets_per_s']} triplets/s, p50 "
                f"{out['latency_ms']['p50']} ms, mean batch {out.get('mean_batch_size')}, "
                f"server {total / wall:.2f} cores, {total / served * 1000:.2f} ms CPU / request"
            )
            print(f"   median ms: {out.get('median_ms')}")
            for cpu, tid in rows:
                if cpu > 0.01:
                    print(f"   thread {tid:>8}: {cpu / served * 1000:6.2f} ms / request")


if __name__ == "__main__":
    counts = [int(c) for c in (sys.argv[1] if len(sys.argv) > 1 else "1,8").split(",")]
    main(counts, float(sys.argv[2]) if len(sys.argv) > 2 else 8.0)
