"""What looping ``/metrics`` scrapers cost recognize and ``/readyz``, A/B in one run.

For each source tree given (``--tree name=DIR``; the current checkout by default) it starts a
real ``den3d serve`` from that tree on loopback (temporary SQLite, its own worker, one torch
thread), teaches two synthetic categories, then measures sequential recognize and ``/readyz``
latency for ``--seconds`` with no scrapers and again while ``--scrapers`` asyncio loops in a
separate process GET ``/metrics`` as fast as the server answers. Prints one JSON document.

    git archive <old commit> | tar -x -C /tmp/before
    python examples/bench_scrape_load.py --tree before=/tmp/before --tree after=. --scrapers 50
"""

from __future__ import annotations

import argparse
import io
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
from PIL import Image, ImageDraw

_SCRAPER = """
import asyncio, sys, time, httpx
url, n, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
done = 0
async def loop(client, end):
    global done
    while time.monotonic() < end:
        try:
            await client.get(url)
            done += 1
        except httpx.HTTPError:
            pass
async def main():
    end = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(timeout=60, limits=limits) as client:
        await asyncio.gather(*(loop(client, end) for _ in range(n)))
    print(done)
asyncio.run(main())
"""


def triplet(shape: int, variant: int) -> dict[str, tuple[str, bytes, str]]:
    files = {}
    for view in range(3):
        image = Image.new("L", (96, 96), 0)
        draw = ImageDraw.Draw(image)
        m = 14 + 3 * ((variant + view) % 4)
        box = (m, m, 96 - m, 96 - m - 2 * view)
        (draw.ellipse if shape == 0 else draw.rectangle)(box, fill=100 + 40 * shape + 10 * view)
        buf = io.BytesIO()
        image.save(buf, format="PNG")
        files[f"view_{view}"] = (f"v{view}.png", buf.getvalue(), "image/png")
    return files


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def quantiles(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    return {
        "n": len(ordered),
        "p50_ms": round(1000 * statistics.median(ordered), 2),
        "p90_ms": round(1000 * ordered[int(0.9 * (len(ordered) - 1))], 2),
        "max_ms": round(1000 * ordered[-1], 2),
    }


def timed(client: httpx.Client, seconds: float) -> dict[str, Any]:
    recognize: list[float] = []
    ready: list[float] = []
    errors = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.perf_counter()
        r = client.post("/v1/recognize", files=triplet(0, 5))
        recognize.append(time.perf_counter() - t0)
        errors += r.status_code != 200
        t0 = time.perf_counter()
        r = client.get("/readyz")
        ready.append(time.perf_counter() - t0)
        errors += r.status_code != 200
    return {"recognize": quantiles(recognize), "readyz": quantiles(ready), "errors": errors}


def run_tree(name: str, tree: Path, scrapers: int, seconds: float) -> dict[str, Any]:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        env = {k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")}
        env.update(
            DEN3D_DATABASE_URL=f"sqlite:///{tmp}/den3d.db",
            DEN3D_TORCH_THREADS="1",
            DEN3D_LOG_LEVEL="warning",
            PYTHONPATH=str(tree.resolve()),
        )
        log = open(Path(tmp) / "serve.log", "wb")  # noqa: SIM115 (closed below)
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
            cwd=tree,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            with httpx.Client(base_url=url, timeout=60) as client:
                deadline = time.monotonic() + 180
                while True:
                    try:
                        if client.get("/healthz").status_code == 200:
                            break
                    except httpx.HTTPError:
                        pass
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise SystemExit(f"{name}: serve did not start")
                    time.sleep(0.3)
                for shape in (0, 1):
                    for variant in range(3):
                        r = client.post(
                            "/v1/teach?wait=true",
                            data={"label": f"shape{shape}"},
                            files=triplet(shape, variant),
                        )
                        assert r.status_code in (200, 202), r.text
                while client.get("/readyz").status_code != 200:
                    time.sleep(0.2)
                quiet = timed(client, seconds)
                scraper = subprocess.Popen(
                    [
                        sys.executable,
                        "-c",
                        _SCRAPER,
                        f"{url}/metrics",
                        str(scrapers),
                        str(seconds + 2),
                    ],
                    stdout=subprocess.PIPE,
                    text=True,
                )
                time.sleep(1.0)  # let the scrapers ramp up
                loaded = timed(client, seconds)
                out, _ = scraper.communicate(timeout=120)
            return {
                "tree": str(tree),
                "no_scrapers": quiet,
                f"{scrapers}_scrapers": loaded,
                "scrapes_per_s": round(int(out.strip() or 0) / (seconds + 2), 1),
            }
        finally:
            proc.terminate()
            proc.wait(timeout=90)
            log.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tree", action="append", default=[], help="name=DIR (repeatable)")
    parser.add_argument("--scrapers", type=int, default=50, help="looping /metrics clients")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    args = parser.parse_args()
    trees = [t.split("=", 1) for t in args.tree] or [["current", "."]]
    results = {name: run_tree(name, Path(d), args.scrapers, args.seconds) for name, d in trees}
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
