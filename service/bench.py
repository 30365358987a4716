"""``den3d bench service``: latency of a real server on loopback (bounded, then it stops).

Starts ``den3d serve`` on 127.0.0.1 with a temporary SQLite database, teaches COIL-20
categories (timing teach-to-active for each), then sends N recognize requests from one client
and prints p50/p90/p99/max. Only loopback traffic; the request loop is bounded in count.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

KEY = "bench-admin-key-0001"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _triplet(root: Path, obj: int, start: int) -> dict[str, tuple[str, bytes, str]]:
    return {
        f"view_{k}": (f"v{k}.png", (root / f"obj{obj}__{start + 24 * k}.png").read_bytes(),
                      "image/png")
        for k in range(3)
    }


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    idx = min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))
    return ordered[idx]


def run(args: argparse.Namespace) -> int:
    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    tmp = Path(tempfile.mkdtemp(prefix="den3d-bench-"))
    port = _free_port()
    env = dict(os.environ, DEN3D_DATABASE_URL=f"sqlite:///{tmp / 'bench.db'}",
               DEN3D_API_KEYS=f"admin:{KEY}", DEN3D_LOG_LEVEL="warning")
    log = (tmp / "server.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port",
         str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {KEY}"}
    results: dict[str, Any] = {}
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise SystemExit("server did not start; see " + str(tmp / "server.log"))
            time.sleep(0.2)
        with httpx.Client(base_url=url, timeout=120, headers=headers) as client:
            teach_s = []
            for obj in range(1, args.categories + 1):
                for start in range(0, 12, 3):
                    client.post("/v1/teach", data={"label": f"obj{obj}"},
                                files=_triplet(root, obj, start)).raise_for_status()
                t0 = time.perf_counter()
                r = client.post("/v1/teach?wait=true", data={"label": f"obj{obj}"},
                                files=_triplet(root, obj, 11))
                r.raise_for_status()
                version = r.json()["job"]["result_version"]
                # "active" = the API answers with the new version.
                while version is not None:
                    rec = client.post("/v1/recognize", files=_triplet(root, 1, 12)).json()
                    if rec.get("model_version") == version:
                        break
                    time.sleep(0.05)
                teach_s.append(time.perf_counter() - t0)
            results["teach_to_active_s"] = {f"category_{i + 1}": round(s, 3)
                                            for i, s in enumerate(teach_s)}
            lat: list[float] = []
            parts: dict[str, list[float]] = {"decode": [], "embed": [], "head": []}
            errors = 0
            for i in range(args.requests):
                obj = 1 + i % args.categories
                files = _triplet(root, obj, 12 + i % 12)
                t0 = time.perf_counter()
                r = client.post("/v1/recognize", files=files)
                lat.append((time.perf_counter() - t0) * 1000)
                if r.status_code != 200:
                    errors += 1
                    continue
                for k in parts:
                    parts[k].append(r.json()["timings_ms"][k])
            results["recognize_ms"] = {
                "requests": args.requests, "errors": errors,
                "p50": round(percentile(lat, 50), 2), "p90": round(percentile(lat, 90), 2),
                "p99": round(percentile(lat, 99), 2), "max": round(max(lat), 2),
                "median_decode": round(statistics.median(parts["decode"]), 2),
                "median_embed": round(statistics.median(parts["embed"]), 2),
                "median_head": round(statistics.median(parts["head"]), 2),
            }
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    print(json.dumps(results, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-20")
    p.add_argument("--categories", type=int, default=5)
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--out", default=None, help="also write the JSON here")
