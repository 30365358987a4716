"""``den3d bench learn``: teach-to-active seconds as categories grow, and the worker's memory.

Starts ``den3d serve`` (with its learning worker) on loopback with a temporary SQLite database
and teaches categories 1, 2, 3, ... in order, each with one JSON ``teach?wait=true`` request of
``--examples`` view triplets. For every category it records

* **teach-to-active**: from sending the teach request until the API process answers with the
  version that job produced (``/readyz``'s active version; the API follows a new version within
  ``DEN3D_VERSION_POLL_S``), i.e. what a user waits before the new category is recognised;
* **learn**: the worker's own time for the job (the job report's ``total_seconds``);

and prints the figures for the milestone categories (default 2, 10, 50, 100) with a median over
a small window around each (``--window``), the worker's peak resident memory (``VmHWM`` from
``/proc``, else the peak of psutil samples) and, with ``--test-per-category``, top-1 accuracy of
the active model on held-out triplets of every category taught so far.

The last milestone against the 10th is also measured **paired** (on by default, ``--no-paired``
turns it off): the 10th category of the sequential run was taught minutes before the last, and
these machines' speed drifts by tens of per cent over minutes. So before the last milestone's
window a second server (its own database and worker) is taught categories 1..10-window; then
the two take turns, one teach each: the second server's categories 10-window+1..10 and the first
server's last window. ``last_vs_10th_paired`` is the ratio of the two windows' medians, both
measured in the same minutes.

Data: COIL-100 (``--data-dir``; triplets ``obj{N}__{A}``, ``+120``, ``+240``; training starts
A < 60, test starts A >= 60, as its README says), else the synthetic shape families
(models/evaluation/synthetic.py, at most 40 categories). Bounded: pick fewer milestones or
examples for a quick run (``--milestones 2,10 --examples 3``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

from service.cli.client import json_examples, multipart_views
from tooling.bench.common import milestones_arg, print_table, real_server, write_json

Triplet = list[bytes]
COIL100_TRAIN_STARTS = tuple(range(0, 60, 5))
COIL100_TEST_STARTS = tuple(range(60, 120, 5))


class Source:
    """Where training and test triplets come from: COIL-100 or the synthetic families."""

    def __init__(self, data_dir: Path, dataset: str) -> None:
        coil = (data_dir / "obj1__0.png").exists()
        if dataset == "coil-100" and not coil:
            raise SystemExit(f"COIL-100 not found in {data_dir}")
        self.kind = "coil-100" if coil and dataset != "synthetic" else "synthetic"
        self.root = data_dir
        self.max_categories = 100 if self.kind == "coil-100" else 40
        self._synthetic: dict[str, list[Any]] = {}
        if self.kind == "synthetic":
            from models.evaluation.synthetic import synthetic_dataset

            ds = synthetic_dataset(n_categories=40, n_instances=18)
            for sample in ds.samples:
                self._synthetic.setdefault(sample.category, []).append(sample)
            self._names = list(self._synthetic)

    def label(self, category: int) -> str:
        return f"obj{category}" if self.kind == "coil-100" else self._names[category - 1]

    def triplets(self, category: int, split: str, n: int) -> list[Triplet]:
        if self.kind == "coil-100":
            starts = COIL100_TRAIN_STARTS if split == "train" else COIL100_TEST_STARTS
            return [
                [(self.root / f"obj{category}__{a + 120 * k}.png").read_bytes() for k in range(3)]
                for a in starts[:n]
            ]
        samples = [s for s in self._synthetic[self.label(category)] if s.split == split]
        return [_png_views(s.render(128)) for s in samples[:n]]


def _png_views(views: Any) -> Triplet:
    from PIL import Image

    out = []
    for view in views:
        buf = io.BytesIO()
        Image.fromarray(view).save(buf, format="PNG")
        out.append(buf.getvalue())
    return out


class MemoryWatch:
    """Peak resident memory of one process: /proc VmHWM where there is one, and psutil samples."""

    def __init__(self, pid: int, interval_s: float = 0.05) -> None:
        import psutil

        self.pid = pid
        self.process = psutil.Process(pid)
        self.peak_sampled = 0
        self._stop = threading.Event()
        self._interval = interval_s
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        import psutil

        while not self._stop.is_set():
            try:
                self.peak_sampled = max(self.peak_sampled, self.process.memory_info().rss)
            except psutil.Error:
                return
            self._stop.wait(self._interval)

    def vm_hwm(self) -> int | None:
        """The kernel's own peak RSS (bytes), exact; None off Linux."""
        try:
            for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
        except OSError:
            return None
        return None

    def peak_mb(self) -> float:
        hwm = self.vm_hwm()
        return round(max(hwm or 0, self.peak_sampled) / 2**20, 1)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def accuracy(client: httpx.Client, source: Source, categories: int, per_category: int) -> float:
    """Top-1 of the active model on held-out triplets of categories 1..categories."""
    right = total = 0
    for c in range(1, categories + 1):
        for views in source.triplets(c, "test", per_category):
            r = client.post("/v1/recognize", files=multipart_views(views))
            r.raise_for_status()
            right += r.json()["label"] == source.label(c)
            total += 1
    return round(100.0 * right / max(1, total), 1)


def teach_one(
    client: httpx.Client, server: Any, source: Source, category: int, examples: int
) -> dict[str, Any]:
    body = {
        "label": source.label(category),
        "examples": json_examples(source.triplets(category, "train", examples)),
    }
    t0 = time.perf_counter()
    r = client.post("/v1/teach?wait=true", json=body)
    r.raise_for_status()
    answered = time.perf_counter()
    job = r.json().get("job") or {}
    if job.get("status") in ("queued", "running"):
        raise SystemExit(
            f"category {category}: the learning job is still {job['status']} after "
            "the server's DEN3D_TEACH_WAIT_TIMEOUT_S; is the worker running?"
        )
    if job.get("status") != "succeeded":
        raise SystemExit(
            f"category {category}: learning job ended {job.get('status')!r}: "
            f"{job.get('error') or job.get('message')}"
        )
    row: dict[str, Any] = {"category": category, "version": job.get("result_version")}
    if row["version"] is not None:
        server.wait_active(client, int(row["version"]))
        row["teach_to_active_s"] = round(time.perf_counter() - t0, 3)
        row["teach_answered_s"] = round(answered - t0, 3)
        report = job.get("report") or {}
        if "total_seconds" in report:
            row["learn_s"] = round(float(report["total_seconds"]), 3)
        if isinstance(report.get("stage_seconds"), dict):
            row["stage_s"] = report["stage_seconds"]
        row.update(_task_shape(report))
        row.update(_job_waits(job))
    return row


def _task_shape(report: dict[str, Any]) -> dict[str, Any]:
    """What the head learned on: training rows, units selected, each phase's seconds."""
    out: dict[str, Any] = {}
    if "n_train" in report:
        out["n_train"] = report["n_train"]
    if report.get("selected_units"):
        out["selected_units"] = report["selected_units"]
    phases = [p for p in report.get("phases") or [] if isinstance(p, dict) and "name" in p]
    if phases:
        out["phase_s"] = {p["name"]: round(float(p.get("seconds", 0.0)), 3) for p in phases}
    return out


def _job_waits(job: dict[str, Any]) -> dict[str, float]:
    """From the job's timestamps: how long it was queued, and how long it ran in the worker."""
    try:
        created, started, finished = (
            datetime.fromisoformat(str(job[k])) for k in ("created_at", "started_at", "finished_at")
        )
    except (KeyError, TypeError, ValueError):
        return {}
    return {
        "queued_s": round((started - created).total_seconds(), 3),
        "job_s": round((finished - started).total_seconds(), 3),
    }


def milestone_figures(rows: list[dict[str, Any]], milestone: int, window: int) -> dict[str, Any]:
    """The milestone's own figures and the median over categories milestone-window+1..milestone."""
    own = rows[milestone - 1]
    near = [r for r in rows[max(1, milestone - window) : milestone] if "teach_to_active_s" in r]
    out = dict(own)
    if near:
        out["median_teach_to_active_s"] = round(
            statistics.median(r["teach_to_active_s"] for r in near), 3
        )
        learn = [r["learn_s"] for r in near if "learn_s" in r]
        if learn:
            out["median_learn_s"] = round(statistics.median(learn), 3)
        out["window"] = [near[0]["category"], near[-1]["category"]]
    return out


def run(args: argparse.Namespace) -> int:
    source = Source(Path(args.data_dir), args.dataset)
    milestones = sorted(set(args.milestones))
    if milestones[0] < 2:
        raise SystemExit("--milestones: the first model exists from category 2 on")
    if milestones[-1] > source.max_categories:
        raise SystemExit(f"--milestones: {source.kind} has {source.max_categories} categories")
    if not 1 <= args.examples <= 12:
        raise SystemExit("--examples must be between 1 and 12 (training triplets per category)")
    env = {"DEN3D_BACKBONE_RUNTIME": args.runtime} if args.runtime else {}
    report: dict[str, Any] = {
        "command": " ".join(["den3d", *sys.argv[1:]]),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "dataset": source.kind,
        "examples_per_category": args.examples,
        "window": args.window,
        "env": env,
    }
    rows, milestones_out = _teach_categories(args, source, milestones, env, report)
    report["milestones"] = milestones_out
    report["per_category"] = rows
    last, tenth = _by_category(milestones_out, milestones[-1]), _by_category(milestones_out, 10)
    if last and tenth and "median_teach_to_active_s" in tenth and last is not tenth:
        report["last_vs_10th"] = round(
            last["median_teach_to_active_s"] / tenth["median_teach_to_active_s"], 2
        )
    paired = report.get("paired")
    if paired and paired.get("yardstick_median_s"):
        report["last_vs_10th_paired"] = round(
            paired["last_median_s"] / paired["yardstick_median_s"], 2
        )
    print()
    _print_milestones(milestones_out, args.window)
    if "last_vs_10th" in report:
        print(
            f"\nmedian teach-to-active, category {milestones[-1]} vs 10: {report['last_vs_10th']}x"
        )
    if "last_vs_10th_paired" in report:
        p = report["paired"]
        print(
            f"paired (taught in turns): categories {p['last_window']} {p['last_median_s']} s vs "
            f"a second server's {p['yardstick_window']} {p['yardstick_median_s']} s: "
            f"{report['last_vs_10th_paired']}x"
        )
    print(
        f"worker peak RSS {report['worker_peak_rss_mb']} MB; total {report['total_s']} s "
        f"({source.kind}, {args.examples} examples per category)"
    )
    write_json(args.out, report)
    if args.out:
        print(f"written to {args.out}")
    return 0


def _teach_categories(
    args: argparse.Namespace,
    source: Source,
    milestones: list[int],
    env: dict[str, str],
    report: dict[str, Any],
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Teach categories 1..last milestone on a real server: (per-category rows, milestones).

    Adds ``total_s``, the worker's ``worker_peak_rss_mb`` and, with ``args.paired``, ``paired``
    (the yardstick server's rows and both windows' medians) to ``report``."""
    rows: list[dict[str, Any]] = []
    last = milestones[-1]
    pair_from = last - args.window + 1 if args.paired and last - args.window >= 10 else None
    with contextlib.ExitStack() as stack:
        server = stack.enter_context(real_server(env))
        client = stack.enter_context(server.client(timeout_s=args.timeout_s))
        pid = server.worker_pid()
        if pid is None:
            raise SystemExit("the server started no learning worker (DEN3D_START_WORKER?)")
        watch = MemoryWatch(pid)
        milestones_out = []
        yardstick: Yardstick | None = None
        t_all = time.perf_counter()
        try:
            for category in range(1, last + 1):
                if category == pair_from:
                    yardstick = Yardstick(stack, env, args, source)
                if yardstick is not None:
                    yardstick.teach_next()
                rows.append(teach_one(client, server, source, category, args.examples))
                if category in milestones:
                    m = milestone_figures(rows, category, args.window)
                    m["worker_peak_rss_mb"] = watch.peak_mb()
                    if args.test_per_category:
                        m["top1_percent"] = accuracy(
                            client, source, category, args.test_per_category
                        )
                    milestones_out.append(m)
                    _progress(m)
        finally:
            watch.stop()
        report["total_s"] = round(time.perf_counter() - t_all, 1)
        report["worker_peak_rss_mb"] = watch.peak_mb()
        if yardstick is not None and milestones_out:
            report["paired"] = yardstick.figures(milestones_out[-1])
    return rows, milestones_out


class Yardstick:
    """A second server taught categories 1..10 while the first is taught its last window, one
    teach each in turn, so that the 10th and the last categories are timed in the same minutes.

    On creation it is taught categories 1..10-window (untimed figures, kept); then each
    :meth:`teach_next` teaches its next category, up to the 10th."""

    TENTH = 10

    def __init__(
        self,
        stack: contextlib.ExitStack,
        env: dict[str, str],
        args: argparse.Namespace,
        source: Source,
    ) -> None:
        self.window = args.window
        self.examples = args.examples
        self.source = source
        self.server = stack.enter_context(real_server(env))
        self.client = stack.enter_context(self.server.client(timeout_s=args.timeout_s))
        self.rows: list[dict[str, Any]] = []
        for category in range(1, self.TENTH - self.window + 1):
            self._teach(category)

    def _teach(self, category: int) -> None:
        self.rows.append(teach_one(self.client, self.server, self.source, category, self.examples))

    def teach_next(self) -> None:
        if len(self.rows) < self.TENTH:
            self._teach(len(self.rows) + 1)

    def figures(self, last: dict[str, Any]) -> dict[str, Any]:
        """The yardstick's 10th-category window and median (:func:`milestone_figures`) beside
        the last milestone's (``last``, the first server's), and the yardstick's rows."""
        tenth = milestone_figures(self.rows, self.TENTH, self.window)
        out: dict[str, Any] = {"yardstick_per_category": self.rows}
        if "median_teach_to_active_s" in tenth and "median_teach_to_active_s" in last:
            out.update(
                yardstick_window=tenth["window"],
                yardstick_median_s=tenth["median_teach_to_active_s"],
                last_window=last["window"],
                last_median_s=last["median_teach_to_active_s"],
            )
        return out


def _print_milestones(milestones_out: list[dict[str, Any]], window: int) -> None:
    print_table(
        [
            "category",
            "teach-to-active s",
            f"median (last {window}) s",
            "learn s",
            "median learn s",
            "top-1 %",
            "worker peak MB",
        ],
        [
            [
                m["category"],
                m.get("teach_to_active_s"),
                m.get("median_teach_to_active_s"),
                m.get("learn_s"),
                m.get("median_learn_s"),
                m.get("top1_percent", "-"),
                m["worker_peak_rss_mb"],
            ]
            for m in milestones_out
        ],
    )


def _by_category(items: list[dict[str, Any]], category: int) -> dict[str, Any] | None:
    return next((m for m in items if m["category"] == category), None)


def _progress(m: dict[str, Any]) -> None:
    print(
        f"category {m['category']}: teach-to-active {m.get('teach_to_active_s')} s "
        f"(median {m.get('median_teach_to_active_s')} s), worker peak "
        f"{m['worker_peak_rss_mb']} MB",
        flush=True,
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-100", help="COIL-100 folder")
    p.add_argument(
        "--dataset",
        choices=["auto", "coil-100", "synthetic"],
        default="auto",
        help="auto: COIL-100 when --data-dir has it, else synthetic (40 categories)",
    )
    p.add_argument(
        "--milestones",
        type=milestones_arg,
        default=[2, 10, 50, 100],
        help="categories whose figures are reported (all before them are taught)",
    )
    p.add_argument("--examples", type=int, default=5, help="training triplets per category")
    p.add_argument(
        "--window",
        type=int,
        default=5,
        help="median over this many categories up to each milestone",
    )
    p.add_argument(
        "--test-per-category",
        type=int,
        default=2,
        help="held-out triplets per category for top-1 at milestones (0: skip)",
    )
    p.add_argument(
        "--paired",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also time the last window against a second server's categories 10-window+1..10, "
        "taught in turns with it (the ratio both measured in the same minutes)",
    )
    p.add_argument("--runtime", default=None, help="DEN3D_BACKBONE_RUNTIME for the server")
    p.add_argument("--timeout-s", type=float, default=300.0, help="per request")
    p.add_argument("--out", default="docs/bench/learn.json", help="JSON results file")
