"""``den3d loadtest``: a robot fleet's recognize stream while the service learns (loopback only).

Starts ``den3d serve`` (API + its learning worker) on 127.0.0.1 with a temporary SQLite
database (the shared :func:`tooling.bench.common.real_server`), teaches ``--categories`` COIL-20
objects, then runs ``--robots`` simulated robots, each sending one recognize per camera frame
at ``--hz`` (a robot waits for its answer; a frame whose slot has passed is counted as
*missed*, not sent late, as a real camera pipeline drops frames). Phases:

1. **idle**: ``--idle-s`` seconds of recognize traffic only;
2. **learning**: ``--cycles`` teach+learn cycles, each teaching one new category (one JSON
   teach of ``--examples`` triplets) and lasting until the API answers with the version that
   job produced; the robots keep streaming throughout.

Every request is classified by the phase it was *sent* in. The table and the JSON
(``--out``, default ``docs/bench/loadtest.json``) give per phase: requests, errors (non-200 or
transport), p50 / p99 / max latency, achieved rate, missed frames and the share of offered
frames served (a frame is offered when its slot comes, served when it was answered 200), plus
each cycle's teach-to-active seconds. "targets met" is printed only when every target of
:func:`check_targets` holds: at least :data:`SERVED_TARGET` of the offered frames served in
each phase, no errors, and p99 while learning at most :data:`P99_TARGET_RATIO` x idle; each is
printed met / missed. Bounded: the request loop stops after the last cycle (or ``--max-s``),
and only loopback is used.

The multipart bodies are encoded once, before the robots start: a robot is another machine,
and these cores should not spend the load generator's time re-encoding the same bytes.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from service.cli.client import json_examples, multipart_views
from tooling.bench.common import (
    BenchServer,
    coil20_views,
    latency_summary,
    print_table,
    real_server,
    write_json,
)

#: What the issue sets as acceptable: p99 during learning within this factor of idle.
P99_TARGET_RATIO = 2.0
#: ... and at least this share of the offered frames served, idle and while learning.
SERVED_TARGET = 0.97
DEFAULT_OUT = "docs/bench/loadtest.json"


@dataclass
class Sample:
    sent: float  # time.monotonic() when sent
    ms: float
    ok: bool
    robot: int


@dataclass(frozen=True)
class Frame:
    """One camera frame as a ready multipart body."""

    content: bytes
    content_type: str

    @classmethod
    def encode(cls, views: list[bytes]) -> Frame:
        request = httpx.Request("POST", "http://x/v1/recognize", files=multipart_views(views))
        return cls(request.read(), request.headers["Content-Type"])


@dataclass
class Robot:
    """One simulated robot: a camera at ``hz`` and a closed-loop client."""

    index: int
    url: str
    headers: dict[str, str]
    frames: list[Frame]
    hz: float
    stop: threading.Event
    samples: list[Sample] = field(default_factory=list)
    missed: list[float] = field(default_factory=list)  # slot times of dropped frames
    errors: list[str] = field(default_factory=list)

    def run(self) -> None:
        period = 1.0 / self.hz
        # Robots start out of phase, as independent cameras would.
        slot = time.monotonic() + period * self.index / 4
        frame = 0
        with httpx.Client(base_url=self.url, headers=self.headers, timeout=30) as client:
            while not self.stop.is_set():
                now = time.monotonic()
                if now < slot:
                    self.stop.wait(slot - now)
                    continue
                while slot + period <= now:  # slots that passed while we waited: dropped
                    self.missed.append(slot)
                    slot += period
                body = self.frames[frame % len(self.frames)]
                frame += 1
                sent = time.monotonic()
                ok = False
                try:
                    r = client.post(
                        "/v1/recognize",
                        content=body.content,
                        headers={"Content-Type": body.content_type},
                    )
                    ok = r.status_code == 200
                    if not ok:
                        self.errors.append(f"{r.status_code}: {r.text[:200]}")
                except httpx.HTTPError as exc:
                    self.errors.append(f"{type(exc).__name__}: {exc}")
                self.samples.append(Sample(sent, (time.monotonic() - sent) * 1000, ok, self.index))
                slot += period


def teach_cycle(
    client: httpx.Client, root: Path, obj: int, examples: int, timeout_s: float
) -> dict[str, Any]:
    """Teach COIL-20 object ``obj`` in one request; wait until the API serves the result."""
    t0 = time.monotonic()
    body = {
        "label": f"obj{obj}",
        "examples": json_examples([coil20_views(root, obj, s) for s in range(examples)]),
    }
    r = client.post("/v1/teach", json=body)
    r.raise_for_status()
    job_id = r.json()["job_id"]
    deadline = t0 + timeout_s
    job: dict[str, Any] = {}
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed"):
            break
        time.sleep(0.05)
    else:
        raise SystemExit(f"learning job {job_id} did not finish in {timeout_s:.0f} s")
    if job["status"] != "succeeded" or job.get("result_version") is None:
        raise SystemExit(f"learning job {job_id} did not produce a version: {job}")
    version = int(job["result_version"])
    while time.monotonic() < deadline:
        if (client.get("/readyz").json().get("active_version") or 0) >= version:
            break
        time.sleep(0.01)
    end = time.monotonic()
    learn_s = (job.get("report") or {}).get("total_seconds")
    return {
        "category": f"obj{obj}",
        "version": version,
        "start": t0,
        "end": end,
        "teach_to_active_s": round(end - t0, 3),
        "worker_learn_s": round(float(learn_s), 3) if learn_s is not None else None,
    }


def phase_stats(samples: list[Sample], missed: list[float], seconds: float) -> dict[str, Any]:
    """Latency, rate and frame accounting of one phase: ``offered_frames`` = frames sent +
    frames missed; ``served_fraction`` = frames answered 200 / offered (None: none offered)."""
    ms = [s.ms for s in samples if s.ok]
    stats: dict[str, Any] = dict(latency_summary(ms))
    stats.pop("n", None)
    offered = len(samples) + len(missed)
    stats.update(
        requests=len(samples),
        errors=sum(not s.ok for s in samples),
        seconds=round(seconds, 2),
        rate_hz=round(len(samples) / seconds, 1) if seconds > 0 else 0.0,
        missed_frames=len(missed),
        offered_frames=offered,
        served_fraction=round(len(ms) / offered, 4) if offered else None,
    )
    return stats


def check_targets(
    idle: dict[str, Any], learning: dict[str, Any], ratio: float | None
) -> list[dict[str, Any]]:
    """Every target with its figure and ``met`` (False when the figure is missing: a phase
    with no traffic has not shown that it meets anything)."""
    out: list[dict[str, Any]] = []
    for name, phase in (("idle", idle), ("learning", learning)):
        served = phase.get("served_fraction")
        out.append(
            {
                "target": f"{name}: >= {SERVED_TARGET:.0%} of offered frames served",
                "value": served,
                "met": served is not None and served >= SERVED_TARGET,
            }
        )
        out.append(
            {
                "target": f"{name}: no errors",
                "value": phase.get("errors"),
                "met": phase.get("errors") == 0 and bool(phase.get("requests")),
            }
        )
    out.append(
        {
            "target": f"p99 learning / idle <= {P99_TARGET_RATIO:g}",
            "value": round(ratio, 2) if ratio is not None else None,
            "met": ratio is not None and ratio <= P99_TARGET_RATIO,
        }
    )
    return out


@dataclass
class _Traffic:
    """What the robots recorded, the cycles run and the phase clock (time.monotonic())."""

    robots: list[Robot]
    cycles: list[dict[str, Any]]
    start: float
    idle_end: float
    end: float


def run(args: argparse.Namespace) -> int:
    root = Path(args.data_dir)
    if not (root / "obj1__0.png").exists():
        raise SystemExit(f"COIL-20 images not found in {root}")
    if args.categories + args.cycles > 20:
        raise SystemExit("COIL-20 has 20 objects: --categories + --cycles must be at most 20")
    env = {"DEN3D_TORCH_THREADS": str(args.torch_threads)} if args.torch_threads else {}
    results: dict[str, Any] = {
        "config": {
            k: getattr(args, k)
            for k in ("robots", "hz", "idle_s", "cycles", "categories", "examples", "torch_threads")
        },
        # Figures from a busy machine are pessimistic: say how busy it was.
        "machine": {"cpus": os.cpu_count(), "load_average_before": os.getloadavg()},
    }
    if args.server_checkout:
        results["server_checkout"] = args.server_checkout
    with real_server(env, cwd=args.server_checkout) as server, server.client() as client:
        _teach_known(client, server, root, args.categories, args.max_s)
        traffic = _stream(client, server, root, args)
    ratio = _summarise(results, traffic)
    _print_summary(args, results, ratio)
    write_json(args.out, results)
    if args.out:
        print(f"wrote {args.out}")
    return 0


def _teach_known(
    client: httpx.Client, server: BenchServer, root: Path, categories: int, timeout_s: float
) -> None:
    """Known categories first, so recognize has a head to answer with."""
    for obj in range(1, categories + 1):
        body = {
            "label": f"obj{obj}",
            "examples": json_examples([coil20_views(root, obj, s) for s in range(4)]),
        }
        client.post("/v1/teach", json=body).raise_for_status()
    last = teach_cycle(client, root, categories, 1, timeout_s=timeout_s)
    server.wait_active(client, last["version"])


def _stream(
    client: httpx.Client, server: BenchServer, root: Path, args: argparse.Namespace
) -> _Traffic:
    """The robots' recognize stream: ``--idle-s`` idle, then the teach+learn cycles."""
    frames = [
        Frame.encode(coil20_views(root, 1 + i % args.categories, 12 + i % 12)) for i in range(24)
    ]
    stop = threading.Event()
    robots = [
        Robot(i, server.url, server.headers, frames[i:] + frames[:i], args.hz, stop)
        for i in range(args.robots)
    ]
    threads = [threading.Thread(target=r.run, name=f"robot-{r.index}") for r in robots]
    t_start = time.monotonic()
    for t in threads:
        t.start()
    cycles: list[dict[str, Any]] = []
    try:
        stop.wait(args.idle_s)
        t_idle_end = time.monotonic()
        for c in range(args.cycles):
            obj = args.categories + 1 + c
            cycles.append(teach_cycle(client, root, obj, args.examples, timeout_s=args.max_s))
            stop.wait(1.0)  # a short breather between cycles (counted as idle)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=60)
    return _Traffic(robots, cycles, t_start, t_idle_end, time.monotonic())


def _summarise(results: dict[str, Any], traffic: _Traffic) -> float | None:
    """Per-phase figures into ``results``; the p99 ratio learning / idle (None: no figure)."""
    robots, cycles = traffic.robots, traffic.cycles

    def in_learning(when: float) -> bool:
        return any(c["start"] <= when <= c["end"] for c in cycles)

    samples = [s for r in robots for s in r.samples]
    missed = [m for r in robots for m in r.missed]
    learning_s = sum(c["end"] - c["start"] for c in cycles)
    idle_s = (traffic.end - traffic.start) - learning_s
    idle = phase_stats(
        [s for s in samples if not in_learning(s.sent)],
        [m for m in missed if not in_learning(m)],
        idle_s,
    )
    learning = phase_stats(
        [s for s in samples if in_learning(s.sent)],
        [m for m in missed if in_learning(m)],
        learning_s,
    )
    ratio = (learning["p99"] / idle["p99"]) if idle.get("p99") and learning.get("p99") else None
    results["machine"]["load_average_after"] = os.getloadavg()
    targets = check_targets(idle, learning, ratio)
    results.update(
        idle=idle,
        learning=learning,
        p99_ratio_learning_over_idle=round(ratio, 2) if ratio is not None else None,
        p99_target_ratio=P99_TARGET_RATIO,
        served_target=SERVED_TARGET,
        targets=targets,
        meets_targets=all(t["met"] for t in targets),
        cycles=[{k: v for k, v in c.items() if k not in ("start", "end")} for c in cycles],
        first_idle_window_s=round(traffic.idle_end - traffic.start, 2),
        sample_errors=[e for r in robots for e in r.errors][:10],
    )
    return ratio


def _print_summary(args: argparse.Namespace, results: dict[str, Any], ratio: float | None) -> None:
    """The phase table, each cycle's teach-to-active and the p99 ratio against the target."""
    rows = [
        [
            name,
            p["requests"],
            p["errors"],
            p.get("p50", "-"),
            p.get("p99", "-"),
            p.get("max", "-"),
            p["rate_hz"],
            p["missed_frames"],
            "-" if p["served_fraction"] is None else f"{100 * p['served_fraction']:.1f} %",
        ]
        for name, p in (("idle", results["idle"]), ("learning", results["learning"]))
    ]
    print(f"{args.robots} robots x {args.hz:g} Hz recognize, {args.cycles} teach+learn cycles")
    print_table(
        [
            "phase",
            "requests",
            "errors",
            "p50 ms",
            "p99 ms",
            "max ms",
            "req/s",
            "missed",
            "served",
        ],
        rows,
    )
    for c in results["cycles"]:
        print(
            f"  {c['category']}: teach-to-active {c['teach_to_active_s']} s "
            f"(worker {c['worker_learn_s']} s) -> v{c['version']}"
        )
    shown = "n/a" if ratio is None else f"{ratio:.2f}"
    print(f"p99 learning / idle = {shown} (target <= {P99_TARGET_RATIO:g})")
    for t in results["targets"]:
        print(f"  {'met' if t['met'] else 'MISSED':>6}  {t['target']}: {t['value']}")
    print(f"targets {'met' if results['meets_targets'] else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    """``den3d loadtest`` (service/cli/tools.py hands it the arguments after ``loadtest``)."""
    parser = argparse.ArgumentParser(
        prog="den3d loadtest", description=(__doc__ or "").split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-20", help="COIL-20 folder")
    p.add_argument("--robots", type=int, default=4, help="simulated robots (default 4)")
    p.add_argument("--hz", type=float, default=30.0, help="frames per second per robot")
    p.add_argument("--idle-s", type=float, default=10.0, help="seconds of idle traffic first")
    p.add_argument("--cycles", type=int, default=4, help="teach+learn cycles under load")
    p.add_argument("--categories", type=int, default=3, help="categories taught beforehand")
    p.add_argument("--examples", type=int, default=6, help="triplets per taught category")
    p.add_argument("--torch-threads", type=int, default=None, help="DEN3D_TORCH_THREADS")
    p.add_argument("--max-s", type=float, default=300.0, help="give up on a cycle after this")
    p.add_argument(
        "--server-checkout",
        default=None,
        help="start the server from this other den3d checkout (a before/after comparison)",
    )
    p.add_argument("--out", default=DEFAULT_OUT, help=f"JSON report (default {DEFAULT_OUT})")
