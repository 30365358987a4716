"""The ``den3d bench`` commands: shared helpers, the CLI, and bounded smoke runs on loopback."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tooling.bench import backbone as bench_backbone
from tooling.bench import build_parser
from tooling.bench import common as bench
from tooling.bench import learn as bench_learn
from tooling.bench import recognize as bench_recognize

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "datasets"


def test_percentiles_and_summary() -> None:
    values = [float(v) for v in range(1, 101)]
    summary = bench.latency_summary(values)
    assert summary == {"n": 100, "p50": 51.0, "p90": 90.0, "p99": 99.0, "max": 100.0, "mean": 50.5}
    assert bench.percentile(values, 50) == 51.0  # the name bench service used stays
    assert bench.latency_summary([]) == {"n": 0}


def test_print_table_aligns_columns(capsys: pytest.CaptureFixture[str]) -> None:
    bench.print_table(["a", "value"], [["x", 1.5], ["longer", 10]])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and len({len(line) for line in lines}) == 1


def test_write_json_creates_the_folder(tmp_path: Path) -> None:
    out = tmp_path / "docs" / "bench" / "x.json"
    bench.write_json(out, {"a": 1})
    assert json.loads(out.read_text()) == {"a": 1}
    bench.write_json(None, {"a": 1})  # no-op


def test_bench_has_every_target() -> None:
    parser = build_parser()
    targets = ("service", "recognize", "learn", "scale", "backbone", "batch", "overload", "costs")
    for target in targets:
        args = parser.parse_args([target])
        assert callable(args.func)
    args = parser.parse_args(["recognize", "--clients", "1,4,8", "--compare"])
    assert args.clients == [1, 4, 8] and args.compare
    args = parser.parse_args(["learn", "--milestones", "2,10"])
    assert args.milestones == [2, 10] and args.out == "docs/bench/learn.json"
    with pytest.raises(SystemExit):
        parser.parse_args(["recognize", "--clients", "0"])


def _response(status: int, timings: dict[str, float] | None = None) -> httpx.Response:
    body: dict[str, Any] = {"timings_ms": timings} if timings is not None else {"detail": "x"}
    return httpx.Response(status, json=body)


def test_samples_break_latency_down_and_count_errors() -> None:
    s = bench_recognize.Samples()
    timings = {
        "decode": 1.0,
        "embed": 5.0,
        "batch_queue": 0.5,
        "head": 0.5,
        "store": 1.0,
        "batch_size": 4,
    }
    s.add(_response(200, timings), 10.0)
    s.add(_response(200, timings), 12.0)
    s.add(_response(503), 50.0)
    out = s.summary()
    assert out["errors"] == 1 and out["errors_by_status"] == {"503": 1}
    assert out["latency_ms"]["n"] == 2
    assert out["median_ms"]["framework"] == pytest.approx(3.0)  # 11 - 8 ms of server timings
    assert out["mean_batch_size"] == 4


def test_cloud_phase_is_skipped_with_a_message_when_the_route_is_absent() -> None:
    transport = httpx.MockTransport(lambda request: httpx.Response(404, json={"detail": "no"}))
    with httpx.Client(transport=transport, base_url="http://test") as client:
        out = bench_recognize.measure_cloud(client, points=512, n=3, warmup=1)
    assert "skipped" in out and "404" in out["skipped"]


def test_http_floor_times_healthz_and_counts_what_is_not_200() -> None:
    answers = iter([200, 200, 503, 200])
    seen: list[str] = []

    def reply(request: httpx.Request) -> httpx.Response:
        seen.append(f"{request.method} {request.url.path}")
        return httpx.Response(next(answers), json={"status": "ok"})

    with httpx.Client(transport=httpx.MockTransport(reply), base_url="http://test") as client:
        out = bench_recognize.http_floor(client, 4)
    assert seen == ["GET /healthz"] * 4
    assert out["errors"] == 1 and out["latency_ms"]["n"] == 3
    assert 0 <= out["latency_ms"]["p50"] <= out["latency_ms"]["max"]


def test_cloud_requests_are_raw_float32_triples() -> None:
    reqs = bench_recognize.cloud_requests(points=256)
    assert reqs and all(len(r.content or b"") == 256 * 12 for r in reqs)
    assert reqs[0].headers["Content-Type"] == "application/octet-stream"


def test_learn_paired_teaches_the_yardstick_in_turns_with_the_last_window(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """``--paired``: a second server is taught 1..10-window, then one teach each in turn."""
    calls: list[tuple[int, int]] = []
    servers: list[int] = []

    class FakeServer:
        def __init__(self, n: int) -> None:
            self.n = n

        def worker_pid(self) -> int:
            return os.getpid()

        @contextlib.contextmanager
        def client(self, timeout_s: float) -> Iterator[int]:
            yield self.n

    @contextlib.contextmanager
    def fake_real_server(env: dict[str, str]) -> Iterator[FakeServer]:
        servers.append(len(servers))
        yield FakeServer(servers[-1])

    def fake_teach(
        client: int, server: Any, source: Any, category: int, examples: int
    ) -> dict[str, Any]:
        calls.append((client, category))
        seconds = 1.0 + category / 100 if client == 0 else 1.0 + category / 1000
        return {"category": category, "version": category - 1, "teach_to_active_s": seconds}

    monkeypatch.setattr(bench_learn, "real_server", fake_real_server)
    monkeypatch.setattr(bench_learn, "teach_one", fake_teach)
    args = argparse.Namespace(paired=True, window=3, examples=1, timeout_s=5.0, test_per_category=0)
    source = bench_learn.Source(tmp_path, "synthetic")
    report: dict[str, Any] = {}
    rows, _ = bench_learn._teach_categories(args, source, [2, 10, 14], {}, report)
    assert [c for _, c in calls[:11]] == list(range(1, 12)) and {s for s, _ in calls[:11]} == {0}
    assert calls[11:18] == [(1, c) for c in range(1, 8)]
    assert calls[18:] == [(1, 8), (0, 12), (1, 9), (0, 13), (1, 10), (0, 14)]
    paired = report["paired"]
    assert paired["yardstick_window"] == [8, 10] and paired["last_window"] == [12, 14]
    assert paired["yardstick_median_s"] == 1.009 and paired["last_median_s"] == 1.13
    assert len(rows) == 14 and len(paired["yardstick_per_category"]) == 10
    # Too few categories for a window after the 10th: no second server.
    calls.clear()
    servers.clear()
    report = {}
    bench_learn._teach_categories(args, source, [2, 12], {}, report)
    assert servers == [0] and "paired" not in report


def test_milestone_medians_use_the_window_before_each_milestone() -> None:
    rows: list[dict[str, Any]] = [{"category": 1, "version": None}]
    rows += [
        {"category": c, "version": c - 1, "teach_to_active_s": float(c), "learn_s": c / 2}
        for c in range(2, 11)
    ]
    m = bench_learn.milestone_figures(rows, 10, window=3)
    assert m["teach_to_active_s"] == 10.0
    assert m["median_teach_to_active_s"] == 9.0 and m["window"] == [8, 10]
    assert m["median_learn_s"] == 4.5
    first = bench_learn.milestone_figures(rows, 2, window=5)
    assert first["median_teach_to_active_s"] == 2.0


def test_job_waits_split_queueing_from_running() -> None:
    job = {
        "created_at": "2026-12-23T22:00:00.000000+00:00",
        "started_at": "2026-12-23T22:00:00.250000+00:00",
        "finished_at": "2026-12-23T22:00:02.000000+00:00",
    }
    assert bench_learn._job_waits(job) == {"queued_s": 0.25, "job_s": 1.75}
    assert bench_learn._job_waits({"created_at": job["created_at"]}) == {}
    assert bench_learn._job_waits({**job, "finished_at": None}) == {}


def test_task_shape_keeps_rows_units_and_phase_seconds() -> None:
    report = {
        "n_train": 362,
        "selected_units": [256, 125],
        "phases": [
            {"name": "output-layer", "seconds": 0.6751},
            {"name": "selective-retraining", "seconds": 1.2904},
        ],
    }
    assert bench_learn._task_shape(report) == {
        "n_train": 362,
        "selected_units": [256, 125],
        "phase_s": {"output-layer": 0.675, "selective-retraining": 1.29},
    }
    assert bench_learn._task_shape({"kind": "changes", "phases": []}) == {}


def test_nearest_class_mean_probe() -> None:
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 16)) * 5
    labels = np.repeat(np.arange(3), 10)
    feats = centres[labels] + rng.normal(size=(30, 16))
    probe = bench_backbone.ncm_fit(feats, labels)
    assert (bench_backbone.ncm_predict(probe, feats) == labels).mean() > 0.9


def test_learn_source_falls_back_to_synthetic(tmp_path: Path) -> None:
    source = bench_learn.Source(tmp_path, "auto")
    assert source.kind == "synthetic" and source.max_categories == 40
    triplet = source.triplets(1, "train", 1)[0]
    assert len(triplet) == 3 and triplet[0].startswith(b"\x89PNG")
    with pytest.raises(SystemExit, match="COIL-100 not found"):
        bench_learn.Source(tmp_path, "coil-100")


def _bench(tmp_path: Path, command: str, *options: str) -> dict[str, Any]:
    """``den3d bench COMMAND OPTIONS --out FILE`` (it must return 0): the JSON it wrote."""
    out = tmp_path / f"{command}.json"
    args = build_parser().parse_args([command, *options, "--out", str(out)])
    assert args.func(args) == 0
    report: dict[str, Any] = json.loads(out.read_text())
    return report


@pytest.mark.slow
@pytest.mark.dataset("coil-20")
def test_bench_recognize_runs_end_to_end_on_loopback(tmp_path: Path) -> None:
    report = _bench(
        tmp_path,
        "recognize",
        "--data-dir",
        str(SHARED / "coil-20"),
        "--categories",
        "2",
        "--requests",
        "5",
        "--warmup",
        "1",
        "--clients",
        "1,2",
        "--duration-s",
        "1",
        "--learning-requests",
        "0",
    )
    (variant,) = report["variants"].values()
    assert variant["png_1_client"]["errors"] == 0 and variant["png_1_client"]["latency_ms"]["n"]
    assert [t["clients"] for t in variant["throughput"]] == [1, 2]
    assert "cloud_1_client" in variant
    floor = variant["http_floor"]
    assert floor["errors"] == 0 and floor["latency_ms"]["n"] == 5


@pytest.mark.slow
@pytest.mark.dataset("coil-100")
def test_bench_learn_runs_end_to_end_on_loopback(tmp_path: Path) -> None:
    learn = _bench(
        tmp_path,
        "learn",
        "--data-dir",
        str(SHARED / "coil-100"),
        "--milestones",
        "2,3",
        "--examples",
        "1",
        "--window",
        "1",
        "--test-per-category",
        "1",
    )
    assert [m["category"] for m in learn["milestones"]] == [2, 3]
    assert all(m["teach_to_active_s"] > 0 for m in learn["milestones"])
    assert learn["worker_peak_rss_mb"] > 50  # a real worker process with torch loaded


@pytest.mark.slow
@pytest.mark.dataset("coil-20")
def test_bench_batch_runs_end_to_end_on_loopback(tmp_path: Path) -> None:
    batch = _bench(
        tmp_path,
        "batch",
        "--data-dir",
        str(SHARED / "coil-20"),
        "--categories",
        "2",
        "--items",
        "3",
        "--rounds",
        "2",
        "--warmup",
        "1",
    )
    assert batch["errors"] == 0 and batch["batch_median_ms"] > 0 and batch["ratio"] > 0


@pytest.mark.slow
@pytest.mark.dataset("coil-20")
def test_bench_overload_runs_end_to_end_on_loopback(tmp_path: Path) -> None:
    overload = _bench(
        tmp_path,
        "overload",
        "--data-dir",
        str(SHARED / "coil-20"),
        "--categories",
        "2",
        "--requests",
        "5",
        "--capacity-clients",
        "2",
        "--capacity-s",
        "1",
        "--senders",
        "4",
        "--sender-processes",
        "2",
        "--duration-s",
        "1",
        "--offered-per-s",
        "30",
        "--env",
        "DEN3D_RECOGNIZE_LATENCY_BUDGET_MS=50",
    )
    assert overload["server_env"] == {"DEN3D_RECOGNIZE_LATENCY_BUDGET_MS": "50"}
    assert overload["capacity_per_s"] > 0 and overload["errors"] == 0
    assert overload["accepted"] + overload["refused"] > 0
    assert overload["examples_stored"] == overload["taught_during_overload"]


def test_bench_costs_runs_end_to_end_with_small_probes(tmp_path: Path) -> None:
    """Each probe on a real server, scaled down: slow bodies hold no slot, a bomb is refused,
    random methods add no metric series."""
    out = tmp_path / "costs.json"
    args = build_parser().parse_args(
        [
            "costs",
            "--connections",
            "4",
            "--slow-body-wait-s",
            "20",
            "--bomb-side",
            "2000",
            "--bomb-items",
            "2",
            "--method-requests",
            "20",
            "--method-bytes",
            "500",
            "--out",
            str(out),
        ]
    )
    assert args.func(args) == 0
    costs = json.loads(out.read_text())
    assert costs["slow_body"]["seconds_to_a_200"] < 20
    assert costs["bomb"]["single"]["status"] == 422
    assert costs["bomb"]["batch"]["item_errors"] == 2
    assert costs["bomb"]["views_png"]["recognize_status"] == 200
    assert len(costs["bomb"]["views_png"]["seconds"]) == 3
    metrics = costs["metrics"]
    assert metrics["metrics_bytes_after"] < metrics["metrics_bytes_before"] + 20 * 1000


def test_bench_args_namespace_is_plain() -> None:
    # The issue-5 load test imports these helpers; the names bench service had must stay.
    for name in (
        "KEY",
        "_free_port",
        "_triplet",
        "percentile",
        "run",
        "add_arguments",
        "real_server",
        "BenchServer",
        "latency_summary",
    ):
        assert hasattr(bench, name), name
    assert isinstance(build_parser().parse_args(["service"]), argparse.Namespace)


def test_settings_offer_exactly_the_backbone_runtimes() -> None:
    from typing import get_args

    from models.backbone import AUTO_RUNTIME, RUNTIMES
    from service.settings import Settings

    annotation = Settings.model_fields["backbone_runtime"].annotation
    assert set(get_args(annotation)) == {*RUNTIMES, AUTO_RUNTIME}
    assert Settings().backbone_runtime == "onnxruntime"
    with pytest.raises(ValueError, match="backbone_runtime"):
        Settings(backbone_runtime="tensorrt")


def test_busy_fraction_merges_overlapping_jobs_and_clips_to_the_phase() -> None:
    from datetime import UTC, datetime, timedelta

    t0 = datetime(2026, 1, 1, tzinfo=UTC)

    def at(s: float) -> str:
        return (t0 + timedelta(seconds=s)).isoformat()

    jobs = {
        "jobs": [
            {"started_at": at(-1), "finished_at": at(2)},  # clipped to 0..2
            {"started_at": at(1), "finished_at": at(3)},  # overlaps: 0..3 covered
            {"started_at": at(6), "finished_at": None},  # still running: 6..10
            {"started_at": None, "finished_at": None},  # queued
        ]
    }
    assert bench_recognize.busy_fraction(jobs, t0, t0 + timedelta(seconds=10)) == 0.7


def test_scale_source_transforms_coil100_into_distinct_categories() -> None:
    from tooling.bench.scale import MAX_CATEGORIES, ScaleSource

    source = ScaleSource(SHARED / "coil-100")
    assert MAX_CATEGORIES == 1600
    assert (source.label(1), source.label(100), source.label(101)) == ("obj1", "obj100", "obj1-v1")
    assert source.split(1600) == (100, 15)
    real, turned = source.triplets(1, "train", 2), source.triplets(101, "train", 2)
    assert len(real) == len(turned) == 2 and all(len(t) == 3 for t in turned)
    assert real[0][0] == (SHARED / "coil-100" / "obj1__0.png").read_bytes()
    assert turned[0][0] != real[0][0] and turned[0][0].startswith(b"\x89PNG")
    assert source.triplets(1, "test", 1)[0] != real[0]  # test angles are not training angles


def test_bench_scale_runs_end_to_end_with_bounded_replay_and_retention(tmp_path: Path) -> None:
    out, plot = tmp_path / "scale.json", tmp_path / "scale.png"
    args = build_parser().parse_args(
        [
            "scale",
            "--data-dir",
            str(SHARED / "coil-100"),
            "--milestones",
            "4,6",
            "--window",
            "2",
            "--examples",
            "2",
            "--recognize",
            "3",
            "--interleaved-rounds",
            "2",
            "--env",
            "DEN3D_REPLAY_CATEGORIES=2",
            "--env",
            "DEN3D_VERSION_KEEP_WEIGHTS=2",
            "--out",
            str(out),
            "--plot",
            str(plot),
            "--keep-database",
            str(tmp_path / "kept.db"),
        ]
    )
    assert args.func(args) == 0
    report = json.loads(out.read_text())
    first, last = report["milestones"]
    assert (tmp_path / "kept.db").stat().st_size > 0
    assert (first["categories"], last["categories"]) == (4, 6)
    assert last["median_teach_to_active_s"] > 0 and last["worker_peak_rss_mb"] > 50
    assert last["replayed_categories"] == 2  # 5 old categories, 2 replayed
    job = last["window"][-1]
    assert set(job["stage_seconds"]) == {"load", "learn", "novelty", "evaluate"}
    assert job["job_s"] >= job["learn_s"] > 0 and job["reload_s"] >= 0
    # the 6th category's version keeps the 5 old categories' novelty blocks, draws its own
    assert job["novelty_bank"] == {"kept_categories": 5, "drawn_categories": 1}
    assert last["versions"] > 2 and last["head_params"] > 0 and last["hidden_units"]
    assert 0 <= last["head_share_percent"] <= 100 and last["test_triplets"] == 6
    # the class mean scored on the same six triplets' stored features, and the trained rows
    # (2 per category: DEN3D_HOLDOUT_EVERY=5 holds none of them out)
    assert last["ncm_test_triplets"] == 6 and last["ncm_train_rows"] == 12
    assert 0 <= last["ncm_top1_percent"] <= 100 and last["expanded_jobs_total"] >= 0
    assert "top1_minus_ncm_points_6" in report["ratios"]
    assert plot.read_bytes().startswith(b"\x89PNG")
    # both milestones' versions (the first pinned past retention) served again, in turns
    interleaved = report["recognize_interleaved"]
    assert interleaved["rounds"] == 2 and set(interleaved["p50_ms"]) == {"4", "6"}
    assert all(v > 0 for v in interleaved["p50_ms"].values())


def test_scale_ratios_prefer_the_interleaved_recognize_p50() -> None:
    from tooling.bench.scale import _ratios

    def row(n: int, p50: float) -> dict[str, float]:
        return {
            "categories": n,
            "median_teach_to_active_s": n / 100,
            "recognize_p50_ms": p50,
            "version_head_mb": 1.0,
            "version_novelty_mb": 1.0,
        }

    out = [row(100, 10.0), row(1000, 15.0)]
    assert _ratios(out)["recognize_p50_1000_vs_100"] == 1.5
    both = _ratios(out, {"p50_ms": {"100": 20.0, "1000": 22.0}})
    assert both["recognize_p50_1000_vs_100"] == 1.1
    assert both["recognize_p50_1000_vs_100_at_milestones"] == 1.5
    assert both["teach_to_active_1000_vs_100"] == 10.0
