"""The protocol that cannot flatter us (issue 18): validation runs that never read the test split,
few-shot teaching, every method on the run's features, sample std, t-intervals, paired
differences against den, and the joint / joint-lr bounds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.den import DenHyperParams
from models.evaluation.features import FeatureSet, dataset_features
from models.evaluation.methods import (
    DenMethod,
    LogisticConfig,
    LogisticMethod,
    MlpConfig,
    MlpMethod,
    feature_kind_of,
    method_factory,
)
from models.evaluation.report import markdown_table
from models.evaluation.runner import EvaluationConfig, few_shot, run_evaluation, validation_split
from models.evaluation.synthetic import synthetic_dataset

from .conftest import FakeBackbone

SMALL_DEN = {"hidden": (32, 16), "steps_per_phase": 30}


def test_validation_split_holds_back_the_last_training_rows() -> None:
    rows = {"a": np.arange(12.0)[:, None], "b": np.arange(4.0)[:, None]}
    seen, held = validation_split(rows, 0.25)
    np.testing.assert_array_equal(seen["a"][:, 0], np.arange(9.0))  # COIL: angles k < 9 learn
    np.testing.assert_array_equal(held["a"][:, 0], [9.0, 10.0, 11.0])  # k = 9..11 measured
    assert len(seen["b"]) == 3 and len(held["b"]) == 1
    with pytest.raises(ValueError, match="validation needs 2"):
        validation_split({"c": np.zeros((1, 1))}, 0.25)


def test_few_shot_spreads_the_kept_rows() -> None:
    rows = {"a": np.arange(12.0)[:, None]}
    assert few_shot(rows, 1)["a"][:, 0].tolist() == [0.0]
    assert few_shot(rows, 2)["a"][:, 0].tolist() == [0.0, 11.0]
    assert few_shot(rows, 4)["a"][:, 0].tolist() == [0.0, 4.0, 7.0, 11.0]
    assert len(few_shot(rows, 50)["a"]) == 12


def test_a_validation_run_never_reads_the_test_split(
    tmp_path: Path, fake_backbone: FakeBackbone, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked: list[str] = []
    original = FeatureSet.by_category

    def spy(self: FeatureSet, split: str):  # type: ignore[no-untyped-def]
        asked.append(split)
        return original(self, split)  # type: ignore[arg-type]

    monkeypatch.setattr(FeatureSet, "by_category", spy)
    ds = synthetic_dataset(n_categories=3, n_instances=6)
    config = EvaluationConfig(
        methods=["ncm", "knn"],
        trials=2,
        out=tmp_path / "val",
        cache_dir=tmp_path / "c",
        progress=False,
        validation=True,
        validation_fraction=0.25,
    )
    report = run_evaluation(ds, fake_backbone, config)
    assert set(asked) == {"train"}
    meta = report["meta"]
    assert meta["split"] == "validation"
    # 6 instances -> 4 train (ViewDataset default test_fraction 0.3) -> 1 of 4 held back each
    train_rows = len([s for s in ds.samples if s.split == "train"])
    assert meta["train_rows"] + meta["measured_rows"] == train_rows
    assert "VALIDATION" in (tmp_path / "val" / "report.md").read_text()


def test_every_method_reads_the_runs_fusion_but_orthographicnet_its_own_input() -> None:
    assert feature_kind_of("den", "per-view-max-colour") == "per-view-max-colour"
    assert feature_kind_of("joint-lr", "per-view-mean") == "per-view-mean"
    assert feature_kind_of("orthographicnet", "per-view-max-colour") == "per-view-max"
    method = method_factory("knn", fusion="per-view-mean-colour")(8, 0)
    assert method.feature_kind == "per-view-mean-colour"


def test_the_den_ablations_change_one_thing_each() -> None:
    def hparams(name: str) -> DenHyperParams:
        method = method_factory(name, den_overrides={"hidden": (16, 8)})(8, 3)
        assert isinstance(method, DenMethod)
        return method.head.hparams

    den, no_skip, never = hparams("den"), hparams("den-no-skip"), hparams("den-no-expansion")
    assert den.hidden == no_skip.hidden == never.hidden == (16, 8)
    assert not no_skip.input_skip and never.input_skip and never.tau == 0.0 < den.tau
    assert never.to_json() == {**den.to_json(), "tau": 0.0}


def test_report_has_sample_std_intervals_and_paired_differences_to_den(
    tmp_path: Path, fake_backbone: FakeBackbone
) -> None:
    ds = synthetic_dataset(n_categories=3, n_instances=4)
    config = EvaluationConfig(
        methods=["den", "ncm", "joint-lr", "orthographicnet"],
        trials=3,
        seed=1,
        out=tmp_path / "r",
        cache_dir=tmp_path / "c",
        progress=False,
        den_overrides=SMALL_DEN,
        fusion="per-view-mean",
        train_triplets=2,
    )
    report = run_evaluation(ds, fake_backbone, config)
    den, ncm = report["methods"]["den"], report["methods"]["ncm"]
    assert den["feature_kind"] == "per-view-mean"
    assert report["methods"]["orthographicnet"]["feature_kind"] == "per-view-max"
    assert report["meta"]["train_triplets"] == 2 and report["meta"]["train_rows"] == 3 * 2
    assert ncm["gca_std"] == pytest.approx(float(np.std(ncm["gca_per_order"], ddof=1)), nan_ok=True)
    low, high = ncm["gca_ci95"] if ncm["gca_ci95"][0] is not None else (ncm["gca"], ncm["gca"])
    assert low <= ncm["gca"] <= high
    paired = ncm["gca_minus_den"]
    assert paired["orders"] == 3 and paired["reference"] == "den"
    expected = [a - b for a, b in zip(ncm["gca_per_order"], den["gca_per_order"], strict=True)]
    assert paired["per_order"] == pytest.approx(expected)
    assert paired["mean"] == pytest.approx(float(np.mean(expected)))
    assert "gca_minus_den" not in den
    table = markdown_table(report)
    assert "| GCA 95 % CI | GCA - den (95 % CI) |" in table
    assert "| ncm | per-view grey, mean | 3 |" in table
    assert "| orthographicnet | per-view grey, max | 3 |" in table
    assert json.loads((tmp_path / "r" / "report.json").read_text()) == report
    # What the DEN steps did: selection per task, expansions per order.
    assert len(den["selected_units"]) == 2 and den["selected_units"][0] is None  # task 1: none
    assert len(den["selected_units"][1]) == 2
    md = (tmp_path / "r" / "report.md").read_text()
    assert "DEN mechanics" in md and "| den | " in md.split("DEN mechanics")[1]


def test_one_order_prints_no_spread(tmp_path: Path, fake_backbone: FakeBackbone) -> None:
    ds = synthetic_dataset(n_categories=3, n_instances=4)
    config = EvaluationConfig(
        methods=["ncm"], trials=1, out=tmp_path / "r", cache_dir=tmp_path / "c", progress=False
    )
    report = run_evaluation(ds, fake_backbone, config)
    assert report["methods"]["ncm"]["gca_std"] is None  # NaN -> null, shown as "-"
    assert "± -" in markdown_table(report) and "± 0.0" not in markdown_table(report)


def blobs(n_classes: int, per_class: int, dim: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_classes, dim)) * 3
    return {
        f"c{i}": (centres[i] + rng.normal(size=(per_class, dim))).astype(np.float32)
        for i in range(n_classes)
    }


def test_joint_lr_fits_all_rows_seen_and_warm_start_changes_nothing() -> None:
    train, test = blobs(4, 20, 16, seed=0), blobs(4, 10, 16, seed=0)
    cfg = LogisticConfig(weight_decay=1e-3)
    incremental = LogisticMethod("joint-lr", 16, cfg, "stacked")
    incremental.learn({"c0": train["c0"], "c1": train["c1"]})
    incremental.learn({"c2": train["c2"]})
    incremental.learn({"c3": train["c3"]})
    at_once = LogisticMethod("joint-lr", 16, cfg, "stacked")
    at_once.learn(train)
    x = np.concatenate(list(test.values()))
    truth = [c for c, r in test.items() for _ in r]
    assert incremental.predict(x) == at_once.predict(x)
    assert np.mean(np.array(incremental.predict(x)) == truth) > 0.95
    np.testing.assert_allclose(incremental.w.numpy(), at_once.w.numpy(), atol=1e-2)  # solver tol.
    assert incremental.param_count() == 4 * 16 + 4


def test_joint_keeps_the_latest_of_equally_good_epochs() -> None:
    """The tie rule: validation saturates at once on separable data; a strict > froze the first
    100 % epoch, so 3 and 6 epochs kept the same weights. Now the latest tie is kept."""
    train = blobs(2, 100, 8, seed=1)
    kept = []
    for epochs in (3, 6):
        cfg = MlpConfig(
            hidden=(16, 8), lr=1e-2, max_epochs=epochs, val_patience=10, val_fraction=0.2
        )
        method = MlpMethod("joint", 8, cfg, seed=0, replay="all")
        assert method.learn(train).val_accuracy == 1.0
        kept.append(method.net.out_w.numpy())
    assert not np.allclose(kept[0], kept[1])


def test_joint_without_held_out_rows_trains_the_whole_budget() -> None:
    train = blobs(3, 10, 8, seed=2)
    short = MlpMethod(
        "joint", 8, MlpConfig(hidden=(16, 8), max_epochs=1, val_fraction=0.0), seed=0, replay="all"
    )
    long = MlpMethod(
        "joint",
        8,
        MlpConfig(hidden=(16, 8), max_epochs=8, val_fraction=0.0, weight_decay=1e-2),
        seed=0,
        replay="all",
    )
    short.learn(train)
    long.learn(train)
    assert not np.allclose(short.net.out_w.numpy(), long.net.out_w.numpy())


def test_colour_features_fall_back_to_grey_for_depth_renders(
    tmp_path: Path, fake_backbone: FakeBackbone
) -> None:
    ds = synthetic_dataset(2, 2)  # rendered depth views: no colour
    grey = dataset_features(ds, fake_backbone, "per-view-max", cache_dir=tmp_path, progress=False)
    colour = dataset_features(
        ds, fake_backbone, "per-view-max-colour", cache_dir=tmp_path, progress=False
    )
    np.testing.assert_array_equal(grey.features, colour.features)
