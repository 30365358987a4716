"""One evaluation run end to end: dataset -> cached features -> every method -> report files.

Transport-agnostic (the CLI in ``service/evaluate_command.py`` only parses arguments and calls
:func:`run_evaluation`), and the backbone is passed in, so tests run it with a fake one.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from models.evaluation.datasets import ViewDataset
from models.evaluation.features import Embedder, FeatureKind, dataset_features
from models.evaluation.methods import MlpConfig, feature_kind_of, method_factory
from models.evaluation.protocol import MethodResult, category_orders, run_method
from models.evaluation.report import build_report, markdown_table, write_report


@dataclass
class EvaluationConfig:
    methods: Sequence[str]
    trials: int = 3
    seed: int = 0
    out: Path = Path("reports/evaluation")
    cache_dir: Path | None = None
    use_cache: bool = True
    progress: bool = True
    trials_for: Mapping[str, int] = field(default_factory=dict)
    """Fewer trials for some methods (e.g. the slow den-paper); the first N shared orders."""
    den_overrides: Mapping[str, Any] = field(default_factory=dict)
    joint_config: MlpConfig | None = None
    command: str = ""
    notes: list[str] = field(default_factory=list)


def run_evaluation(
    dataset: ViewDataset, backbone: Embedder, config: EvaluationConfig
) -> dict[str, Any]:
    """Run every method on the same orders and write report.json / report.md / plots."""
    kinds: list[FeatureKind] = sorted({feature_kind_of(m) for m in config.methods})
    train, test = {}, {}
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
        train[kind], test[kind] = fs.by_category("train"), fs.by_category("test")
    cats = sorted(set(train[kinds[0]]) & set(test[kinds[0]]))
    orders = category_orders(cats, config.trials, config.seed)
    results: list[MethodResult] = []
    for name in config.methods:
        n = min(config.trials, config.trials_for.get(name, config.trials))
        factory = method_factory(
            name, den_overrides=config.den_overrides, joint_config=config.joint_config
        )
        results.append(
            run_method(
                name,
                factory,
                feature_kind_of(name),
                train,
                test,
                orders[:n],
                config.seed,
                progress=config.progress,
            )
        )
        r = results[-1]
        gca = sum(t.accuracy[-1] for t in r.trials) / len(r.trials)
        print(f"  {name}: GCA {100 * gca:.1f} % over {len(r.trials)} trial(s)", flush=True)
    notes = list(config.notes)
    for name in config.methods:
        n = min(config.trials, config.trials_for.get(name, config.trials))
        if n < config.trials:
            notes.append(f"{name} ran {n} of {config.trials} trials (the first {n} orders)")
    meta = {
        "dataset": dataset.summary(),
        "backbone": backbone.identity,
        "trials": config.trials,
        "seed": config.seed,
        "methods": list(config.methods),
        "category_orders": orders,
        "embed_seconds": embed_seconds,
        "den_overrides": dict(config.den_overrides),
        "command": config.command or "den3d evaluate",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch threads "
        f"{_torch_threads()}",
        "notes": notes,
    }
    report = build_report(results, meta)
    write_report(report, config.out)
    return report


def _torch_threads() -> int:
    import torch

    return int(torch.get_num_threads())


__all__ = ["EvaluationConfig", "markdown_table", "run_evaluation"]
