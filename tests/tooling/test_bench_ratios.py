"""``den3d bench recognize``'s ratios to the same run's yardstick and its target verdicts."""

from __future__ import annotations

from typing import Any

import pytest

from tooling.bench import recognize as bench_recognize

YARDSTICK = {"batch1_ms": 5.0, "batch8_ms": 20.0, "batch8_triplets_per_s": 400.0}


def _variant(p50: float, p99: float, tps: float, errors: int = 0, learning: Any = 1.5) -> Any:
    res: dict[str, Any] = {
        "png_1_client": {"latency_ms": {"n": 10, "p50": p50, "p99": p99}, "errors": errors},
        "cloud_1_client": {"skipped": "no route"},
        "throughput": [
            {"clients": 1, "triplets_per_s": 50.0, "errors": 0},
            {"clients": 8, "triplets_per_s": tps, "errors": 0},
        ],
    }
    if learning is not None:
        res["png_1_client_while_learning"] = {"errors": 0, "p99_vs_idle": learning}
    return res


def test_ratios_divide_by_the_yardstick() -> None:
    figures = bench_recognize.ratios(_variant(10.0, 20.0, 160.0), YARDSTICK)
    assert figures["p50_x"] == 2.0 and figures["p99_x"] == 4.0
    assert figures["throughput_x"] == pytest.approx(0.4) and figures["throughput_clients"] == 8
    assert figures["errors"] == 0 and figures["learning_p99_vs_idle"] == 1.5


def test_all_targets_met_and_missed_are_told_apart() -> None:
    met = bench_recognize.check_targets(bench_recognize.ratios(_variant(10, 20, 200), YARDSTICK))
    assert all(t["met"] for t in met), met
    missed = bench_recognize.check_targets(
        bench_recognize.ratios(_variant(13, 26, 100, errors=1, learning=2.5), YARDSTICK)
    )
    by_name = {t["target"]: t["met"] for t in missed}
    assert not any(by_name.values()), by_name


def test_a_phase_not_measured_is_not_counted_as_met() -> None:
    targets = bench_recognize.check_targets(
        bench_recognize.ratios(_variant(10, 20, 200, learning=None), YARDSTICK)
    )
    learning = [t for t in targets if "learning" in t["target"]]
    assert learning and learning[0]["met"] is None


def test_throughput_falls_back_to_the_most_clients_measured() -> None:
    res = _variant(10, 20, 200)
    res["throughput"] = res["throughput"][:1]
    figures = bench_recognize.ratios(res, YARDSTICK)
    assert figures["throughput_clients"] == 1 and figures["throughput_x"] == 0.125


def test_errors_of_every_phase_count() -> None:
    res = _variant(10, 20, 200)
    res["throughput"][1]["errors"] = 2
    res["png_1_client_while_learning"]["errors"] = 1
    res["http_floor"] = {"latency_ms": {"n": 9}, "errors": 1}
    assert bench_recognize.ratios(res, YARDSTICK)["errors"] == 4


def test_a_variant_is_set_against_the_yardstick_measured_around_it() -> None:
    y = object.__new__(bench_recognize.Yardstick)
    y.threads, y.build_s = 2, 1.0
    y._samples = [([4.0, 4.0], [16.0]), ([8.0, 8.0], [32.0]), ([8.0, 8.0], [32.0])]
    y.runs = [{"when": w} for w in ("before", "mid", "after")]
    y.b1_ms = [v for one, _ in y._samples for v in one]
    y.b8_ms = [v for _, eight in y._samples for v in eight]
    assert y.summary()["batch1_ms"] == 8.0  # pooled
    around = y.summary(slice(1, 3))
    assert around["batch1_ms"] == 8.0 and around["batch8_triplets_per_s"] == 250.0
    assert [r["when"] for r in around["runs"]] == ["mid", "after"]
    assert y.summary(slice(0, 1))["batch8_ms"] == 16.0
