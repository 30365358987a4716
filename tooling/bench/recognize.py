"""``den3d bench recognize``: recognize latency and throughput of a real server on loopback.

For each configuration asked for (by default the service's own settings; ``--compare`` runs
the baseline torch runtime without batching, then onnxruntime, then onnxruntime + batching,
side by side in one run) it starts ``den3d serve`` with a temporary SQLite database, teaches
COIL-20 categories, and measures:

* **PNG triplet, 1 client**: N sequential multipart requests, p50/p90/p99/max, and where the
  time went: decode, embed (the backbone call), batch_queue (waiting for it), head, store
  (keeping the recognition for ``correct``), and framework (everything else: HTTP, multipart,
  JSON, threadpool hops, the client) = end-to-end minus the server's own timings;
* **point cloud, 1 client**: the same over ``POST /v1/recognize/cloud`` (raw float32 N x 3), or a
  clear "skipped" when the server has no such route (404);
* **throughput** with 1/4/8 concurrent closed-loop clients for a fixed time: triplets/s, errors,
  p50/p99 and the mean backbone batch size;
* **while learning**: 1-client latency while another client keeps teaching new categories (so
  the worker is busy learning), against the idle p99.

Client threads run in this process and share the machine's cores with the server: on 2 cores
the figures include the client's own cost. Only loopback traffic; every phase is bounded.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.client import json_examples, multipart_views
from tooling.bench.common import (
    coil20_views,
    latency_summary,
    print_table,
    real_server,
    write_json,
)

PARTS = ("decode", "embed", "batch_queue", "head", "store")
COMPARE: tuple[tuple[str, dict[str, str]], ...] = (
    # The session-2 default: recognitions stored before answering, pure-Python HTTP and loop.
    (
        "store before answering, h11 + asyncio",
        {
            "DEN3D_RECOGNITION_WRITE_BEHIND": "false",
            "DEN3D_HTTP_IMPL": "h11",
            "DEN3D_EVENT_LOOP": "asyncio",
        },
    ),
    ("store before answering, httptools + uvloop", {"DEN3D_RECOGNITION_WRITE_BEHIND": "false"}),
    ("write-behind store, httptools + uvloop (default)", {}),
)
CLOUD_FAMILIES = ("mug", "bottle", "chair", "table", "teapot", "torus")


@dataclass
class Samples:
    """Latencies and server timings of one phase."""

    latency_ms: list[float] = field(default_factory=list)
    parts: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in PARTS})
    framework_ms: list[float] = field(default_factory=list)
    batch_sizes: list[float] = field(default_factory=list)
    errors: dict[str, int] = field(default_factory=dict)

    def add(self, response: httpx.Response, elapsed_ms: float) -> None:
        if response.status_code != 200:
            key = str(response.status_code)
            self.errors[key] = self.errors.get(key, 0) + 1
            return
        self.latency_ms.append(elapsed_ms)
        timings = response.json()["timings_ms"]
        server = 0.0
        for k in PARTS:
            value = float(timings.get(k, 0.0))
            self.parts[k].append(value)
            server += value
        self.framework_ms.append(elapsed_ms - server)
        self.batch_sizes.append(float(timings.get("batch_size", 1)))

    def merge(self, other: Samples) -> None:
        self.latency_ms += other.latency_ms
        self.framework_ms += other.framework_ms
        self.batch_sizes += other.batch_sizes
        for k in PARTS:
            self.parts[k] += other.parts[k]
        for k, v in other.errors.items():
            self.errors[k] = self.errors.get(k, 0) + v

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "latency_ms": latency_summary(self.latency_ms),
            "errors": sum(self.errors.values()),
        }
        if self.errors:
            out["errors_by_status"] = dict(self.errors)
        if self.latency_ms:
            out["median_ms"] = {k: round(statistics.median(v), 2) for k, v in self.parts.items()}
            out["median_ms"]["framework"] = round(statistics.median(self.framework_ms), 2)
            out["mean_batch_size"] = round(statistics.fmean(self.batch_sizes), 2)
        return out


@dataclass
class Request:
    """One recognize request, ready to send."""

    path: str
    content: bytes
    headers: dict[str, str]

    def send(self, client: httpx.Client) -> tuple[httpx.Response, float]:
        t0 = time.perf_counter()
        r = client.post(self.path, content=self.content, headers=self.headers)
        return r, (time.perf_counter() - t0) * 1000


def png_requests(root: Path, categories: int) -> list[Request]:
    """Test triplets (start >= 12, never taught) of the taught objects, cycled.

    The multipart bodies are encoded once here: a robot is another machine, so the load
    generator should not spend these 2 cores re-encoding the same bytes per request.
    """
    out = []
    for start in range(12, 24):
        for obj in range(1, categories + 1):
            encoded = httpx.Request(
                "POST",
                "http://x/v1/recognize",
                files=multipart_views(coil20_views(root, obj, start)),
            )
            out.append(
                Request(
                    "/v1/recognize",
                    content=encoded.read(),
                    headers={"Content-Type": encoded.headers["Content-Type"]},
                )
            )
    return out


def cloud_requests(points: int) -> list[Request]:
    """Synthetic segmented-object clouds (models/evaluation/synthetic.py) as raw float32."""
    from models.evaluation.synthetic import instance_points

    out = []
    for i, family in enumerate(CLOUD_FAMILIES):
        cloud = instance_points(family, instance=i, view=0)
        rng = np.random.default_rng(i)
        if len(cloud) > points:
            cloud = cloud[rng.choice(len(cloud), points, replace=False)]
        out.append(
            Request(
                "/v1/recognize/cloud",
                content=cloud.astype("<f4").tobytes(),
                headers={"Content-Type": "application/octet-stream"},
            )
        )
    return out


def measure_cloud(client: httpx.Client, points: int, n: int, warmup: int) -> dict[str, Any]:
    """1-client point-cloud latency, or why it was skipped (a server without the route)."""
    probe = cloud_requests(points)
    r, _ = probe[0].send(client)
    if r.status_code in (404, 405):
        return {
            "skipped": f"POST /v1/recognize/cloud answered {r.status_code}: this server has "
            "no point-cloud route"
        }
    sequential(client, probe, warmup)
    out = sequential(client, probe, n).summary()
    out["points"] = points
    return out


def sequential(client: httpx.Client, requests: list[Request], n: int) -> Samples:
    samples = Samples()
    for i in range(n):
        r, ms = requests[i % len(requests)].send(client)
        samples.add(r, ms)
    return samples


def closed_loop(
    make_client: Any, requests: list[Request], clients: int, duration_s: float
) -> dict[str, Any]:
    """``clients`` threads, each sending back-to-back requests for ``duration_s``."""
    per_client = [Samples() for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)
    stop_at: list[float] = []

    def loop(i: int) -> None:
        with make_client() as client:
            barrier.wait(timeout=60)
            k = i
            while time.perf_counter() < stop_at[0]:
                r, ms = requests[k % len(requests)].send(client)
                per_client[i].add(r, ms)
                k += clients

    threads = [threading.Thread(target=loop, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    stop_at.append(time.perf_counter() + 3600)  # placeholder until all clients are connected
    barrier.wait(timeout=60)
    t0 = time.perf_counter()
    stop_at[0] = t0 + duration_s
    for t in threads:
        t.join(timeout=duration_s + 120)
    elapsed = time.perf_counter() - t0
    total = Samples()
    for s in per_client:
        total.merge(s)
    out = total.summary()
    out["clients"] = clients
    out["seconds"] = round(elapsed, 2)
    out["triplets_per_s"] = round(len(total.latency_ms) / elapsed, 1)
    return out


def teach_categories(
    client: httpx.Client, root: Path, objs: range, examples: int = 4, offset: int = 0
) -> int | None:
    """Teach COIL-20 objects (training starts offset + 0, 3, 6, 9), one JSON request each,
    waiting for the learning job."""
    version = None
    for obj in objs:
        triplets = [coil20_views(root, obj, (offset + start) % 12) for start in range(0, 12, 3)][
            :examples
        ]
        r = client.post(
            "/v1/teach?wait=true", json={"label": f"obj{obj}", "examples": json_examples(triplets)}
        )
        r.raise_for_status()
        version = (r.json().get("job") or {}).get("result_version") or version
    return version


def during_learning(
    client: httpx.Client,
    make_client: Any,
    root: Path,
    requests: list[Request],
    n: int,
    first_new: int,
) -> dict[str, Any]:
    """1-client recognize latency while another client keeps teaching (so the worker learns).

    New COIL-20 categories first, then more examples of known ones (each teach is a learning
    job either way). Reports the share of the phase during which a job was running.
    """
    stop = threading.Event()
    taught: list[int] = []

    def teacher() -> None:
        with make_client() as teach_client:
            step = 0
            while not stop.is_set():
                obj = first_new + step if first_new + step <= 20 else 1 + step % 20
                teach_categories(teach_client, root, range(obj, obj + 1), offset=1 + step)
                taught.append(obj)
                step += 1

    thread = threading.Thread(target=teacher, daemon=True)
    thread.start()
    time.sleep(0.3)  # let the first job start
    started = datetime.now(UTC)
    samples = sequential(client, requests, n)
    ended = datetime.now(UTC)
    stop.set()
    thread.join(timeout=300)
    out = samples.summary()
    out["teach_jobs_meanwhile"] = len(taught)
    out["learning_busy_fraction"] = busy_fraction(
        client.get("/v1/jobs?limit=500").json(), started, ended
    )
    return out


def busy_fraction(jobs: Any, start: datetime, end: datetime) -> float:
    """Share of [start, end] during which at least one learning job was running."""
    items = jobs.get("jobs", jobs) if isinstance(jobs, dict) else jobs
    spans = []
    for job in items:
        if not job.get("started_at"):
            continue
        s = _utc(job["started_at"])
        e = _utc(job["finished_at"]) if job.get("finished_at") else end
        s, e = max(s, start), min(e, end)
        if e > s:
            spans.append((s, e))
    covered = 0.0
    cursor = start
    for s, e in sorted(spans):
        s = max(s, cursor)
        if e > s:
            covered += (e - s).total_seconds()
            cursor = e
    total = (end - start).total_seconds()
    return round(covered / total, 2) if total > 0 else 0.0


def _utc(value: str) -> datetime:
    parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
    return parsed if parsed.tzinfo else parsed.replace(tzinfo=UTC)


def bench_one(root: Path, args: argparse.Namespace, env: dict[str, str]) -> dict[str, Any]:
    result: dict[str, Any] = {"env": env}
    with real_server(env) as server, server.client() as client:
        version = teach_categories(client, root, range(1, args.categories + 1))
        if version is None:
            raise SystemExit("no model version was learned; see " + str(server.log_path))
        server.wait_active(client, version)
        pngs = png_requests(root, args.categories)
        sequential(client, pngs, args.warmup)
        result["png_1_client"] = sequential(client, pngs, args.requests).summary()
        result["cloud_1_client"] = measure_cloud(
            client, args.cloud_points, args.requests, min(args.warmup, 5)
        )
        result["throughput"] = [
            closed_loop(server.client, pngs, c, args.duration_s) for c in args.clients
        ]
        if args.learning_requests > 0:
            result["png_1_client_while_learning"] = during_learning(
                client, server.client, root, pngs, args.learning_requests, args.categories + 1
            )
            idle = result["png_1_client"]["latency_ms"].get("p99")
            busy = result["png_1_client_while_learning"]["latency_ms"].get("p99")
            if idle and busy:
                result["png_1_client_while_learning"]["p99_vs_idle"] = round(busy / idle, 2)
    return result


def print_results(name: str, res: dict[str, Any]) -> None:
    print(f"\n== {name}")
    rows = []
    for phase in ("png_1_client", "cloud_1_client", "png_1_client_while_learning"):
        if phase not in res:
            continue
        r = res[phase]
        if "skipped" in r:
            print(f"{phase}: skipped - {r['skipped']}")
            continue
        lat, med = r["latency_ms"], r.get("median_ms", {})
        rows.append(
            [
                phase,
                lat.get("n", 0),
                lat.get("p50"),
                lat.get("p90"),
                lat.get("p99"),
                lat.get("max"),
                *[med.get(k) for k in (*PARTS, "framework")],
                r["errors"],
            ]
        )
    print_table(["phase", "n", "p50", "p90", "p99", "max", *PARTS, "framework", "errors"], rows)
    print()
    print_table(
        ["clients", "triplets/s", "p50 ms", "p99 ms", "mean batch", "errors"],
        [
            [
                t["clients"],
                t["triplets_per_s"],
                t["latency_ms"].get("p50"),
                t["latency_ms"].get("p99"),
                t.get("mean_batch_size"),
                t["errors"],
            ]
            for t in res["throughput"]
        ],
    )
    learning = res.get("png_1_client_while_learning")
    if learning and "p99_vs_idle" in learning:
        print(
            f"\np99 while learning / idle p99: {learning['p99_vs_idle']} "
            f"({learning['teach_jobs_meanwhile']} teach jobs meanwhile; a job was running "
            f"{100 * learning['learning_busy_fraction']:.0f} % of the phase)"
        )


def run(args: argparse.Namespace) -> int:
    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    if not 2 <= args.categories <= 19:
        raise SystemExit("--categories must be between 2 and 19 (COIL-20; one is left to learn)")
    if args.compare:
        variants = [(name, dict(env)) for name, env in COMPARE]
    else:
        env = {}
        if args.runtime:
            env["DEN3D_BACKBONE_RUNTIME"] = args.runtime
        if args.batch_max_size is not None:
            env["DEN3D_BATCH_MAX_SIZE"] = str(args.batch_max_size)
        if args.batch_max_wait_ms is not None:
            env["DEN3D_BATCH_MAX_WAIT_MS"] = str(args.batch_max_wait_ms)
        variants = [("service settings" + (f" {env}" if env else ""), env)]
    report: dict[str, Any] = {
        "command": " ".join(["den3d", *sys.argv[1:]]),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "settings": {
            "categories": args.categories,
            "requests": args.requests,
            "clients": args.clients,
            "duration_s": args.duration_s,
            "cloud_points": args.cloud_points,
        },
        "variants": {},
    }
    for name, env in variants:
        res = bench_one(root, args, env)
        report["variants"][name] = res
        print_results(name, res)
    write_json(args.out, report)
    if args.out:
        print(f"\nwritten to {args.out}")
    return 0


def _clients(value: str) -> list[int]:
    try:
        counts = [int(v) for v in value.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError("--clients takes numbers like 1,4,8") from exc
    if not counts or any(c < 1 or c > 64 for c in counts):
        raise argparse.ArgumentTypeError("--clients: each count between 1 and 64")
    return counts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-20", help="COIL-20 folder")
    p.add_argument("--categories", type=int, default=5, help="COIL-20 objects taught first")
    p.add_argument("--requests", type=int, default=300, help="sequential requests per phase")
    p.add_argument("--warmup", type=int, default=20, help="unmeasured requests first")
    p.add_argument(
        "--clients",
        type=_clients,
        default=[1, 4, 8],
        help="concurrent client counts for throughput (default 1,4,8)",
    )
    p.add_argument("--duration-s", type=float, default=10.0, help="seconds per client count")
    p.add_argument("--cloud-points", type=int, default=4096, help="points per test cloud")
    p.add_argument(
        "--learning-requests",
        type=int,
        default=200,
        help="requests measured while learning runs (0: skip that phase)",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="run the recognition store and HTTP stack variants side by side (COMPARE)",
    )
    p.add_argument("--runtime", default=None, help="DEN3D_BACKBONE_RUNTIME for the server")
    p.add_argument(
        "--batch-max-size", type=int, default=None, help="DEN3D_BATCH_MAX_SIZE for the server"
    )
    p.add_argument(
        "--batch-max-wait-ms",
        type=float,
        default=None,
        help="DEN3D_BATCH_MAX_WAIT_MS for the server",
    )
    p.add_argument("--out", default="docs/bench/recognize.json", help="JSON results file")
