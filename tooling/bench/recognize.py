"""``den3d bench recognize``: recognize latency and throughput of a real server on loopback.

For each configuration asked for (by default the service's own settings; ``--compare`` runs
the baseline torch runtime without batching, then onnxruntime, then onnxruntime + batching,
side by side in one run) it starts ``den3d serve`` with a temporary SQLite database, teaches
COIL-20 categories, and measures:

* **PNG triplet, 1 client**: N sequential multipart requests, p50/p90/p99/max, and where the
  time went: decode, embed (the backbone call), batch_queue (waiting for it), head, store
  (keeping the recognition for ``correct``), and framework (everything else: HTTP, multipart,
  JSON, threadpool hops, the client) = end-to-end minus the server's own timings;
* **HTTP floor, 1 client**: N sequential ``GET /healthz`` (no body, no work, no threadpool
  hop) from the same client: the share of ``framework`` that a leaner recognize route cannot
  cut (the client, loopback, uvicorn and the middleware);
* **point cloud, 1 client**: the same over ``POST /v1/recognize/cloud`` (raw float32 N x 3), or a
  clear "skipped" when the server has no such route (404);
* **throughput** with 1/4/8 concurrent closed-loop clients for a fixed time: triplets/s, errors,
  p50/p99 and the mean backbone batch size;
* **while learning**: 1-client latency while another client keeps teaching new categories (so
  the worker is busy learning), against the idle p99.

Every figure is also given as a ratio to a **yardstick measured in the same run**:
the backbone alone, one *stacked* image through ONNX Runtime fp32 with ``--yardstick-threads``
(2) threads in this process (``den3d bench backbone --runtimes onnxruntime``), median batch-1
latency and batch-8 triplets/s, measured before the server starts, while it idles between
phases and after it stops (all pooled; each is printed, so drift on shared cores shows). p50 and
p99 at one client are divided by the batch-1 latency, triplets/s at 8 clients by the batch-8
throughput, and :data:`TARGETS` are printed met / missed. The CPU seconds the server (API
process) and this client process used in each phase are recorded too: on 2 shared cores the
client is part of the picture.

Client threads run in this process and share the machine's cores with the server: on 2 cores
the figures include the client's own cost. Only loopback traffic; every phase is bounded.
"""

from __future__ import annotations

import argparse
import os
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

from service.cli.client import json_examples, multipart_views
from tooling.bench.common import (
    coil20_views,
    latency_summary,
    print_table,
    real_server,
    write_json,
)

PARTS = ("decode", "embed", "batch_queue", "head", "novelty", "store")
COMPARE: tuple[tuple[str, dict[str, str]], ...] = (
    # The former default: recognitions stored before answering, pure-Python HTTP and loop.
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

#: The targets, as ratios to the same run's yardstick: (name, figure, op, bound, stretch).
#: ``figure`` is a key of :func:`ratios`; ``op`` "<=" or ">=".
TARGETS: tuple[tuple[str, str, str, float, bool], ...] = (
    ("PNG p50 at 1 client <= 2.5x yardstick batch-1 latency", "p50_x", "<=", 2.5, False),
    ("PNG p99 at 1 client <= 5x yardstick batch-1 latency", "p99_x", "<=", 5.0, False),
    (
        "triplets/s at 8 clients >= 0.35x yardstick batch-8 throughput",
        "throughput_x",
        ">=",
        0.35,
        False,
    ),
    ("errors in every phase == 0", "errors", "<=", 0, False),
    ("p99 while learning <= 2x idle p99", "learning_p99_vs_idle", "<=", 2.0, False),
    ("stretch: PNG p50 at 1 client <= 2x yardstick", "p50_x", "<=", 2.0, True),
    ("stretch: triplets/s at 8 clients >= 0.5x yardstick", "throughput_x", ">=", 0.5, True),
)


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


def http_floor(client: httpx.Client, n: int) -> dict[str, Any]:
    """``n`` sequential ``GET /healthz`` from ``client``: latencies and non-200 answers."""
    ms: list[float] = []
    errors = 0
    for _ in range(n):
        t0 = time.perf_counter()
        r = client.get("/healthz")
        elapsed = (time.perf_counter() - t0) * 1000
        if r.status_code == 200:
            ms.append(elapsed)
        else:
            errors += 1
    return {"latency_ms": latency_summary(ms), "errors": errors}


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


class Yardstick:
    """The backbone alone, in this process: one stacked image per triplet through ONNX Runtime
    fp32 (the service's default runtime, the paper's fusion), ``threads`` intra-op threads.

    :meth:`measure` can be called several times (before and after the server runs); the
    figures pool every call's samples, so load drift on shared cores is averaged, and each
    call's own medians are kept to show that drift.
    """

    def __init__(self, root: Path, threads: int = 2, repeats: int = 40) -> None:
        import torch

        from models.backbone import build_backbone
        from models.views import ViewTriplet, stack_tensors

        torch.set_num_threads(threads)
        self.threads = threads
        self.repeats = repeats
        t0 = time.perf_counter()
        self.backbone = build_backbone(runtime="onnxruntime", fusion="stacked", num_threads=threads)
        self.build_s = round(time.perf_counter() - t0, 1)
        triplets = [ViewTriplet.from_images(coil20_views(root, obj, 12)) for obj in range(1, 9)]
        self.batch8 = stack_tensors(triplets)
        self.batch1 = self.batch8[:1]
        self.b1_ms: list[float] = []
        self.b8_ms: list[float] = []
        self.runs: list[dict[str, Any]] = []
        self._samples: list[tuple[list[float], list[float]]] = []

    def measure(self, label: str) -> dict[str, Any]:
        """``repeats`` batch-1 and ``repeats / 4`` batch-8 calls, taking turns (after a warm-up)."""
        embed = self.backbone.embed
        for batch in (self.batch1, self.batch8):
            embed(batch)
        b1: list[float] = []
        b8: list[float] = []
        for i in range(self.repeats):
            t0 = time.perf_counter()
            embed(self.batch1)
            b1.append((time.perf_counter() - t0) * 1000)
            if i % 4 == 0:
                t0 = time.perf_counter()
                embed(self.batch8)
                b8.append((time.perf_counter() - t0) * 1000)
        self.b1_ms += b1
        self.b8_ms += b8
        self._samples.append((b1, b8))
        run = {
            "when": label,
            "load_average": [round(v, 2) for v in os.getloadavg()],
            "batch1_ms": round(statistics.median(b1), 2),
            "batch8_ms": round(statistics.median(b8), 2),
        }
        self.runs.append(run)
        return run

    def summary(self, runs: slice | None = None) -> dict[str, Any]:
        """The pooled figures of all measurements, or of the ``runs`` among them (a variant's
        bracket: the measurement before it, while it idled, and after it)."""
        picked = self._samples[runs] if runs is not None else self._samples
        b1 = statistics.median([v for one, _ in picked for v in one])
        b8 = statistics.median([v for _, eight in picked for v in eight])
        return {
            "what": "one stacked image per triplet, ONNX Runtime fp32, "
            f"{self.threads} threads, in the bench process",
            "build_s": self.build_s,
            "batch1_ms": round(b1, 2),
            "batch8_ms": round(b8, 2),
            "batch8_triplets_per_s": round(8000 / b8, 1),
            "calls": {
                "batch1": sum(len(one) for one, _ in picked),
                "batch8": sum(len(eight) for _, eight in picked),
            },
            "runs": self.runs[runs] if runs is not None else self.runs,
        }


def ratios(res: dict[str, Any], yardstick: dict[str, Any]) -> dict[str, Any]:
    """A variant's figures over the yardstick: p50_x, p99_x (1 client, PNG, vs batch-1
    latency), throughput_x (8 clients or the most measured, vs batch-8 triplets/s), errors
    (all phases) and learning_p99_vs_idle (None when not measured)."""
    png = res["png_1_client"]["latency_ms"]
    b1 = yardstick["batch1_ms"]
    out: dict[str, Any] = {
        "p50_x": round(png["p50"] / b1, 2) if png.get("p50") else None,
        "p99_x": round(png["p99"] / b1, 2) if png.get("p99") else None,
    }
    throughput = res.get("throughput") or []
    eight = [t for t in throughput if t["clients"] == 8] or throughput[-1:]
    if eight:
        out["throughput_clients"] = eight[0]["clients"]
        out["throughput_x"] = round(
            eight[0]["triplets_per_s"] / yardstick["batch8_triplets_per_s"], 3
        )
    else:
        out["throughput_x"] = None
    phases = [
        res.get(k)
        for k in ("png_1_client", "http_floor", "cloud_1_client", "png_1_client_while_learning")
    ]
    out["errors"] = sum(p.get("errors", 0) for p in phases if p) + sum(
        t["errors"] for t in throughput
    )
    learning = res.get("png_1_client_while_learning") or {}
    out["learning_p99_vs_idle"] = learning.get("p99_vs_idle")
    return out


def check_targets(figures: dict[str, Any]) -> list[dict[str, Any]]:
    """Each of :data:`TARGETS` with its figure and met (True / False; None: not measured)."""
    out = []
    for name, key, op, bound, stretch in TARGETS:
        value = figures.get(key)
        met = None if value is None else (value <= bound if op == "<=" else value >= bound)
        out.append({"target": name, "value": value, "met": met, "stretch": stretch})
    return out


class CpuMeter:
    """CPU seconds of the server's API process and of this (client) process over a phase."""

    def __init__(self, server_pid: int) -> None:
        import psutil

        self._server = psutil.Process(server_pid)
        self._me = psutil.Process()

    def _now(self) -> tuple[float, float, float]:
        s, c = self._server.cpu_times(), self._me.cpu_times()
        return time.perf_counter(), s.user + s.system, c.user + c.system

    def start(self) -> tuple[float, float, float]:
        return self._now()

    def stop(self, started: tuple[float, float, float], requests: int) -> dict[str, Any]:
        wall, server, client = (b - a for a, b in zip(started, self._now(), strict=True))
        return {
            "wall_s": round(wall, 2),
            "server_cpu_cores": round(server / wall, 2) if wall > 0 else None,
            "client_cpu_cores": round(client / wall, 2) if wall > 0 else None,
            "server_cpu_ms_per_request": round(1000 * server / requests, 2) if requests else None,
            "client_cpu_ms_per_request": round(1000 * client / requests, 2) if requests else None,
            "load_average_after": [round(v, 2) for v in os.getloadavg()],
        }


def bench_one(
    root: Path,
    args: argparse.Namespace,
    env: dict[str, str],
    yardstick: Yardstick | None = None,
    cwd: str | None = None,
) -> dict[str, Any]:
    """One server with ``env`` (started in ``cwd``: another checkout); ``yardstick`` (when
    given) is measured again while that server idles between the throughput and learning
    phases."""
    result: dict[str, Any] = {"env": env, **({"checkout": cwd} if cwd else {})}
    with real_server(env, cwd=cwd) as server, server.client() as client:
        version = teach_categories(client, root, range(1, args.categories + 1))
        if version is None:
            raise SystemExit("no model version was learned; see " + str(server.log_path))
        server.wait_active(client, version)
        pngs = png_requests(root, args.categories)
        sequential(client, pngs, args.warmup)
        cpu = CpuMeter(server.proc.pid)
        started = cpu.start()
        result["png_1_client"] = sequential(client, pngs, args.requests).summary()
        result["png_1_client"]["cpu"] = cpu.stop(started, args.requests)
        result["http_floor"] = http_floor(client, args.requests)
        result["cloud_1_client"] = measure_cloud(
            client, args.cloud_points, args.requests, min(args.warmup, 5)
        )
        result["throughput"] = []
        for c in args.clients:
            started = cpu.start()
            phase = closed_loop(server.client, pngs, c, args.duration_s)
            phase["cpu"] = cpu.stop(started, phase["latency_ms"].get("n", 0))
            result["throughput"].append(phase)
        if yardstick is not None:
            yardstick.measure("server idle, after throughput")
        if args.learning_requests > 0:
            result["png_1_client_while_learning"] = during_learning(
                client, server.client, root, pngs, args.learning_requests, args.categories + 1
            )
            idle = result["png_1_client"]["latency_ms"].get("p99")
            busy = result["png_1_client_while_learning"]["latency_ms"].get("p99")
            if idle and busy:
                result["png_1_client_while_learning"]["p99_vs_idle"] = round(busy / idle, 2)
    return result


def _x(value: float | None, base: float) -> str:
    return f"{value / base:.2f}x" if value else "-"


def print_results(name: str, res: dict[str, Any], yardstick: dict[str, Any]) -> None:
    b1, b8 = yardstick["batch1_ms"], yardstick["batch8_triplets_per_s"]
    print(f"\n== {name}")
    print(
        f"yardstick around this server: batch 1 {b1} ms, batch 8 {yardstick['batch8_ms']} ms "
        f"({len(yardstick.get('runs', []))} measurements)"
    )
    _print_latency(res, b1)
    print()
    _print_throughput(res, b8)
    _print_cpu_and_learning(res)
    print("\ntargets (ratios to this run's yardstick):")
    for t in res["targets"]:
        verdict = "not measured" if t["met"] is None else ("met" if t["met"] else "MISSED")
        print(f"  {verdict:>12}  {t['target']}: {t['value']}")


def _print_latency(res: dict[str, Any], b1: float) -> None:
    """The 1-client phases' latencies (x the yardstick's batch-1 ms) and the HTTP floor."""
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
                f"{lat.get('p50')} ({_x(lat.get('p50'), b1)})",
                lat.get("p90"),
                f"{lat.get('p99')} ({_x(lat.get('p99'), b1)})",
                lat.get("max"),
                *[med.get(k) for k in (*PARTS, "framework")],
                r["errors"],
            ]
        )
    print(f"latency ms (x yardstick batch-1 {b1} ms)")
    print_table(
        ["phase", "n", "p50 (x)", "p90", "p99 (x)", "max", *PARTS, "framework", "errors"], rows
    )
    floor = res.get("http_floor", {}).get("latency_ms", {})
    framework = res["png_1_client"].get("median_ms", {}).get("framework")
    if floor.get("p50") is not None:
        rest = f"{framework - floor['p50']:.2f} ms" if framework is not None else "-"
        print(
            f"HTTP floor (GET /healthz, same client): p50 {floor['p50']} ms "
            f"({_x(floor['p50'], b1)}), p99 {floor['p99']} ms; PNG framework median above "
            f"it: {rest}"
        )


def _print_throughput(res: dict[str, Any], b8: float) -> None:
    """Triplets per second by clients (x the yardstick's batch-8 triplets per second)."""
    print(f"throughput (x yardstick batch-8 {b8} triplets/s)")
    print_table(
        [
            "clients",
            "triplets/s (x)",
            "p50 ms",
            "p99 ms",
            "mean batch",
            "errors",
            "server CPU cores",
            "client CPU cores",
        ],
        [
            [
                t["clients"],
                f"{t['triplets_per_s']} ({t['triplets_per_s'] / b8:.2f}x)",
                t["latency_ms"].get("p50"),
                t["latency_ms"].get("p99"),
                t.get("mean_batch_size"),
                t["errors"],
                t.get("cpu", {}).get("server_cpu_cores"),
                t.get("cpu", {}).get("client_cpu_cores"),
            ]
            for t in res["throughput"]
        ],
    )


def _print_cpu_and_learning(res: dict[str, Any]) -> None:
    """CPU per request of the 1-client phase, and its p99 while learning over the idle one."""
    cpu = res["png_1_client"].get("cpu")
    if cpu:
        print(
            f"\n1 client: server {cpu['server_cpu_ms_per_request']} ms CPU per request "
            f"({cpu['server_cpu_cores']} cores), client {cpu['client_cpu_ms_per_request']} ms "
            f"({cpu['client_cpu_cores']} cores)"
        )
    learning = res.get("png_1_client_while_learning")
    if learning and "p99_vs_idle" in learning:
        print(
            f"p99 while learning / idle p99: {learning['p99_vs_idle']} "
            f"({learning['teach_jobs_meanwhile']} teach jobs meanwhile; a job was running "
            f"{100 * learning['learning_busy_fraction']:.0f} % of the phase)"
        )


def print_yardstick(y: dict[str, Any]) -> None:
    runs = "; ".join(
        f"{r['when']}: {r['batch1_ms']} / {r['batch8_ms']} ms at load {r['load_average'][0]}"
        for r in y["runs"]
    )
    print(
        f"\nyardstick ({y['what']}): batch 1 {y['batch1_ms']} ms, batch 8 {y['batch8_ms']} ms "
        f"= {y['batch8_triplets_per_s']} triplets/s (pooled; {runs})"
    )


def run(args: argparse.Namespace) -> int:
    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    if not 2 <= args.categories <= 19:
        raise SystemExit("--categories must be between 2 and 19 (COIL-20; one is left to learn)")
    variants: list[tuple[str, dict[str, str], str | None]]
    if args.compare:
        variants = [(name, dict(env), None) for name, env in COMPARE]
    else:
        env = {}
        if args.runtime:
            env["DEN3D_BACKBONE_RUNTIME"] = args.runtime
        if args.batch_max_size is not None:
            env["DEN3D_BATCH_MAX_SIZE"] = str(args.batch_max_size)
        if args.batch_max_wait_ms is not None:
            env["DEN3D_BATCH_MAX_WAIT_MS"] = str(args.batch_max_wait_ms)
        name = "service settings" + (f" {env}" if env else "")
        variants = [(name, env, None)]
    if args.baseline_checkout:
        tree = Path(args.baseline_checkout)
        if not (tree / "service" / "cli.py").exists():
            raise SystemExit(f"--baseline-checkout: no den3d checkout at {tree}")
        variants = [
            (f"baseline checkout {tree}: {name}", env, str(tree.resolve()))
            for name, env, _ in variants
        ] + [(f"this checkout: {name}", env, None) for name, env, _ in variants]
    report: dict[str, Any] = {
        "command": " ".join(["den3d", *sys.argv[1:]]),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "load_average_before": list(os.getloadavg())},
        "settings": {
            "categories": args.categories,
            "requests": args.requests,
            "clients": args.clients,
            "duration_s": args.duration_s,
            "cloud_points": args.cloud_points,
        },
        "variants": {},
    }
    yardstick = Yardstick(root, threads=args.yardstick_threads, repeats=args.yardstick_repeats)
    yardstick.measure("before")
    brackets: dict[str, slice] = {}
    for name, env, cwd in variants:
        first = len(yardstick.runs) - 1  # the measurement just before this server
        report["variants"][name] = bench_one(root, args, env, yardstick, cwd)
        yardstick.measure(f"after {name}")
        brackets[name] = slice(first, len(yardstick.runs))
    report["yardstick"] = y = yardstick.summary()
    report["machine"]["load_average_after"] = list(os.getloadavg())
    print_yardstick(y)
    for name, res in report["variants"].items():
        # With several servers, each is set against the yardstick measured around it: on
        # shared cores the load drifts within minutes.
        own = yardstick.summary(brackets[name]) if len(variants) > 1 else y
        res["yardstick"] = own
        res["ratios"] = figures = ratios(res, own)
        res["targets"] = check_targets(figures)
        print_results(name, res, own)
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
        "--baseline-checkout",
        default=None,
        help="also run each configuration with the server started from this other checkout "
        "(e.g. `git archive` of the commit before a change), first, in the same run",
    )
    p.add_argument(
        "--batch-max-size", type=int, default=None, help="DEN3D_BATCH_MAX_SIZE for the server"
    )
    p.add_argument(
        "--batch-max-wait-ms",
        type=float,
        default=None,
        help="DEN3D_BATCH_MAX_WAIT_MS for the server",
    )
    p.add_argument(
        "--yardstick-threads", type=int, default=2, help="ONNX Runtime threads of the yardstick"
    )
    p.add_argument(
        "--yardstick-repeats",
        type=int,
        default=40,
        help="batch-1 calls per yardstick measurement (a quarter as many batch-8 calls)",
    )
    p.add_argument("--out", default="docs/bench/recognize.json", help="JSON results file")
