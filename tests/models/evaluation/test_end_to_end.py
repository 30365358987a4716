"""A tiny evaluation run end to end: report.json with every key, report.md and the plots."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from models.evaluation.methods import METHODS
from models.evaluation.protocol import category_orders
from models.evaluation.report import REPORT_KEYS
from models.evaluation.runner import EvaluationConfig, run_evaluation
from models.evaluation.synthetic import synthetic_dataset

from .conftest import SHARED_DATASETS, FakeBackbone

SMALL_DEN = {"hidden": (32, 16), "steps_per_phase": 30}


def test_tiny_run_writes_the_report(tmp_path: Path, fake_backbone: FakeBackbone) -> None:
    ds = synthetic_dataset(n_categories=4, n_instances=4)
    methods = [m for m in METHODS if m != "den-paper"]
    config = EvaluationConfig(
        methods=methods,
        trials=2,
        seed=3,
        out=tmp_path / "out",
        cache_dir=tmp_path / "cache",
        progress=False,
        den_overrides=SMALL_DEN,
        trials_for={"joint": 1},
    )
    report = run_evaluation(ds, fake_backbone, config)
    out = tmp_path / "out"
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == report
    orders = category_orders(ds.categories, 2, 3)
    assert report["meta"]["category_orders"] == orders
    for name in methods:
        m = report["methods"][name]
        for key in REPORT_KEYS:
            assert key in m, (name, key)
        n_trials = 1 if name == "joint" else 2
        assert m["orders"] == orders[:n_trials]  # the same orders for every method
        assert len(m["accuracy"]) == n_trials and len(m["seconds_per_task"]) == 3
        assert 0.0 <= m["gca"] <= 1.0
        assert m["apa_paper"] == pytest.approx(m["apa"] * 3 / 4)
    assert len(report["methods"]["den"]["hidden_units"]) == 3
    assert report["methods"]["ncm"]["hidden_units"] is None
    md = (out / "report.md").read_text()
    assert "| den |" in md and "paper variant" in md and "joint ran 1 of 2" in md
    for png in ("accuracy.png", "seconds.png", "hidden_units.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    # A second run re-embeds nothing.
    calls = fake_backbone.calls
    run_evaluation(ds, fake_backbone, config)
    assert fake_backbone.calls == calls


@pytest.mark.dataset("coil-20")
def test_cli_on_a_few_coil20_objects(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    coil = SHARED_DATASETS / "coil-20"
    from tooling.evaluate import main

    rc = main(
        [
            "--dataset",
            "coil-20",
            "--data-dir",
            str(coil),
            "--max-categories",
            "3",
            "--methods",
            "den,ncm,orthographicnet",
            "--trials",
            "1",
            "--out",
            str(tmp_path / "r"),
            "--cache-dir",
            str(tmp_path / "c"),
            "--no-progress",
            "--den-option",
            "steps_per_phase=20",
            "--den-option",
            "hidden=[64,32]",
        ]
    )
    assert rc == 0
    assert "| ncm |" in capsys.readouterr().out
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["methods"]["ncm"]["gca"] > 0.6
    assert report["meta"]["dataset"]["categories"] == 3


@pytest.mark.dataset("coil-20")
def test_cli_open_set_on_a_few_coil20_objects(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--open-set through the CLI: the served score at the asked target, and the README
    section written from the report."""
    coil = SHARED_DATASETS / "coil-20"
    from tooling.evaluate import main

    out = tmp_path / "c20-open-set"
    readme = tmp_path / "README.md"
    readme.write_text(
        "x\n<!-- den3d-evaluate:c20-open-set -->\n<!-- /den3d-evaluate:c20-open-set -->\n"
    )
    rc = main(
        [
            "--dataset",
            "coil-20",
            "--data-dir",
            str(coil),
            "--max-categories",
            "5",
            "--methods",
            "den",
            "--trials",
            "2",
            "--open-set",
            "--novelty-target-rate",
            "0.1",
            "--out",
            str(out),
            "--cache-dir",
            str(tmp_path / "c"),
            "--no-progress",
            "--den-option",
            "steps_per_phase=20",
            "--den-option",
            "hidden=[64,32]",
            "--readme",
            str(readme),
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| served | 2 |" in printed and "| msp (den) | 2 |" in printed
    block = json.loads((out / "report.json").read_text())["methods"]["den"]["open_set"]
    assert block["params"]["target_rate"] == 0.1 and block["taught_per_task"] == [2, 3, 4]
    # Distinct objects: the served score separates untaught from taught ones.
    assert block["scores"]["served"]["auroc"]["mean"] > 0.9
    text = readme.read_text()
    assert "| served | 2 |" in text and "ask_rate.png" in text
    assert (
        main(
            [
                "--dataset",
                "coil-20",
                "--open-set",
                "--novelty-target-rate",
                "1.5",
                "--out",
                str(tmp_path / "bad"),
            ]
        )
        == 2
    )
