"""One evaluation run end to end: dataset -> cached features -> every method -> report files.

Transport-agnostic (the CLI in ``tooling/evaluate.py`` only parses arguments and calls
:func:`run_evaluation`), and the backbone is passed in, so tests run it with a fake one.

Two kinds of run, never mixed in one report:

* **reported** (the default): learners see the training split, the test split measures;
* **validation** (``validation=True``): for tuning. The test split is not read at all: the last
  ``validation_fraction`` of every category's training rows, in dataset order (COIL: the
  held-back training angles; folders and synthetic families: the last training instances),
  become the rows measured, and learners see only the rest.

``train_triplets`` (few-shot teaching) keeps that many training rows per category, spread evenly
over its training rows in dataset order (1: the first; COIL: angles spread over 0-55 degrees).
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models.evaluation.datasets import ViewDataset
from models.evaluation.features import Embedder, FeatureKind, dataset_features
from models.evaluation.methods import (
    JOINT_CONFIG,
    LogisticConfig,
    MlpConfig,
    feature_kind_of,
    method_factory,
)
from models.evaluation.open_set import OpenSetProbe, summarise_open_set
from models.evaluation.protocol import MethodResult, Rows, category_orders, run_method
from models.evaluation.report import _clean, build_report, markdown_table, write_report
from models.novelty import NoveltyParams


@dataclass
class EvaluationConfig:
    methods: Sequence[str]
    trials: int = 10
    """Category orders (the paper's count); every method runs all of them unless trials_for."""
    seed: int = 0
    out: Path = Path("reports/evaluation")
    cache_dir: Path | None = None
    use_cache: bool = True
    progress: bool = True
    trials_for: Mapping[str, int] = field(default_factory=dict)
    """Fewer trials for some methods (e.g. the slow den-paper); the first N shared orders."""
    den_overrides: Mapping[str, Any] = field(default_factory=dict)
    joint_config: MlpConfig | None = None
    logistic_config: LogisticConfig | None = None
    fusion: FeatureKind = "stacked"
    """The view fusion every method reads (orthographicnet keeps its own input)."""
    validation: bool = False
    validation_fraction: float = 0.25
    train_triplets: int | None = None
    open_set: bool = False
    """Also measure novelty after every task (:mod:`models.evaluation.open_set`)."""
    novelty: NoveltyParams = field(default_factory=NoveltyParams)
    """The served novelty model's parameters the open-set probe uses."""
    command: str = ""
    notes: list[str] = field(default_factory=list)


def validation_split(train: Rows, fraction: float) -> tuple[dict[str, np.ndarray], Rows]:
    """(rows learners see, rows measured): the last ``fraction`` of each category's rows held
    back (at least one, and at least one left to learn from)."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"validation_fraction must lie in (0, 1), got {fraction}")
    seen: dict[str, np.ndarray] = {}
    held: dict[str, np.ndarray] = {}
    for c, rows in train.items():
        n = len(rows)
        if n < 2:
            raise ValueError(f"category {c!r} has {n} training row(s); validation needs 2")
        n_val = min(n - 1, max(1, math.ceil(n * fraction)))
        seen[c], held[c] = rows[: n - n_val], rows[n - n_val :]
    return seen, held


def few_shot(train: Rows, per_category: int) -> dict[str, np.ndarray]:
    """``per_category`` rows of each category, evenly spread over its rows in dataset order."""
    if per_category < 1:
        raise ValueError(f"train_triplets must be >= 1, got {per_category}")
    out = {}
    for c, rows in train.items():
        n = len(rows)
        if per_category >= n:
            out[c] = rows
            continue
        picks = np.unique(np.round(np.linspace(0, n - 1, per_category)).astype(int))
        out[c] = rows[picks]
    return out


def run_evaluation(
    dataset: ViewDataset, backbone: Embedder, config: EvaluationConfig
) -> dict[str, Any]:
    """Run every method on the same orders and write report.json / report.md / plots."""
    kinds: list[FeatureKind] = sorted({feature_kind_of(m, config.fusion) for m in config.methods})
    train, test, embed_seconds = _features(dataset, backbone, config, kinds)
    cats = sorted(set(train[kinds[0]]) & set(test[kinds[0]]))
    orders = category_orders(cats, config.trials, config.seed)
    results = [_run_one(name, config, train, test, orders) for name in config.methods]
    meta = _report_meta(
        dataset,
        backbone,
        config,
        orders,
        embed_seconds,
        train_rows=sum(len(v) for v in train[kinds[0]].values()),
        measured_rows=sum(len(v) for v in test[kinds[0]].values()),
    )
    report = build_report(results, meta)
    if config.open_set:
        for r in results:
            tasks = [t.open_set or [] for t in r.trials]
            report["methods"][r.name]["open_set"] = _clean(
                summarise_open_set(r.name, tasks, config.novelty)
            )
    write_report(report, config.out)
    return report


def _features(
    dataset: ViewDataset, backbone: Embedder, config: EvaluationConfig, kinds: Sequence[FeatureKind]
) -> tuple[dict[FeatureKind, Rows], dict[FeatureKind, Rows], dict[str, float]]:
    """(rows learners see, rows measured, embedding seconds), per feature kind."""
    train: dict[FeatureKind, Rows] = {}
    test: dict[FeatureKind, Rows] = {}
    embed_seconds: dict[str, float] = {}
    for kind in kinds:
        t0 = time.perf_counter()
        fs = dataset_features(
            dataset,
            backbone,
            kind,
            cache_dir=config.cache_dir,
            use_cache=config.use_cache,
            progress=config.progress,
        )
        embed_seconds[kind] = time.perf_counter() - t0
        rows = fs.by_category("train")
        if config.validation:
            rows, test[kind] = validation_split(rows, config.validation_fraction)
        else:
            test[kind] = fs.by_category("test")
        train[kind] = few_shot(rows, config.train_triplets) if config.train_triplets else rows
    return train, test, embed_seconds


def _trials_of(name: str, config: EvaluationConfig) -> int:
    return min(config.trials, config.trials_for.get(name, config.trials))


def _run_one(
    name: str,
    config: EvaluationConfig,
    train: Mapping[FeatureKind, Rows],
    test: Mapping[FeatureKind, Rows],
    orders: Sequence[Sequence[str]],
) -> MethodResult:
    """Every trial of one method (the first N shared orders), its GCA printed."""
    factory = method_factory(
        name,
        den_overrides=config.den_overrides,
        joint_config=config.joint_config,
        logistic_config=config.logistic_config,
        fusion=config.fusion,
    )
    r = run_method(
        name,
        factory,
        feature_kind_of(name, config.fusion),
        train,
        test,
        orders[: _trials_of(name, config)],
        config.seed,
        progress=config.progress,
        probe=OpenSetProbe(config.novelty, config.seed) if config.open_set else None,
    )
    gca = sum(t.accuracy[-1] for t in r.trials) / len(r.trials)
    print(f"  {name}: GCA {100 * gca:.1f} % over {len(r.trials)} trial(s)", flush=True)
    return r


def _report_meta(
    dataset: ViewDataset,
    backbone: Embedder,
    config: EvaluationConfig,
    orders: Sequence[Sequence[str]],
    embed_seconds: Mapping[str, float],
    *,
    train_rows: int,
    measured_rows: int,
) -> dict[str, Any]:
    """The report's description of the run: what ran, on what, how."""
    notes = list(config.notes)
    for name in config.methods:
        n = _trials_of(name, config)
        if n < config.trials:
            notes.append(f"{name} ran {n} of {config.trials} trials (the first {n} orders)")
    return {
        "dataset": dataset.summary(),
        "backbone": backbone.identity,
        "trials": config.trials,
        "seed": config.seed,
        "methods": list(config.methods),
        "category_orders": orders,
        "embed_seconds": embed_seconds,
        "den_overrides": dict(config.den_overrides),
        "fusion": config.fusion,
        "joint_config": asdict(config.joint_config or JOINT_CONFIG),
        "logistic_config": asdict(config.logistic_config or LogisticConfig()),
        "split": "validation" if config.validation else "test",
        "validation_fraction": config.validation_fraction if config.validation else None,
        "train_triplets": config.train_triplets,
        "open_set": config.open_set,
        "train_rows": train_rows,
        "measured_rows": measured_rows,
        "command": config.command or "den3d evaluate",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch threads "
        f"{_torch_threads()}",
        "notes": notes,
    }


def _torch_threads() -> int:
    import torch

    return int(torch.get_num_threads())


__all__ = ["EvaluationConfig", "markdown_table", "run_evaluation"]
