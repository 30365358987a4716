"""``den3d bench service``, and the helpers every ``den3d bench`` command shares.

The helpers (:func:`real_server`, :class:`BenchServer`, :func:`latency_summary`, COIL-20
triplets, tables, JSON) are the one place that starts a real server for a benchmark; the other
commands (``bench recognize|learn|backbone``, in ``tooling/bench/``) and ``den3d loadtest``
import them. Requests are encoded by the client's :func:`service.cli.client.multipart_views` and
:func:`service.cli.client.json_examples`; they are sent with a plain ``httpx`` client, not
:class:`service.cli.client.Den3dClient`, whose retries of 429/503 would hide errors and stretch
the latencies measured.

``den3d bench service``: latency of a real server on loopback (bounded, then it stops).

Starts ``den3d serve`` on 127.0.0.1 with a temporary SQLite database, teaches COIL-20
categories (timing teach-to-active for each), then sends N recognize requests from one client
and prints p50/p90/p99/max. Only loopback traffic; the request loop is bounded in count.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from service.cli.client import multipart_views

KEY = "bench-admin-key-0000-0001"
STARTUP_TIMEOUT_S = 300.0
"""A cold start builds the backbone (an ONNX export for the default runtime): slow on busy cores."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def coil20_views(root: Path, obj: int, start: int) -> list[bytes]:
    """COIL-20 triplet ``obj{obj}__{start}``, ``+24``, ``+48`` (120 degrees apart) as PNG bytes."""
    return [(root / f"obj{obj}__{start + 24 * k}.png").read_bytes() for k in range(3)]


def _triplet(root: Path, obj: int, start: int) -> dict[str, tuple[str, bytes, str]]:
    return multipart_views(coil20_views(root, obj, start))


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    idx = min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))
    return ordered[idx]


def latency_summary(ms: list[float]) -> dict[str, float]:
    """n, p50/p90/p99/max and mean of latencies in milliseconds (empty: n = 0 only)."""
    if not ms:
        return {"n": 0}
    return {
        "n": len(ms),
        "p50": round(percentile(ms, 50), 2),
        "p90": round(percentile(ms, 90), 2),
        "p99": round(percentile(ms, 99), 2),
        "max": round(max(ms), 2),
        "mean": round(statistics.fmean(ms), 2),
    }


def write_json(path: str | Path | None, data: Any) -> None:
    """Write ``data`` as indented JSON, creating the folder (no-op for None)."""
    if path is None:
        return
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=2) + "\n")


def print_table(header: list[str], rows: list[list[Any]]) -> None:
    """A plain fixed-width table on stdout."""
    cells = [header, *[[str(c) for c in r] for r in rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    for n, row in enumerate(cells):
        print(
            "  ".join(
                c.rjust(w) if n and i else c.ljust(w)
                for i, (c, w) in enumerate(zip(row, widths, strict=True))
            )
        )
        if n == 0:
            print("  ".join("-" * w for w in widths))


@dataclass
class BenchServer:
    """A ``den3d serve`` child process on loopback with a temporary SQLite database."""

    url: str
    headers: dict[str, str]
    proc: subprocess.Popen[bytes]
    workdir: Path
    log_path: Path

    def client(self, timeout_s: float = 120.0) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=timeout_s, headers=self.headers)

    def worker_pid(self) -> int | None:
        """The learning worker ``den3d serve`` started (its child process), if any."""
        import psutil

        try:
            children = psutil.Process(self.proc.pid).children()
        except psutil.Error:
            return None
        return children[0].pid if children else None

    def wait_active(self, client: httpx.Client, version: int, timeout_s: float = 120.0) -> None:
        """Block until the API process answers with ``version`` (or newer) as its active head."""
        deadline = time.monotonic() + timeout_s
        while True:
            ready = client.get("/readyz").json()
            if (ready.get("active_version") or 0) >= version:
                return
            if time.monotonic() > deadline:
                raise SystemExit(f"version {version} did not become active in {timeout_s:.0f} s")
            time.sleep(0.01)


@contextmanager
def real_server(
    env: dict[str, str] | None = None,
    *,
    startup_timeout_s: float = STARTUP_TIMEOUT_S,
    cwd: str | Path | None = None,
) -> Iterator[BenchServer]:
    """Start ``den3d serve`` on 127.0.0.1 (free port, temp SQLite, one admin key); stop it after.

    ``env`` adds or overrides ``DEN3D_*`` variables (runtime, batching...). ``cwd``: run the
    server from another checkout of den3d (``python -m service.cli`` imports the packages of
    the folder it starts in), e.g. the commit before a change, for a before/after in one run.
    Raises SystemExit naming the server log when it does not come up.
    """
    tmp = Path(tempfile.mkdtemp(prefix="den3d-bench-"))
    port = _free_port()
    full_env = dict(
        os.environ,
        DEN3D_DATABASE_URL=f"sqlite:///{tmp / 'bench.db'}",
        DEN3D_API_KEYS=f"admin:{KEY}",
        DEN3D_LOG_LEVEL="warning",
    )
    full_env.update(env or {})
    log_path = tmp / "server.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service.cli",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
            ],
            env=full_env,
            cwd=cwd,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        server = BenchServer(
            f"http://127.0.0.1:{port}", {"Authorization": f"Bearer {KEY}"}, proc, tmp, log_path
        )
        try:
            deadline = time.monotonic() + startup_timeout_s
            while True:
                try:
                    if httpx.get(f"{server.url}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise SystemExit(f"server did not start; see {log_path}")
                time.sleep(0.2)
            yield server
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
    # A run that ended well leaves nothing behind (bench scale's database is ~1 GB); one that
    # raised keeps the folder, whose server.log the error names.
    shutil.rmtree(tmp, ignore_errors=True)


def run(args: argparse.Namespace) -> int:
    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    results: dict[str, Any] = {}
    with real_server() as server, server.client() as client:
        teach_s = []
        for obj in range(1, args.categories + 1):
            for start in range(0, 12, 3):
                client.post(
                    "/v1/teach", data={"label": f"obj{obj}"}, files=_triplet(root, obj, start)
                ).raise_for_status()
            t0 = time.perf_counter()
            r = client.post(
                "/v1/teach?wait=true", data={"label": f"obj{obj}"}, files=_triplet(root, obj, 11)
            )
            r.raise_for_status()
            version = r.json()["job"]["result_version"]
            # "active" = the API answers with the new version.
            while version is not None:
                rec = client.post("/v1/recognize", files=_triplet(root, 1, 12)).json()
                if rec.get("model_version") == version:
                    break
                time.sleep(0.05)
            teach_s.append(time.perf_counter() - t0)
        results["teach_to_active_s"] = {
            f"category_{i + 1}": round(s, 3) for i, s in enumerate(teach_s)
        }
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
            "requests": args.requests,
            "errors": errors,
            "p50": round(percentile(lat, 50), 2),
            "p90": round(percentile(lat, 90), 2),
            "p99": round(percentile(lat, 99), 2),
            "max": round(max(lat), 2),
            "median_decode": round(statistics.median(parts["decode"]), 2),
            "median_embed": round(statistics.median(parts["embed"]), 2),
            "median_head": round(statistics.median(parts["head"]), 2),
        }
    print(json.dumps(results, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-20", help="COIL-20 folder")
    p.add_argument("--categories", type=int, default=5, help="COIL-20 objects taught first")
    p.add_argument("--requests", type=int, default=200, help="sequential recognize requests")
    p.add_argument("--out", default=None, help="also write the JSON here")


def milestones_arg(value: str) -> list[int]:
    """``--milestones 10,100,500``: category counts, at least one (bench learn, bench scale)."""
    try:
        out = [int(v) for v in value.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError("--milestones takes numbers like 10,100,500") from exc
    if not out:
        raise argparse.ArgumentTypeError("--milestones needs at least one category count")
    return out


def _env_arg(value: str) -> str:
    if "=" not in value or not value.startswith("DEN3D_"):
        raise argparse.ArgumentTypeError("--env takes DEN3D_NAME=value")
    return value


def add_env_argument(p: argparse.ArgumentParser) -> None:
    """``--env DEN3D_NAME=value`` (repeatable): settings for the bench's server."""
    p.add_argument(
        "--env",
        type=_env_arg,
        action="append",
        default=[],
        help="DEN3D_NAME=value for the server (repeatable), e.g. an A/B of a setting",
    )


def server_env(pairs: list[str]) -> dict[str, str]:
    """The ``--env`` values as the ``env`` of :func:`real_server`."""
    return dict(pair.split("=", 1) for pair in pairs)
