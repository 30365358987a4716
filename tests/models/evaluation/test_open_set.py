"""The open-set probe (den3d evaluate --open-set): its statistics, what it is allowed to see, and
the report it writes."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from models.evaluation.methods import TaskInfo
from models.evaluation.open_set import (
    OpenSetProbe,
    auroc,
    fpr_at_tpr,
    head_scores,
    ledoit_wolf,
    mahalanobis_scores,
    open_set_table,
)
from models.evaluation.protocol import run_trial
from models.evaluation.runner import EvaluationConfig, run_evaluation
from models.evaluation.synthetic import synthetic_dataset
from models.novelty import NoveltyParams

from .conftest import FakeBackbone


def test_auroc_matches_the_pairwise_definition_with_ties() -> None:
    rng = np.random.default_rng(0)
    known = rng.integers(0, 6, 40).astype(float)  # many ties on purpose
    unknown = rng.integers(2, 9, 30).astype(float)
    pairs = unknown[:, None] - known[None, :]
    expected = float((pairs > 0).mean() + 0.5 * (pairs == 0).mean())
    assert auroc(known, unknown) == pytest.approx(expected)
    assert auroc(np.zeros(3), np.ones(2)) == 1.0
    assert auroc(np.ones(3), np.zeros(2)) == 0.0
    assert np.isnan(auroc(np.zeros(0), np.ones(2)))


def test_fpr_at_95_tpr_counts_unknowns_under_the_95th_percentile_of_knowns() -> None:
    known = np.arange(100, dtype=float)  # 95 % of knowns are <= 94 (method "higher": 95)
    unknown = np.array([10.0, 50.0, 95.0, 96.0, 200.0])
    assert fpr_at_tpr(known, unknown) == pytest.approx(3 / 5)
    assert fpr_at_tpr(known, np.array([1000.0])) == 0.0


def test_ledoit_wolf_shrinks_towards_a_scaled_identity() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(20, 50))
    x -= x.mean(axis=0)
    cov, shrink = ledoit_wolf(x)
    assert 0.0 < shrink <= 1.0
    assert np.allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0  # invertible although n < d
    # Plenty of rows from an isotropic Gaussian: the estimate is close to the truth.
    big = rng.normal(size=(5000, 5))
    cov_big, _ = ledoit_wolf(big - big.mean(axis=0))
    assert np.allclose(cov_big, np.eye(5), atol=0.1)


def test_mahalanobis_and_head_scores_rank_far_rows_as_more_novel() -> None:
    rng = np.random.default_rng(2)
    train = {c: rng.normal(size=(30, 8)) * 0.05 + np.eye(8)[i] for i, c in enumerate("abc")}
    near = np.eye(8)[:3] + 0.01
    far = np.eye(8)[5:8]
    maha_near, maha_far = mahalanobis_scores(train, near), mahalanobis_scores(train, far)
    assert maha_near is not None and maha_far is not None
    assert maha_far.min() > maha_near.max()
    # One example per category (one-shot teaching): no spread to estimate, no score.
    assert mahalanobis_scores({c: v[:1] for c, v in train.items()}, near) is None
    scores = head_scores(np.array([[10.0, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    assert scores["msp"][0] < scores["msp"][1]  # confident row = less novel
    assert scores["energy"][0] < scores["energy"][1]
    assert np.all((scores["msp"] >= 0) & (scores["msp"] <= 1))


def _clusters(n_categories: int, rows: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_categories, 32))
    return {
        f"c{i}": (centres[i] + 0.15 * rng.normal(size=(rows, 32))).astype(np.float32)
        for i in range(n_categories)
    }


class _Recorder:
    """A method that remembers what it was taught and answers logits by nearest mean."""

    name = "recorder"
    feature_kind = "stacked"

    def __init__(self) -> None:
        self.means: dict[str, np.ndarray] = {}

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        for c, r in new.items():
            self.means[c] = r.mean(axis=0)
        return TaskInfo()

    def predict(self, x: np.ndarray) -> list[str]:
        names = list(self.means)
        return [names[i] for i in self.logits(x).argmax(1)]

    def logits(self, x: np.ndarray) -> np.ndarray:
        m = np.stack(list(self.means.values()))
        return -((x[:, None, :] - m[None]) ** 2).sum(-1)

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        return 0


def test_the_probe_fits_on_taught_training_rows_only_and_scores_the_untaught_as_unknown() -> None:
    train, test = _clusters(6, 24, 0), _clusters(6, 24, 0)
    test = {c: v + 0.01 for c, v in test.items()}
    seen_by_probe: list[tuple[set[str], set[str], set[str]]] = []
    probe = OpenSetProbe(NoveltyParams(target_rate=0.1), seed=0)

    def spy(taught: Any, known: Any, unknown: Any, method: Any) -> Any:
        seen_by_probe.append((set(taught), set(known), set(unknown)))
        for c, rows in taught.items():  # training rows, never test rows
            assert rows is train[c]
        return probe(taught, known, unknown, method)

    order = list(train)
    result = run_trial(lambda dim, seed: _Recorder(), train, test, order, 0, probe=spy)
    # Tasks: {c0, c1}, c2, c3, c4, c5 -> the probe runs after the first four (c5's task leaves
    # nothing untaught).
    assert len(result.open_set or []) == 4
    for i, (taught, known, unknown) in enumerate(seen_by_probe):
        assert taught == known == set(order[: i + 2])
        assert unknown == set(order[i + 2 :])
    first = (result.open_set or [])[0]
    assert first.taught == 2 and first.known_rows == 48 and first.unknown_rows == 96
    for name in ("served", "ncm", "knn-all", "mahalanobis"):
        assert first.auroc[name] > 0.95, name  # well-separated clusters
    # With two taught categories the softmax is confident almost anywhere (issue 11): measured,
    # and weaker than distances in feature space.
    assert 0.0 <= first.auroc["msp"] < first.auroc["served"]
    assert set(first.false_unknown) == {"served", "ncm"}
    assert first.flagged["served"] > 0.95


def test_one_shot_teaching_measures_every_score_but_mahalanobis() -> None:
    train = {c: v[:1] for c, v in _clusters(4, 12, 3).items()}
    test = _clusters(4, 12, 3)
    taught = {c: train[c] for c in ("c0", "c1")}
    head = _Recorder()
    head.learn(taught)
    task = OpenSetProbe()(
        taught, {c: test[c] for c in ("c0", "c1")}, {c: test[c] for c in ("c2", "c3")}, head
    )
    assert "mahalanobis" not in task.auroc
    assert not task.calibrated["served"]  # one row per category: the fallback threshold
    assert task.auroc["served"] > 0.9


def test_an_open_set_run_writes_the_table_and_plots(tmp_path: Path) -> None:
    ds = synthetic_dataset(n_categories=4, n_instances=4)
    config = EvaluationConfig(
        methods=["ncm", "joint-lr"],
        trials=2,
        seed=1,
        out=tmp_path / "out",
        cache_dir=tmp_path / "cache",
        progress=False,
        open_set=True,
    )
    report = run_evaluation(ds, FakeBackbone(), config)
    on_disk = json.loads((tmp_path / "out" / "report.json").read_text())
    assert on_disk == report and report["meta"]["open_set"] is True
    block = report["methods"]["joint-lr"]["open_set"]
    assert block["orders"] == 2 and block["tasks_per_order"] == 2  # 4 categories: 3 tasks
    assert block["taught_per_task"] == [2, 3]
    assert {"served", "msp (joint-lr)", "energy (joint-lr)"} <= set(block["scores"])
    assert "msp (ncm)" not in report["methods"]["ncm"]["open_set"]["scores"]  # no logits
    served = block["scores"]["served"]
    assert len(served["auroc"]["per_order"]) == 2
    assert 0.0 <= served["false_unknown"]["mean"] <= 1.0
    table = open_set_table(report)
    assert "| served | 2 |" in table and "| msp (joint-lr) | 2 |" in table
    md = (tmp_path / "out" / "report.md").read_text()
    assert "Open set" in md and "served, after N taught" in md
    for png in ("open_set_auroc.png", "ask_rate.png"):
        assert (tmp_path / "out" / png).read_bytes()[:4] == b"\x89PNG"


def test_a_run_without_open_set_has_no_open_set_block(tmp_path: Path) -> None:
    ds = synthetic_dataset(n_categories=3, n_instances=4)
    config = EvaluationConfig(
        methods=["ncm"], trials=1, out=tmp_path / "o", cache_dir=tmp_path / "c", progress=False
    )
    report = run_evaluation(ds, FakeBackbone(), config)
    assert "open_set" not in report["methods"]["ncm"]
    assert open_set_table(report) == ""
    assert not (tmp_path / "o" / "ask_rate.png").exists()
