"""``den3d loadtest`` end to end, shrunk: 2 robots at 10 Hz, one teach+learn cycle."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.cli import main

pytestmark = [pytest.mark.dataset, pytest.mark.timeout(300)]


def test_loadtest_reports_both_phases(
    coil20: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "loadtest.json"
    assert (
        main(
            [
                "loadtest",
                "--data-dir",
                str(coil20),
                "--robots",
                "2",
                "--hz",
                "10",
                "--idle-s",
                "2",
                "--cycles",
                "1",
                "--categories",
                "2",
                "--examples",
                "2",
                "--torch-threads",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert "p99 learning / idle" in printed and "idle" in printed and "learning" in printed
    for phase in ("idle", "learning"):
        stats = report[phase]
        assert stats["requests"] > 0, stats
        assert stats["errors"] == 0, report["sample_errors"]
        assert 0 < stats["p50"] <= stats["p99"] <= stats["max"]
    assert report["idle"]["requests"] > report["learning"]["requests"] / 10
    (cycle,) = report["cycles"]
    assert cycle["category"] == "obj3" and cycle["version"] >= 2
    assert cycle["teach_to_active_s"] > 0
    assert report["p99_ratio_learning_over_idle"] > 0
