"""``den3d bench overload``: recognize offered at twice the measured capacity.

On a real server on loopback with default settings, in one run:

1. unloaded: one client, sequential recognize; its p99 is the yardstick;
2. capacity: ``--capacity-clients`` closed-loop clients; served recognitions per second;
3. overload: open-loop senders offering ``--factor`` x capacity for ``--duration-s``, while a
   teacher stores examples; every answer is classified: 200 (accepted), 503 with Retry-After
   (refused by load shedding), anything else (an error).

Targets: accepted p99 <= 2x the unloaded p99, refusals answered fast, 0 other errors, and every
example taught during the overload stored and learned afterwards. The client runs on the same
machine and its CPU is part of the load: the printed client CPU share says how much.

The open-loop senders run in ``--sender-processes`` processes (threads split between them): in
one Python process, 48 sender threads queue for one GIL, and a thread whose answer has arrived
waits its turn (the interpreter's switch interval is 5 ms) before it can take the time, so the
load generator's own queue was being measured as server latency.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from service.cli.client import json_examples, multipart_views
from tooling.bench.common import (
    BenchServer,
    add_env_argument,
    coil20_views,
    latency_summary,
    print_table,
    real_server,
    server_env,
    write_json,
)

P99_RATIO_TARGET = 2.0


def _body(views: list[bytes]) -> tuple[bytes, str]:
    request = httpx.Request("POST", "http://x/v1/recognize", files=multipart_views(views))
    return request.read(), request.headers["Content-Type"]


def _closed_loop(
    url: str, headers: dict[str, str], bodies: list[tuple[bytes, str]], clients: int, s: float
) -> float:
    done = [0] * clients
    stop = time.monotonic() + s

    def client(i: int) -> None:
        with httpx.Client(base_url=url, headers=headers, timeout=30) as c:
            n = 0
            while time.monotonic() < stop:
                content, media = bodies[(i + n) % len(bodies)]
                r = c.post("/v1/recognize", content=content, headers={"Content-Type": media})
                done[i] += r.status_code == 200
                n += 1

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(done) / s


def _open_loop(
    url: str,
    headers: dict[str, str],
    bodies: list[tuple[bytes, str]],
    rate: float,
    senders: int,
    seconds: float,
    start: float | None = None,
    phase: float = 0.0,
) -> dict[str, list[Any]]:
    """``senders`` threads, each firing at ``rate / senders`` per second on its own schedule
    (sent at once when behind: the offered load does not wait for answers), from ``start``
    (``time.monotonic()``, which all processes share on Linux; default: in 0.2 s). ``phase``
    (0 to 1) shifts every schedule by that share of one sender's gap between requests, so that
    several processes' senders interleave."""
    out: dict[str, list[Any]] = {"accepted": [], "refused": [], "errors": []}
    lock = threading.Lock()
    start = time.monotonic() + 0.2 if start is None else start
    period = senders / rate

    def sender(i: int) -> None:
        slot = start + period * (i + phase) / senders
        n = 0
        with httpx.Client(base_url=url, headers=headers, timeout=30) as c:
            while slot < start + seconds:
                wait = slot - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                content, media = bodies[(i + n) % len(bodies)]
                t0 = time.monotonic()
                value: float | str
                try:
                    r = c.post("/v1/recognize", content=content, headers={"Content-Type": media})
                    ms = (time.monotonic() - t0) * 1000
                    if r.status_code == 200:
                        kind, value = "accepted", ms
                    elif r.status_code == 503 and r.headers.get("Retry-After"):
                        kind, value = "refused", ms
                    else:
                        kind, value = "errors", f"{r.status_code}: {r.text[:120]}"
                except httpx.HTTPError as exc:
                    kind, value = "errors", f"{type(exc).__name__}: {exc}"
                with lock:
                    out[kind].append(value)
                slot += period
                n += 1

    threads = [threading.Thread(target=sender, args=(i,)) for i in range(senders)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def _open_loop_in_processes(
    url: str,
    headers: dict[str, str],
    bodies: list[tuple[bytes, str]],
    rate: float,
    senders: int,
    seconds: float,
    processes: int,
) -> tuple[dict[str, list[Any]], float, float]:
    """:func:`_open_loop` split over ``processes`` spawned processes, all starting together.

    Returns (the merged answers, the start time, the senders' CPU seconds)."""
    processes = max(1, min(processes, senders))
    share = [senders // processes + (i < senders % processes) for i in range(processes)]
    before = os.times()
    context = multiprocessing.get_context("spawn")  # this process has threads: no fork
    with ProcessPoolExecutor(processes, mp_context=context) as pool:
        # Late enough for every worker to have started and imported (about 0.5 s of CPU
        # each); a late one would fire its missed requests at once, a burst no server sees.
        start = time.monotonic() + 3.0 + 0.5 * processes
        futures = [
            pool.submit(
                _open_loop,
                url,
                headers,
                bodies,
                rate * n / senders,
                n,
                seconds,
                start,
                i / processes,
            )
            for i, n in enumerate(share)
        ]
        parts = [f.result() for f in futures]
    after = os.times()
    cpu = (after.children_user - before.children_user) + (
        after.children_system - before.children_system
    )
    merged: dict[str, list[Any]] = {"accepted": [], "refused": [], "errors": []}
    for part in parts:
        for kind, values in part.items():
            merged[kind].extend(values)
    return merged, start, cpu


@dataclass
class _Overload:
    """What one run measured: the phases' raw figures, before rounding."""

    unloaded_ms: list[float]
    capacity: float
    answers: dict[str, list[Any]]
    seconds: float
    taught: list[int]
    stored: int
    failed_jobs: int

    @property
    def offered(self) -> int:
        return sum(len(self.answers[kind]) for kind in ("accepted", "refused", "errors"))

    @property
    def p99_ratio(self) -> float | None:
        """Accepted p99 over unloaded p99 (None when nothing was accepted)."""
        if not self.answers["accepted"]:
            return None
        accepted = latency_summary(self.answers["accepted"])
        return accepted["p99"] / latency_summary(self.unloaded_ms)["p99"]

    @property
    def target_met(self) -> bool:
        ratio = self.p99_ratio
        return (
            ratio is not None
            and ratio <= P99_RATIO_TARGET
            and not self.answers["errors"]
            and self.stored == len(self.taught)
            and set(self.taught) <= {202}
            and self.failed_jobs == 0
        )


def _teach_first(client: httpx.Client, root: Path, objects: list[int]) -> None:
    """Teach each object three COIL-20 triplets, waiting for each learning job."""
    for obj in objects:
        body = {
            "label": f"obj{obj}",
            "examples": json_examples([coil20_views(root, obj, s) for s in (0, 6, 12)]),
        }
        client.post("/v1/teach?wait=true", json=body).raise_for_status()


def _unloaded_ms(
    client: httpx.Client, bodies: list[tuple[bytes, str]], requests: int
) -> list[float]:
    """Latencies of ``requests`` sequential recognize requests, after 5 warm-up ones."""
    for content, media in bodies[:5]:  # warm-up
        client.post("/v1/recognize", content=content, headers={"Content-Type": media})
    unloaded = []
    for i in range(requests):
        content, media = bodies[i % len(bodies)]
        t0 = time.monotonic()
        r = client.post("/v1/recognize", content=content, headers={"Content-Type": media})
        r.raise_for_status()
        unloaded.append((time.monotonic() - t0) * 1000)
    return unloaded


def _example_counts(client: httpx.Client) -> dict[str, int]:
    return {
        c["name"]: c["example_count"] for c in client.get("/v1/categories").json()["categories"]
    }


@contextmanager
def _teaching(server: BenchServer, root: Path, objects: list[int]) -> Iterator[list[int]]:
    """A teacher storing one example a second while the block runs (learning must not lose
    anything while recognize is shed); yields the status codes of its teaches."""
    taught: list[int] = []
    stop = threading.Event()

    def teacher() -> None:
        with server.client() as c:
            n = 0
            while not stop.is_set():
                obj = objects[n % len(objects)]
                body = {
                    "label": f"obj{obj}",
                    "examples": json_examples([coil20_views(root, obj, 15 + n % 8)]),
                }
                taught.append(c.post("/v1/teach", json=body).status_code)
                n += 1
                stop.wait(1.0)

    teach_thread = threading.Thread(target=teacher)
    teach_thread.start()
    try:
        yield taught
    finally:
        stop.set()
        teach_thread.join()


def _wait_for_jobs(client: httpx.Client, timeout_s: float) -> None:
    """Until no learning job is queued or running (at most ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while (
        client.get("/v1/jobs?status=queued").json()["jobs"]
        or client.get("/v1/jobs?status=running").json()["jobs"]
    ):
        if time.monotonic() > deadline:
            break
        time.sleep(0.5)


def _measure(
    args: argparse.Namespace,
    server: BenchServer,
    client: httpx.Client,
    root: Path,
    objects: list[int],
    bodies: list[tuple[bytes, str]],
) -> tuple[_Overload, float, float]:
    """The three phases on ``server``: (the figures, the overload's start, the senders' CPU
    seconds)."""
    _teach_first(client, root, objects)
    server.wait_active(client, len(objects) - 1)
    unloaded = _unloaded_ms(client, bodies, args.requests)
    capacity = _closed_loop(
        server.url, server.headers, bodies, args.capacity_clients, args.capacity_s
    )
    before = _example_counts(client)
    with _teaching(server, root, objects) as taught:
        over, t_over, sender_cpu = _open_loop_in_processes(
            server.url,
            server.headers,
            bodies,
            args.offered_per_s or args.factor * capacity,
            args.senders,
            args.duration_s,
            args.sender_processes,
        )
        over_s = time.monotonic() - t_over
    # Everything taught during the overload is stored and then learned.
    _wait_for_jobs(client, 300)
    after = _example_counts(client)
    failed = len(client.get("/v1/jobs?status=failed").json()["jobs"])
    stored = sum(after.values()) - sum(before.values())
    measured = _Overload(unloaded, capacity, over, over_s, taught, stored, failed)
    return measured, t_over, sender_cpu


def _figures(m: _Overload) -> dict[str, Any]:
    ratio = m.p99_ratio
    return {
        "unloaded_ms": latency_summary(m.unloaded_ms),
        "capacity_per_s": round(m.capacity, 1),
        "offered_per_s": round(m.offered / m.seconds, 1),
        "accepted": len(m.answers["accepted"]),
        "refused": len(m.answers["refused"]),
        "errors": len(m.answers["errors"]),
        "error_samples": m.answers["errors"][:5],
        "accepted_ms": latency_summary(m.answers["accepted"]),
        "refused_ms": latency_summary(m.answers["refused"]),
        "accepted_p99_ratio": None if ratio is None else round(ratio, 2),
        "taught_during_overload": len(m.taught),
        "teach_answers": sorted(set(m.taught)),
        "examples_stored": m.stored,
        "failed_jobs": m.failed_jobs,
    }


def _print_figures(m: _Overload) -> None:
    un = latency_summary(m.unloaded_ms)
    acc = latency_summary(m.answers["accepted"])
    ref = latency_summary(m.answers["refused"])
    ratio = m.p99_ratio
    per_s = m.offered / m.seconds
    counts = [len(m.answers[kind]) for kind in ("accepted", "refused", "errors")]
    print_table(
        ["figure", "value"],
        [
            ["unloaded p50 / p99 ms", f"{un['p50']:.1f} / {un['p99']:.1f}"],
            ["capacity (closed loop)", f"{m.capacity:.1f}/s"],
            ["offered", f"{per_s:.1f}/s ({per_s / m.capacity:.1f}x)"],
            ["accepted / refused / errors", " / ".join(str(n) for n in counts)],
            ["accepted p50 / p99 ms", f"{acc.get('p50', 0):.1f} / {acc.get('p99', 0):.1f}"],
            ["accepted p99 / unloaded p99", f"{ratio:.2f}x (target <= 2x)" if ratio else "-"],
            ["refused p50 / p99 ms", f"{ref.get('p50', 0):.1f} / {ref.get('p99', 0):.1f}"],
            ["taught during overload / stored", f"{len(m.taught)} / {m.stored}"],
        ],
    )
    print("target:", "met" if m.target_met else "MISSED")


def run(args: argparse.Namespace) -> int:
    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    objects = list(range(1, args.categories + 1))
    bodies = [_body(coil20_views(root, objects[i % len(objects)], 3 + i % 20)) for i in range(40)]
    env = server_env(args.env)
    result: dict[str, Any] = {"load_before": os.getloadavg()[0], "server_env": env}
    cpu0 = time.process_time()
    with real_server(env) as server, server.client() as client:
        measured, t_over, sender_cpu = _measure(args, server, client, root, objects, bodies)
    cpu = time.process_time() - cpu0 + sender_cpu
    result.update(_figures(measured))
    result["client_cpu_share_of_machine"] = round(cpu / (time.monotonic() - t_over) / 2, 2)
    result["target_met"] = measured.target_met
    _print_figures(measured)
    write_json(args.out, result)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-20", help="COIL-20 folder")
    p.add_argument("--categories", type=int, default=5, help="COIL-20 objects taught first")
    p.add_argument("--requests", type=int, default=300, help="unloaded sequential requests")
    p.add_argument(
        "--capacity-clients", type=int, default=8, help="closed-loop clients measuring capacity"
    )
    p.add_argument("--capacity-s", type=float, default=8.0, help="seconds of the capacity phase")
    p.add_argument("--factor", type=float, default=2.0, help="offered load / capacity")
    p.add_argument(
        "--offered-per-s",
        type=float,
        default=None,
        help="offer this rate instead of --factor x capacity: for a setting that sheds part of "
        "the capacity phase too, offer 2x the capacity measured without it",
    )
    p.add_argument("--senders", type=int, default=48, help="open-loop sender threads")
    p.add_argument(
        "--sender-processes",
        type=int,
        default=4,
        help="processes the sender threads are split between (1: all in this process)",
    )
    p.add_argument("--duration-s", type=float, default=10.0, help="seconds of overload")
    add_env_argument(p)
    p.add_argument("--out", default=None, help="write the figures as JSON here")
