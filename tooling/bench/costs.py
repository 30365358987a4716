"""``den3d bench costs``: what a cheap request can make the server pay (bounded, loopback only).

Three probes against a real ``den3d serve`` on 127.0.0.1, each a bounded loop:

1. ``slow-body``: 32 connections send ``POST /v1/recognize`` headers with ``Content-Length:
   1000`` and one byte of body, and stay open; then a normal recognize is sent every half
   second until one is answered 200 (at most ``--slow-body-wait-s``). Reported: the seconds to
   that 200 and how many were refused first.
2. ``bomb``: three views of an all-zero RGB PNG declaring 4000x4000 (about 46 KB each) as one
   recognize, then 16 such triplets as one ``/v1/recognize/batch``; then
   ``GET /v1/recognitions/{id}/views.png`` of a recognition with large (accepted) PNG views,
   three times. Reported: status, seconds, and the API process's RSS before and at its peak.
3. ``metrics`` (``DEN3D_HTTP_IMPL=h11``): 300 unauthenticated requests with random 20 KB
   method names; reported: ``/metrics`` size and render time before and after.

``--cwd DIR`` runs the server from another checkout (e.g. the commit before a change, made with
``git worktree add``), so a before/after is measured the same way on the same machine.
"""

from __future__ import annotations

import argparse
import base64
import io
import random
import socket
import string
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from service.cli.client import multipart_views
from tooling.bench.common import (
    BenchServer,
    add_env_argument,
    print_table,
    real_server,
    server_env,
    write_json,
)

PROBES = ("slow-body", "bomb", "metrics")

#: ``/metrics`` reuses its rendered page this long (service/api/routers/health.py).
METRICS_PAGE_REUSE_S = 1.0


def _view(seed: int, side: int = 96) -> bytes:
    """A small synthetic view: a bright rectangle and a disc on black, placed by ``seed``."""
    import numpy as np
    from PIL import Image, ImageDraw

    rng = np.random.default_rng(seed)
    img = Image.new("L", (side, side))
    draw = ImageDraw.Draw(img)
    x, y = (int(v) for v in rng.integers(4, side // 2, size=2))
    draw.rectangle((x, y, x + side // 3, y + side // 4), fill=int(rng.integers(120, 255)))
    cx, cy = (int(v) for v in rng.integers(side // 3, side - 8, size=2))
    draw.ellipse((cx - 8, cy - 8, cx + 8, cy + 8), fill=int(rng.integers(60, 200)))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def _triplet(seed: int) -> list[bytes]:
    return [_view(seed * 3 + k) for k in range(3)]


def _zero_png(side: int) -> bytes:
    """An all-zero RGB PNG of ``side`` x ``side``: tiny to send, large to decode."""
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (side, side)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _teach(client: httpx.Client) -> None:
    """Two categories, so recognize has a head to answer with."""
    for label, seed in (("box", 1), ("ball", 50)):
        for k in range(2):
            r = client.post(
                "/v1/teach?wait=true",
                data={"label": label},
                files=multipart_views(_triplet(seed + k)),
            )
            r.raise_for_status()
    deadline = time.monotonic() + 120
    while client.post("/v1/recognize", files=multipart_views(_triplet(7))).status_code != 200:
        if time.monotonic() > deadline:
            raise SystemExit("no head became active within 120 s")
        time.sleep(0.2)


class _PeakRss:
    """Samples a process's RSS every 20 ms in a thread; ``peak_mb`` after ``stop``."""

    def __init__(self, pid: int) -> None:
        import psutil

        self._proc = psutil.Process(pid)
        self.start_mb = self._rss_mb()
        self.peak_mb = self.start_mb
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _rss_mb(self) -> float:
        return float(self._proc.memory_info().rss) / 2**20

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self.peak_mb = max(self.peak_mb, self._rss_mb())

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, self._rss_mb())
        return {"rss_start_mb": round(self.start_mb, 1), "rss_peak_mb": round(self.peak_mb, 1)}


def _timed(call: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = call()
    return out, round(time.perf_counter() - t0, 3)


# ---------------------------------------------------------------- 1. slow bodies
def slow_body(server: BenchServer, connections: int, wait_s: float) -> dict[str, Any]:
    host, port = server.url.removeprefix("http://").split(":")
    with server.client() as client:
        _teach(client)
        files = multipart_views(_triplet(9))
        idle, idle_s = _timed(lambda: client.post("/v1/recognize", files=files))
        head = (
            "POST /v1/recognize HTTP/1.1\r\n"
            f"Host: {host}:{port}\r\n"
            f"Authorization: {server.headers['Authorization']}\r\n"
            "Content-Type: multipart/form-data; boundary=x\r\n"
            "Content-Length: 1000\r\n\r\n"
        ).encode("ascii")
        socks = []
        try:
            for _ in range(connections):
                s = socket.create_connection((host, int(port)), timeout=5)
                s.sendall(head + b"-")
                socks.append(s)
            time.sleep(0.5)  # let the server route every one of them
            t0 = time.perf_counter()
            refused: dict[int, int] = {}
            first: float | None = None
            while time.perf_counter() - t0 < wait_s:
                r = client.post("/v1/recognize", files=files)
                if r.status_code == 200:
                    first = time.perf_counter() - t0
                    break
                refused[r.status_code] = refused.get(r.status_code, 0) + 1
                time.sleep(0.5)
        finally:
            for s in socks:
                s.close()
    return {
        "connections": connections,
        "idle_recognize_s": idle_s,
        "idle_status": idle.status_code,
        "seconds_to_a_200": None if first is None else round(first, 3),
        "answers_before_it": {str(k): v for k, v in sorted(refused.items())},
    }


# ---------------------------------------------------------------- 2. decode amplification
def bomb(server: BenchServer, side: int, items: int) -> dict[str, Any]:
    png = _zero_png(side)
    b64 = base64.b64encode(png).decode("ascii")
    out: dict[str, Any] = {"png_bytes": len(png), "side": side}
    with server.client(timeout_s=600) as client:
        _teach(client)
        rss = _PeakRss(server.proc.pid)
        r, s = _timed(lambda: client.post("/v1/recognize", files=multipart_views([png] * 3)))
        out["single"] = {"status": r.status_code, "seconds": s, **rss.stop()}
        body = {"items": [{"views": [b64] * 3} for _ in range(items)]}
        rss = _PeakRss(server.proc.pid)
        r, s = _timed(lambda: client.post("/v1/recognize/batch", json=body))
        out["batch"] = {"items": items, "status": r.status_code, "seconds": s, **rss.stop()}
        if r.status_code == 200:
            errors = [i["error"]["status"] for i in r.json()["items"] if i.get("error")]
            out["batch"]["item_errors"] = len(errors)
        # Large views that are accepted: is their montage decoded again on every call?
        big = _big_png(1400)
        r = client.post("/v1/recognize", files=multipart_views([big] * 3))
        montage: dict[str, Any] = {"view_bytes": len(big), "recognize_status": r.status_code}
        if r.status_code == 200:
            rid = r.json()["recognition_id"]
            montage["seconds"] = [
                _timed(lambda: client.get(f"/v1/recognitions/{rid}/views.png"))[1] for _ in range(3)
            ]
        out["views_png"] = montage
    return out


def _big_png(side: int) -> bytes:
    """A ``side`` x ``side`` grey PNG with some structure (compresses to a few KB)."""
    from PIL import Image, ImageDraw

    img = Image.new("L", (side, side))
    draw = ImageDraw.Draw(img)
    draw.rectangle((side // 4, side // 4, 3 * side // 4, side // 2), fill=200)
    draw.ellipse((side // 3, side // 2, 2 * side // 3, 5 * side // 6), fill=120)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


# ---------------------------------------------------------------- 3. metrics labels
def metrics(server: BenchServer, requests: int, method_bytes: int) -> dict[str, Any]:
    host, port = server.url.removeprefix("http://").split(":")
    rng = random.Random(0)

    def page() -> tuple[int, float]:
        r, s = _timed(lambda: httpx.get(f"{server.url}/metrics", timeout=120))
        return len(r.content), s

    before, before_s = page()
    rss = _PeakRss(server.proc.pid)
    for _ in range(requests):
        method = "".join(rng.choices(string.ascii_uppercase, k=method_bytes))
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(
                f"{method} /v1/recognize HTTP/1.1\r\nHost: {host}:{port}\r\n"
                "Content-Length: 0\r\nConnection: close\r\n\r\n".encode("ascii")
            )
            while s.recv(65536):
                pass
    time.sleep(METRICS_PAGE_REUSE_S + 0.5)  # the page is rendered afresh after this
    after, after_s = page()
    return {
        "requests": requests,
        "method_bytes": method_bytes,
        "metrics_bytes_before": before,
        "metrics_bytes_after": after,
        "render_s_before": before_s,
        "render_s_after": after_s,
        **rss.stop(),
    }


def run(args: argparse.Namespace) -> int:
    env = server_env(args.env)
    results: dict[str, Any] = {"cwd": str(args.cwd or Path.cwd())}
    probes = args.probe or list(PROBES)
    if "slow-body" in probes:
        with real_server(env, cwd=args.cwd) as server:
            results["slow_body"] = slow_body(server, args.connections, args.slow_body_wait_s)
    if "bomb" in probes:
        with real_server(env, cwd=args.cwd) as server:
            results["bomb"] = bomb(server, args.bomb_side, args.bomb_items)
    if "metrics" in probes:
        with real_server({**env, "DEN3D_HTTP_IMPL": "h11"}, cwd=args.cwd) as server:
            results["metrics"] = metrics(server, args.method_requests, args.method_bytes)
    rows: list[list[Any]] = []
    if "slow_body" in results:
        sb = results["slow_body"]
        rows.append(["slow-body: s to a 200", sb["seconds_to_a_200"], sb["answers_before_it"]])
    if "bomb" in results:
        b = results["bomb"]
        for name in ("single", "batch"):
            rows.append(
                [
                    f"bomb {name}: status, s",
                    f"{b[name]['status']}, {b[name]['seconds']}",
                    f"RSS {b[name]['rss_start_mb']} -> {b[name]['rss_peak_mb']} MB",
                ]
            )
        rows.append(["views.png s x3", b["views_png"].get("seconds"), b["views_png"]])
    if "metrics" in results:
        m = results["metrics"]
        rows.append(
            [
                "/metrics bytes",
                f"{m['metrics_bytes_before']} -> {m['metrics_bytes_after']}",
                f"render {m['render_s_after']} s, RSS peak {m['rss_peak_mb']} MB",
            ]
        )
    print_table(["probe", "figure", "detail"], rows)
    write_json(args.out, results)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--probe", action="append", choices=PROBES, help="run only these (repeatable)")
    p.add_argument("--cwd", default=None, help="run the server from this checkout")
    p.add_argument("--connections", type=int, default=32, help="slow-body connections")
    p.add_argument("--slow-body-wait-s", type=float, default=90.0, help="give up after this")
    p.add_argument("--bomb-side", type=int, default=4000, help="declared width = height")
    p.add_argument("--bomb-items", type=int, default=16, help="triplets in the bomb batch")
    p.add_argument("--method-requests", type=int, default=300, help="random-method requests")
    p.add_argument("--method-bytes", type=int, default=20_000, help="length of each method")
    p.add_argument("--out", default=None, help="also write the JSON here")
    add_env_argument(p)
