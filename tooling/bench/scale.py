"""``den3d bench scale``: how den3d's costs grow from 10 to 1,000 categories.

Starts ``den3d serve`` (API and learning worker) on loopback with a temporary SQLite database and
teaches categories through the real HTTP API up to the last milestone (default 10, 100, 500,
1000). The categories before each milestone's window are taught **in bulk** (one ``teach``
request per category, without ``wait``; the worker coalesces the pending examples into a few
jobs), so the run takes minutes, not the hours 1,000 one-by-one tasks would; the last
``--window`` categories before every milestone are taught **one by one** (``teach?wait=true``)
and their teach-to-active seconds are what is reported. At every milestone it records

* **teach-to-active** (median over the window): from sending the teach until the API answers
  with the version that job produced;
* **learn** (the worker's own seconds for the job) and **rehearsal rows replayed** per task (the
  job report's ``rehearsal``), and the task's training rows;
* **worker peak memory** (``VmHWM`` of the worker process: a high-water mark since it started);
* **head parameters** and **hidden units** of the active version;
* **the head's share of recognize time** (``timings_ms`` of ``--recognize`` single recognize
  calls: head and novelty milliseconds against the server's total);
* **version size** in the database (head and novelty blobs of the newest version) and the
  **database size** (file plus WAL);
* **accuracy on held-out rows**: the active version's own gating evaluation (every
  ``DEN3D_HOLDOUT_EVERY``-th taught example is held out, never trained on) and top-1 of real
  recognize calls on ``--test-per-category`` test triplets of up to ``--test-categories``
  categories spread over all taught so far;
* **the nearest class mean on the same features** (``ncm top-1``): cosine to the class means of
  the L2-normalised training rows the head learned (split ``train``; the gate's held-out rows
  are not among them), scored on the features stored with the recognitions those test
  triplets were answered from. Both are read from the benchmark's database, so den and the
  class mean see exactly the same rows, embedded once by the server;
* **expansions**: the tasks whose report says the head expanded (bulk jobs included), beside
  the hidden units of the active version.

Data: categories 1-100 are **real COIL-100 objects** (training starts < 60 degrees, test
starts >= 60, as its README says); beyond 100, category ``100 * v + o`` is object ``o``
**transformed** by variant ``v``, generated here from the same photographs: every view rotated
in the image plane by 0/90/180/270 degrees, inverted or not, red-tinted or not (16 variants, so
at most 1,600 categories; the variants come in that order, so 1,000 categories use rotations and
inversions of every object plus the tinted upright and 90-degree ones). A channel permutation
was tried first and dropped: 58 of the 100 objects are nearly grey, so their permuted variants
were pixel-identical categories (684 pairs with a mean difference under 6/255); with these
transforms 1 object has such pairs (a round one, under rotation). Accuracy is reported for the
real 100 and for all categories. Without COIL-100 the command refuses (the synthetic shape
families stop at 40 categories).
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from functools import lru_cache
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.cli.client import json_examples, multipart_views
from storage import example_repository, model_repository, recognition_repository
from storage.db import copy_sqlite_file, make_engine, make_session_factory
from storage.tables import Split
from tooling.bench.common import (
    add_env_argument,
    milestones_arg,
    print_table,
    real_server,
    server_env,
    write_json,
)
from tooling.bench.learn import COIL100_TEST_STARTS, COIL100_TRAIN_STARTS, MemoryWatch

Triplet = list[bytes]
OBJECTS = 100
RECOGNIZE_WARM_UP = 5
RECOGNIZE_SETTLE_S = 2.0
TEACH_RETRIES = 10
#: Longest wait for the test recognitions to reach the database (they are stored write-behind).
STORED_RECOGNITIONS_WAIT_S = 15.0
#: (quarter turns, inverted, tinted) per variant; variant 0 is the photograph itself.
VARIANTS: tuple[tuple[int, bool, bool], ...] = tuple(
    (turns, inverted, tinted)
    for tinted in (False, True)
    for inverted in (False, True)
    for turns in range(4)
)
TINT = np.array([1.0, 0.45, 0.45], dtype=np.float32)
MAX_CATEGORIES = OBJECTS * len(VARIANTS)


class ScaleSource:
    """COIL-100 photographs (categories 1-100) and their transformed variants (101-1,600)."""

    def __init__(self, data_dir: Path) -> None:
        if not (data_dir / "obj1__0.png").exists():
            raise SystemExit(
                f"COIL-100 not found in {data_dir} (--data-dir); the scale bench needs its "
                "photographs for the first 100 categories and the transformed ones after them"
            )
        self.root = data_dir

    @staticmethod
    def split(category: int) -> tuple[int, int]:
        """(object 1-100, variant 0-15) of a category number 1-1,600."""
        return (category - 1) % OBJECTS + 1, (category - 1) // OBJECTS

    def label(self, category: int) -> str:
        obj, variant = self.split(category)
        return f"obj{obj}" if variant == 0 else f"obj{obj}-v{variant}"

    def triplets(self, category: int, split: str, n: int) -> list[Triplet]:
        obj, variant = self.split(category)
        starts = COIL100_TRAIN_STARTS if split == "train" else COIL100_TEST_STARTS
        return [
            [self._view(obj, a + 120 * k, variant) for k in range(3)] for a in _spread(starts, n)
        ]

    def _view(self, obj: int, angle: int, variant: int) -> bytes:
        data = (self.root / f"obj{obj}__{angle}.png").read_bytes()
        return data if variant == 0 else _transformed(data, variant)


def _spread(starts: tuple[int, ...], n: int) -> list[int]:
    """``n`` of ``starts`` spread over the whole range (not the first n angles)."""
    if n >= len(starts):
        return list(starts)
    idx = np.linspace(0, len(starts) - 1, n).round().astype(int)
    return [starts[i] for i in idx]


@lru_cache(maxsize=4096)
def _transformed(png: bytes, variant: int) -> bytes:
    from PIL import Image

    turns, inverted, tinted = VARIANTS[variant]
    rgb = np.rot90(np.asarray(Image.open(io.BytesIO(png)).convert("RGB")), turns)
    if tinted:
        rgb = (rgb * TINT).astype(np.uint8)
    if inverted:
        rgb = 255 - rgb
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG")
    return buf.getvalue()


def _teach(
    client: httpx.Client, source: ScaleSource, category: int, examples: int, wait: bool
) -> dict[str, Any]:
    body = {
        "label": source.label(category),
        "examples": json_examples(source.triplets(category, "train", examples)),
    }
    for _ in range(TEACH_RETRIES):
        r = client.post("/v1/teach" + ("?wait=true" if wait else ""), json=body)
        if r.status_code != 503:  # busy (a SQLite write lock): retried as the answer says
            break
        time.sleep(float(r.headers.get("Retry-After", "1")))
    if r.status_code >= 400:
        raise SystemExit(f"teach of category {category} answered {r.status_code}: {r.text}")
    return dict(r.json())


def _wait_job(client: httpx.Client, job_id: str, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed"):
            return dict(job)
        if time.monotonic() > deadline:
            raise SystemExit(f"job {job_id} still {job['status']} after {timeout_s:.0f} s")
        time.sleep(0.2)


def _checked(job: dict[str, Any], what: str) -> dict[str, Any]:
    if job.get("status") != "succeeded":
        raise SystemExit(f"{what}: job ended {job.get('status')!r}: {job.get('message')}")
    return job


def _activate_if_held(client: httpx.Client, job: dict[str, Any]) -> bool:
    """A bulk job's version the gate held (many new categories at once can look like a drop)
    is activated, and said so: the bench measures cost, the gate is measured elsewhere."""
    version = job.get("result_version")
    if version is None:
        return False
    model = client.get(f"/v1/models/{version}").json()
    if model.get("decision") not in ("held", "candidate"):
        return False
    print(f"  version {version} was {model['decision']}: activating it", flush=True)
    r = client.post(f"/v1/models/{version}/activate")
    if r.status_code >= 400:
        raise SystemExit(f"activate {version}: {r.status_code} {r.text}")
    return True


def _bulk(
    client: httpx.Client,
    server: Any,
    source: ScaleSource,
    categories: range,
    examples: int,
    timeout_s: float,
) -> dict[str, Any]:
    """Teach ``categories`` without waiting, then wait for every job they queued."""
    if not categories:
        return {}
    t0 = time.perf_counter()
    jobs: list[str] = []
    for c in categories:
        job_id = _teach(client, source, c, examples, wait=False)["job_id"]
        if not jobs or jobs[-1] != job_id:
            jobs.append(job_id)
    taught_s = time.perf_counter() - t0
    expanded = 0
    for job_id in jobs:
        job = _checked(_wait_job(client, job_id, timeout_s), f"bulk job {job_id}")
        expanded += bool((job.get("report") or {}).get("expanded"))
        _activate_if_held(client, job)
    last = _wait_job(client, jobs[-1], timeout_s)
    if last.get("result_version") is not None:
        server.wait_active(client, int(last["result_version"]))
    return {
        "categories": [categories.start, categories.stop - 1],
        "jobs": len(jobs),
        "expanded_jobs": expanded,
        "teach_requests_s": round(taught_s, 1),
        "total_s": round(time.perf_counter() - t0, 1),
    }


def _one_by_one(
    client: httpx.Client,
    server: Any,
    source: ScaleSource,
    category: int,
    examples: int,
    timeout_s: float,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    answer = _teach(client, source, category, examples, wait=True)
    job = answer.get("job") or {}
    if job.get("status") in ("queued", "running"):  # longer than DEN3D_TEACH_WAIT_TIMEOUT_S
        job = _wait_job(client, answer["job_id"], timeout_s)
    job = _checked(job, f"category {category}")
    held = _activate_if_held(client, job)
    version = int(job["result_version"])
    t_done = time.perf_counter()
    server.wait_active(client, version)
    t_active = time.perf_counter()
    report = job.get("report") or {}
    rehearsal = report.get("rehearsal") or {}
    return {
        "category": category,
        "version": version,
        "teach_to_active_s": round(t_active - t0, 3),
        "learn_s": round(float(report.get("total_seconds", float("nan"))), 3),
        # Where the time went: the worker's stages (its report), the job row's claim-to-finish
        # (stages + writing the version), and the API's load of the new version after it.
        "stage_seconds": report.get("stage_seconds"),
        "job_s": _job_seconds(job),
        "reload_s": round(t_active - t_done, 3),
        "novelty_bank": report.get("novelty_bank"),
        "rehearsal_rows": int(sum(rehearsal.values())),
        "rehearsed_categories": len(rehearsal),
        "train_rows": report.get("n_train"),
        "expanded": bool(report.get("expanded")),
        "replayed_categories": report.get("replayed_categories"),
        "held": held,
    }


def _copy_database(source: Path, target: Path) -> None:
    """A consistent copy of the running server's SQLite file."""
    copy_sqlite_file(source, target)
    print(f"database copied to {target}", flush=True)


def _job_seconds(job: dict[str, Any]) -> float | None:
    """Claim to finish of a job row (ISO timestamps), None when one is missing."""
    started, finished = job.get("started_at"), job.get("finished_at")
    if not started or not finished:
        return None
    span = datetime.fromisoformat(finished) - datetime.fromisoformat(started)
    return round(span.total_seconds(), 3)


def _recognize_share(client: httpx.Client, source: ScaleSource, n: int) -> dict[str, Any]:
    """Median head / novelty milliseconds of ``n`` single recognize calls, and their share of
    the median latency the client sees."""
    head, novelty, wall = [], [], []
    stages: dict[str, list[float]] = {}
    triplets = [source.triplets(1 + i % OBJECTS, "test", 1)[0] for i in range(n)]
    # The milestone's last version was just loaded by the API (and the old one freed): a few
    # calls not counted, and a moment for both processes to go idle, measure the steady state.
    for views in triplets[:RECOGNIZE_WARM_UP]:
        client.post("/v1/recognize", files=multipart_views(views)).raise_for_status()
    time.sleep(RECOGNIZE_SETTLE_S)
    for views in triplets:
        t0 = time.perf_counter()
        r = client.post("/v1/recognize", files=multipart_views(views))
        wall.append((time.perf_counter() - t0) * 1000)
        r.raise_for_status()
        t = r.json().get("timings_ms") or {}
        for name, ms in t.items():
            stages.setdefault(name, []).append(float(ms))
        head.append(float(t.get("head", 0.0)))
        novelty.append(float(t.get("novelty", 0.0)))
    med = statistics.median
    return {
        "recognize_p50_ms": round(med(wall), 2),
        "head_ms": round(med(head), 3),
        "novelty_ms": round(med(novelty), 3),
        "head_share_percent": round(100 * (med(head) + med(novelty)) / med(wall), 1),
        "timings_ms": {name: round(med(v), 3) for name, v in stages.items()},  # the server's
        "wall_ms": [round(v, 2) for v in wall],
    }


def _serve(
    client: httpx.Client, source: ScaleSource, version: int, timeout_s: float = 30.0
) -> None:
    """Activate ``version`` and wait until the API answers with it."""
    r = client.post(f"/v1/models/{version}/activate")
    if r.status_code >= 400:
        raise SystemExit(f"activate {version}: {r.status_code} {r.text}")
    deadline = time.monotonic() + timeout_s
    views = source.triplets(1, "test", 1)[0]
    while time.monotonic() < deadline:
        answer = client.post("/v1/recognize", files=multipart_views(views))
        if answer.status_code == 200 and answer.json().get("model_version") == version:
            return
        time.sleep(0.1)
    raise SystemExit(f"the API did not serve version {version} within {timeout_s:g} s")


def _interleaved_recognize(
    client: httpx.Client, source: ScaleSource, versions: dict[int, int], rounds: int, n: int
) -> dict[str, Any]:
    """Recognize p50 of each milestone's version, measured in turns at the end of the run.

    Milestones are minutes apart, and this machine's speed moves by up to 2x in minutes, so
    the p50s taken at each milestone compare two moments as much as two heads. Here the
    (pinned) milestone versions are activated in turn, ``rounds`` times (the order reversed
    every round), with ``n`` calls each; the newest is left active."""
    walls: dict[int, list[float]] = {m: [] for m in versions}
    order = sorted(versions)
    for r in range(rounds):
        for m in order if r % 2 == 0 else order[::-1]:
            _serve(client, source, versions[m])
            walls[m].extend(_recognize_share(client, source, n)["wall_ms"])
    _serve(client, source, versions[order[-1]])
    return {
        "rounds": rounds,
        "calls_per_round": n,
        "p50_ms": {str(m): round(statistics.median(w), 2) for m, w in walls.items()},
    }


@dataclass(frozen=True)
class TripletAnswer:
    """One test triplet recognize/batch answered: its true label, whether den's answer was
    right, and the recognition its features were stored with (None: not kept)."""

    label: str
    real: bool
    den_right: bool
    recognition_id: str | None


def _top1(
    client: httpx.Client,
    source: ScaleSource,
    db_path: Path,
    taught: int,
    per_category: int,
    most: int,
) -> dict[str, Any]:
    """Top-1 of recognize/batch on test triplets (the real categories, and a spread of all),
    and the nearest class mean's on the same triplets' stored features (:func:`_ncm_top1`)."""
    chosen = sorted(set(np.linspace(1, taught, min(most, taught)).round().astype(int).tolist()))
    items: list[tuple[int, Triplet]] = [
        (c, views) for c in chosen for views in source.triplets(c, "test", per_category)
    ]
    tested: list[TripletAnswer] = []
    for i in range(0, len(items), 16):
        chunk = items[i : i + 16]
        body = {"items": [{"views": json_examples([v])[0]["views"]} for _, v in chunk]}
        r = client.post("/v1/recognize/batch", json=body)
        r.raise_for_status()
        for (c, _), item in zip(chunk, r.json()["items"], strict=True):
            result = item.get("result") or {}
            label = source.label(c)
            tested.append(
                TripletAnswer(
                    label, c <= OBJECTS, result.get("label") == label, result.get("recognition_id")
                )
            )
    row = {
        "top1_percent": _percent([t.den_right for t in tested]),
        "top1_real_percent": _percent([t.den_right for t in tested if t.real]),
        "test_triplets": len(items),
    }
    row.update(_ncm_top1(db_path, tested))
    return row


def _percent(right: Sequence[bool]) -> float | None:
    return round(100 * float(np.mean(right)), 1) if right else None


def _ncm_top1(
    db_path: Path, tested: Sequence[TripletAnswer], wait_s: float = STORED_RECOGNITIONS_WAIT_S
) -> dict[str, Any]:
    """Top-1 of the nearest class mean on the features the server used: the class means of
    the training rows the head learned, scored on the stored features of ``tested``'s
    recognitions. A triplet whose recognition was not kept is left out (and counted)."""
    ids = [t.recognition_id for t in tested if t.recognition_id is not None]
    train, recognized = _stored_features(db_path, ids, wait_s)
    by_id = dict(zip(recognized.ids, recognized.features, strict=True))
    scored = [t for t in tested if t.recognition_id in by_id]
    right: list[bool] = []
    if scored and train:
        features = np.stack([by_id[t.recognition_id] for t in scored if t.recognition_id])
        right = ncm_right(train, features, [t.label for t in scored])
    real = [ok for t, ok in zip(scored, right, strict=True) if t.real] if right else []
    missing = len(tested) - len(scored)
    if missing:
        print(f"  ncm: {missing} test recognitions were not stored; left out", flush=True)
    return {
        "ncm_top1_percent": _percent(right),
        "ncm_top1_real_percent": _percent(real),
        "ncm_test_triplets": len(scored),
        "ncm_train_rows": int(sum(len(rows) for rows in train.values())),
    }


def ncm_right(
    train: Mapping[str, np.ndarray], features: np.ndarray, labels: Sequence[str]
) -> list[bool]:
    """Whether the nearest class mean (cosine on L2-normalised rows, the class means of the
    L2-normalised ``train`` rows; ``den3d evaluate``'s ``ncm``) answers each row's label."""
    from models.evaluation.methods import NcmMethod

    method = NcmMethod()
    method.learn(train)
    return [p == label for p, label in zip(method.predict(features), labels, strict=True)]


def _stored_features(
    db_path: Path, recognition_ids: Sequence[str], wait_s: float
) -> tuple[dict[str, np.ndarray], recognition_repository.RecognitionFeatures]:
    """The learned training rows per category, and the recognitions' features, from the
    benchmark's database: the recognitions are awaited up to ``wait_s`` (write-behind)."""
    engine = make_engine(f"sqlite:///{db_path}")
    try:
        sessions = make_session_factory(engine, read_only=True)
        deadline = time.monotonic() + wait_s
        while True:
            with sessions() as session:
                recognized = recognition_repository.load_features(session, recognition_ids)
            if len(recognized.ids) == len(set(recognition_ids)) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        identities = set(recognized.feature_identities)
        if len(identities) > 1:
            raise SystemExit(f"the test recognitions mix feature pipelines {sorted(identities)}")
        if not identities:
            return {}, recognized
        with sessions() as session:
            ids = example_repository.example_ids_by_category(
                session, identities.pop(), learned_only=True, split=Split.TRAIN.value
            )
            train = example_repository.load_features(
                session, [i for name in sorted(ids) for i in ids[name]]
            )
    finally:
        engine.dispose()
    return train, recognized


def _sizes(db_path: Path, version: int) -> dict[str, Any]:
    engine = make_engine(f"sqlite:///{db_path}")
    try:
        with make_session_factory(engine, read_only=True)() as session:
            blobs = model_repository.blob_sizes(session, version)
    finally:
        engine.dispose()
    head, novelty = blobs.head_bytes, blobs.novelty_bytes
    versions, all_blobs = blobs.versions, blobs.all_blob_bytes
    files = [db_path, db_path.with_name(db_path.name + "-wal")]
    size = sum(f.stat().st_size for f in files if f.exists())
    return {
        "version_head_mb": round(head / 2**20, 3),
        "version_novelty_mb": round(novelty / 2**20, 3),
        "versions": versions,
        "all_version_blobs_mb": round(all_blobs / 2**20, 1),
        "database_mb": round(size / 2**20, 1),
    }


def run(args: argparse.Namespace) -> int:
    source = ScaleSource(Path(args.data_dir))
    milestones = sorted(set(args.milestones))
    if milestones[0] < args.window + 2:
        raise SystemExit(f"--milestones: the first must be >= --window + 2 = {args.window + 2}")
    if milestones[-1] > MAX_CATEGORIES:
        raise SystemExit(f"--milestones: at most {MAX_CATEGORIES} categories")
    if not 1 <= args.examples <= len(COIL100_TRAIN_STARTS):
        raise SystemExit(f"--examples must be 1-{len(COIL100_TRAIN_STARTS)}")
    env = server_env(args.env)
    report: dict[str, Any] = {
        "command": " ".join(["den3d", *sys.argv[1:]]),
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "data": "COIL-100 photographs (1-100), rotated/inverted/tinted COIL-100 (101+)",
        "examples_per_category": args.examples,
        "window": args.window,
        "env": env,
        "load_average_at_start": [round(v, 2) for v in os.getloadavg()],
    }
    out: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    with real_server(env) as server, server.client(timeout_s=args.timeout_s) as client:
        pid = server.worker_pid()
        if pid is None:
            raise SystemExit("the server started no learning worker (DEN3D_START_WORKER?)")
        watch = MemoryWatch(pid)
        taught = 0
        expanded = 0
        try:
            for m in milestones:
                bulk = _bulk(
                    client, server, source, range(taught + 1, m - args.window + 1),
                    args.examples, args.timeout_s,
                )  # fmt: skip
                if bulk:
                    print(f"bulk {bulk}", flush=True)
                window = [
                    _one_by_one(client, server, source, c, args.examples, args.timeout_s)
                    for c in range(m - args.window + 1, m + 1)
                ]
                taught = m
                expanded += bulk.get("expanded_jobs", 0) + sum(w["expanded"] for w in window)
                row = _milestone(client, server, source, args, m, window, watch)
                row["expanded_jobs_total"] = expanded
                # kept whatever the retention policy says: the interleaved recognize uses it
                client.post(f"/v1/models/{row['version']}/pin").raise_for_status()
                row["bulk"] = bulk
                out.append(row)
                print(_progress(row), flush=True)
            if args.interleaved_rounds and len(out) > 1:
                report["recognize_interleaved"] = _interleaved_recognize(
                    client,
                    source,
                    {r["categories"]: r["version"] for r in out},
                    args.interleaved_rounds,
                    args.recognize,
                )
                print(f"recognize, interleaved: {report['recognize_interleaved']}", flush=True)
            if args.keep_database:
                _copy_database(server.workdir / "bench.db", Path(args.keep_database))
        finally:
            watch.stop()
    report["total_s"] = round(time.perf_counter() - t_all, 1)
    report["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    report["milestones"] = out
    report["ratios"] = _ratios(out, report.get("recognize_interleaved"))
    print()
    _print_table(out)
    for name, value in report["ratios"].items():
        print(f"{name}: {value}")
    write_json(args.out, report)
    if args.plot and out:
        _plot(out, Path(args.plot))
        print(f"plot written to {args.plot}")
    if args.out:
        print(f"written to {args.out}")
    return 0


def _milestone(
    client: httpx.Client,
    server: Any,
    source: ScaleSource,
    args: argparse.Namespace,
    m: int,
    window: list[dict[str, Any]],
    watch: MemoryWatch,
) -> dict[str, Any]:
    med = statistics.median
    last = window[-1]
    model = client.get(f"/v1/models/{last['version']}").json()
    evaluation = model.get("evaluation") or {}
    row: dict[str, Any] = {
        "categories": m,
        "version": last["version"],
        "median_teach_to_active_s": round(med(w["teach_to_active_s"] for w in window), 3),
        "median_learn_s": round(med(w["learn_s"] for w in window), 3),
        "rehearsal_rows": int(med(w["rehearsal_rows"] for w in window)),
        "train_rows": int(med(w["train_rows"] or 0 for w in window)),
        "expanded_in_window": sum(w["expanded"] for w in window),
        "held_in_window": sum(w["held"] for w in window),
        "replayed_categories": window[-1]["replayed_categories"],
        "worker_peak_rss_mb": watch.peak_mb(),
        "head_params": model.get("params"),
        "hidden_units": model.get("hidden_sizes"),
        "held_out_percent": _held_out(evaluation),
        "window": window,
    }
    row.update(_recognize_share(client, source, args.recognize))
    if args.test_per_category:
        row.update(
            _top1(
                client,
                source,
                server.workdir / "bench.db",
                m,
                args.test_per_category,
                args.test_categories,
            )
        )
    row.update(_sizes(server.workdir / "bench.db", last["version"]))
    return row


def _held_out(evaluation: dict[str, Any]) -> float | None:
    acc = (evaluation.get("candidate") or {}).get("accuracy")
    return None if acc is None else round(100 * float(acc), 1)


def _ratios(
    out: list[dict[str, Any]], interleaved: dict[str, Any] | None = None
) -> dict[str, float]:
    """Largest milestone against 100 categories. The recognize ratio is the interleaved one
    when measured (the milestone one is kept as ``..._at_milestones``). At every milestone with
    both figures, den's top-1 minus the nearest class mean's, in points (all categories, and
    the real ones)."""
    by = {r["categories"]: r for r in out}
    ratios: dict[str, float] = {}
    for r in out:
        for part in ("", "_real"):
            den, ncm = r.get(f"top1{part}_percent"), r.get(f"ncm_top1{part}_percent")
            if den is not None and ncm is not None:
                ratios[f"top1{part}_minus_ncm_points_{r['categories']}"] = round(den - ncm, 1)
    if 100 in by and out[-1]["categories"] > 100:
        top, hundred = out[-1], by[100]
        n = top["categories"]
        ratios[f"teach_to_active_{n}_vs_100"] = round(
            top["median_teach_to_active_s"] / hundred["median_teach_to_active_s"], 2
        )
        at_milestones = round(top["recognize_p50_ms"] / hundred["recognize_p50_ms"], 2)
        p50 = (interleaved or {}).get("p50_ms", {})
        if str(n) in p50 and "100" in p50:
            ratios[f"recognize_p50_{n}_vs_100"] = round(p50[str(n)] / p50["100"], 2)
            ratios[f"recognize_p50_{n}_vs_100_at_milestones"] = at_milestones
        else:
            ratios[f"recognize_p50_{n}_vs_100"] = at_milestones
        ratios[f"version_size_{n}_vs_100"] = round(
            (top["version_head_mb"] + top["version_novelty_mb"])
            / (hundred["version_head_mb"] + hundred["version_novelty_mb"]),
            2,
        )
    return ratios


def _print_table(out: list[dict[str, Any]]) -> None:
    print_table(
        [
            "categories",
            "teach-to-active s",
            "learn s",
            "replayed rows",
            "worker peak MB",
            "head params",
            "hidden",
            "expanded",
            "head+novelty % of recognize",
            "recognize p50 ms",
            "version MB",
            "database MB",
            "held-out %",
            "top-1 % (real)",
            "ncm top-1 % (real)",
        ],
        [
            [
                r["categories"],
                r["median_teach_to_active_s"],
                r["median_learn_s"],
                r["rehearsal_rows"],
                r["worker_peak_rss_mb"],
                r["head_params"],
                "/".join(str(h) for h in r["hidden_units"] or []),
                r.get("expanded_jobs_total", "-"),
                r["head_share_percent"],
                r["recognize_p50_ms"],
                round(r["version_head_mb"] + r["version_novelty_mb"], 2),
                r["database_mb"],
                r["held_out_percent"],
                f"{r.get('top1_percent', '-')} ({r.get('top1_real_percent', '-')})",
                f"{r.get('ncm_top1_percent', '-')} ({r.get('ncm_top1_real_percent', '-')})",
            ]
            for r in out
        ],
    )


def _plot(out: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["categories"] for r in out]
    panels = [
        ("teach-to-active s", [r["median_teach_to_active_s"] for r in out]),
        ("rehearsal rows per task", [r["rehearsal_rows"] for r in out]),
        ("worker peak RSS MB", [r["worker_peak_rss_mb"] for r in out]),
        ("head parameters", [r["head_params"] for r in out]),
        ("head+novelty % of recognize", [r["head_share_percent"] for r in out]),
        ("recognize p50 ms", [r["recognize_p50_ms"] for r in out]),
        ("version size MB", [r["version_head_mb"] + r["version_novelty_mb"] for r in out]),
        ("database MB", [r["database_mb"] for r in out]),
        ("top-1 % on test triplets", [r.get("top1_percent") for r in out]),
    ]
    fig, axes = plt.subplots(3, 3, figsize=(12, 9))
    for ax, (title, ys) in zip(axes.flat, panels, strict=True):
        ax.plot(x, ys, marker="o")
        ax.set_xscale("log")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("categories")
        ax.grid(alpha=0.3)
    ncm = [r.get("ncm_top1_percent") for r in out]
    if any(v is not None for v in ncm):
        top1 = axes.flat[-1]
        top1.plot(x, ncm, marker="s", linestyle="--", label="ncm (same rows)")
        top1.lines[0].set_label("den")
        top1.legend(fontsize=8)
    fig.suptitle("den3d bench scale")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _progress(r: dict[str, Any]) -> str:
    return (
        f"{r['categories']} categories: teach-to-active {r['median_teach_to_active_s']} s, "
        f"replayed {r['rehearsal_rows']} rows, recognize p50 {r['recognize_p50_ms']} ms "
        f"(head+novelty {r['head_share_percent']} %), version "
        f"{r['version_head_mb'] + r['version_novelty_mb']:.2f} MB, db {r['database_mb']} MB, "
        f"top-1 {r.get('top1_percent')} % (ncm {r.get('ncm_top1_percent')} %), "
        f"expanded {r.get('expanded_jobs_total')} tasks"
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default="../shared/datasets/coil-100", help="COIL-100 folder")
    p.add_argument(
        "--milestones",
        type=milestones_arg,
        default=[10, 100, 500, 1000],
        help="category counts whose figures are reported (at most 1,600)",
    )
    p.add_argument("--examples", type=int, default=5, help="training triplets per category")
    p.add_argument(
        "--window",
        type=int,
        default=3,
        help="categories taught one by one before each milestone (their median is reported)",
    )
    p.add_argument("--recognize", type=int, default=30, help="single recognize calls per milestone")
    p.add_argument(
        "--interleaved-rounds",
        type=int,
        default=3,
        help="at the end, rounds of recognize calls on each milestone's version in turn (0: off)",
    )
    p.add_argument(
        "--test-per-category", type=int, default=1, help="test triplets per category (0: skip)"
    )
    p.add_argument(
        "--test-categories", type=int, default=200, help="most categories tested per milestone"
    )
    add_env_argument(p)
    p.add_argument("--timeout-s", type=float, default=900.0, help="per request and per job")
    p.add_argument("--out", default="docs/bench/scale.json", help="JSON results file")
    p.add_argument("--plot", default="docs/bench/scale.png", help="PNG plot ('' to skip)")
    p.add_argument(
        "--keep-database",
        metavar="PATH",
        help="copy the benchmark's SQLite database here at the end (for probes such as "
        "docs/bench/novelty_fp16.py); by default it is removed with its temporary folder",
    )
