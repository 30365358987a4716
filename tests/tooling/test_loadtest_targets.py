"""``den3d loadtest``'s verdict: "targets met" only when frames were served, not only p99."""

from __future__ import annotations

from typing import Any

from tooling import loadtest
from tooling.loadtest import Sample


def _samples(ok: int, failed: int = 0) -> list[Sample]:
    return [Sample(float(i), 10.0 + i % 5, True, 0) for i in range(ok)] + [
        Sample(float(i), 50.0, False, 0) for i in range(failed)
    ]


def _phase(ok: int, missed: int, failed: int = 0) -> dict[str, Any]:
    return loadtest.phase_stats(_samples(ok, failed), [0.0] * missed, seconds=10.0)


def test_offered_frames_are_sent_plus_missed_and_served_counts_only_answers() -> None:
    stats = _phase(ok=90, missed=8, failed=2)
    assert stats["requests"] == 92 and stats["missed_frames"] == 8 and stats["errors"] == 2
    assert stats["offered_frames"] == 100
    assert stats["served_fraction"] == 0.9
    empty = loadtest.phase_stats([], [], seconds=1.0)
    assert empty["offered_frames"] == 0 and empty["served_fraction"] is None


def test_all_targets_met() -> None:
    targets = loadtest.check_targets(_phase(1200, 10), _phase(1000, 20), ratio=1.3)
    assert all(t["met"] for t in targets), targets


def test_missed_frames_fail_the_verdict_even_with_a_good_p99_ratio() -> None:
    # The issue-14 run: 700 frames missed idle, p99 ratio 1.18, and it printed "targets met".
    targets = loadtest.check_targets(_phase(700, 700), _phase(1000, 10), ratio=1.18)
    failed = [t["target"] for t in targets if not t["met"]]
    assert failed == ["idle: >= 97% of offered frames served"]


def test_each_phase_is_checked_errors_and_ratio_too() -> None:
    targets = loadtest.check_targets(_phase(1000, 0, failed=1), _phase(900, 100), ratio=2.5)
    failed = {t["target"] for t in targets if not t["met"]}
    assert failed == {
        "idle: no errors",
        "learning: >= 97% of offered frames served",
        "p99 learning / idle <= 2",
    }


def test_a_phase_without_traffic_meets_nothing() -> None:
    idle = loadtest.phase_stats([], [], seconds=1.0)
    targets = loadtest.check_targets(idle, _phase(100, 0), ratio=None)
    assert not any(t["met"] for t in targets if t["target"].startswith("idle"))
    assert not next(t for t in targets if t["target"].startswith("p99"))["met"]


def test_the_printed_summary_names_each_verdict(capsys: Any) -> None:
    import argparse

    results: dict[str, Any] = {"idle": _phase(700, 700), "learning": _phase(1000, 10)}
    results["targets"] = loadtest.check_targets(results["idle"], results["learning"], 1.18)
    results["meets_targets"] = all(t["met"] for t in results["targets"])
    results["cycles"] = []
    args = argparse.Namespace(robots=4, hz=30.0, cycles=0)
    loadtest._print_summary(args, results, 1.18)
    out = capsys.readouterr().out
    assert "targets NOT met" in out and "MISSED  idle: >= 97% of offered frames served" in out
    assert "targets met" not in out.replace("targets NOT met", "")
