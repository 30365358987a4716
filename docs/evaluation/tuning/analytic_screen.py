"""Validation screen of ``den``'s analytic term: its rule (``ridge`` with ``ridge_lambda``,
``lda`` with ``lda_shrinkage``) and ``analytic_weight``.

The DEN network learns without the analytic term in its loss, so one learning run per order
serves every (lambda, weight) pair: teach ``den`` the validation split of ``den3d evaluate
--validation`` in the orders of ``--seed 0``, then score the held-back rows with the network
alone, each rule alone and their sums over the grid (both rules read the same statistics).
Reads no test split.

    .venv/bin/python docs/evaluation/tuning/analytic_screen.py synthetic 0,1,2
    .venv/bin/python docs/evaluation/tuning/analytic_screen.py coil-100-1 0,1,2
    .venv/bin/python docs/evaluation/tuning/analytic_screen.py synthetic-90 0,1,2
    .venv/bin/python docs/evaluation/tuning/analytic_screen.py synthetic 0,1,2 \
        '{"input_skip": false}'

``synthetic-N`` renders N instances per family (``den3d evaluate --synthetic-instances N``).
The optional third argument is a JSON object of ``den`` hyper-parameter overrides.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch

from models.backbone import build_backbone
from models.evaluation.datasets import load_dataset
from models.evaluation.features import dataset_features
from models.evaluation.methods import DenMethod, method_factory
from models.evaluation.protocol import category_orders, tasks_of
from models.evaluation.runner import few_shot, validation_split

FUSION = "per-view-max-colour"
LAMBDAS = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
WEIGHTS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
SHRINKAGES = (0.01, 0.03, 0.1, 0.3, 1.0)


def rows_of(name: str) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    if name.startswith("coil-100"):
        dataset = load_dataset("coil-100", "../shared/datasets/coil-100")
    else:
        instances = int(name.split("-")[1]) if "-" in name else 30
        dataset = load_dataset("synthetic", synthetic_instances=instances)
    features = dataset_features(dataset, build_backbone(num_threads=1), FUSION)
    seen, held = validation_split(features.by_category("train"), 0.25)
    if name.endswith("-1"):
        seen = few_shot(seen, 1)
    return dict(seen), dict(held)


def main(name: str, trials: list[int], overrides: dict[str, object]) -> None:
    torch.set_num_threads(1)
    train, held = rows_of(name)
    orders = category_orders(sorted(set(train) & set(held)), 10, 0)
    if "hidden" in overrides:
        overrides["hidden"] = tuple(overrides["hidden"])  # type: ignore[arg-type]
    factory = method_factory("den", fusion=FUSION, den_overrides=overrides)
    results: dict[str, list[float]] = {}
    for t in trials:
        method = factory(1280, t)
        assert isinstance(method, DenMethod)
        for task in tasks_of(orders[t]):
            method.learn({c: np.array(train[c], dtype=np.float32) for c in task})
        head = method.head
        assert head.analytic_term is not None
        x = np.concatenate([held[c] for c in head.categories]).astype(np.float32)
        y = np.concatenate([[i] * len(held[c]) for i, c in enumerate(head.categories)])
        net = head.logits(x, "network")
        results.setdefault("network", []).append(float((net.argmax(1) == y).mean()))
        scale = head.hparams.cosine_scale or 1.0
        # Both rules read the same statistics: set each one's rule and coefficient explicitly
        # (the preset's own rule is one of them). Keys: "ridge lam=L", "lam=L w=W", "lda a=A",
        # "lda a=A w=W".
        for rule, values, alone, summed in (
            ("ridge", LAMBDAS, "ridge lam={}", "lam={} w={}"),
            ("lda", SHRINKAGES, "lda a={}", "lda a={} w={}"),
        ):
            head.analytic_term.rule = rule  # type: ignore[assignment]
            for value in values:
                head.analytic_term.lam = value
                term = head.logits(x, "analytic")
                results.setdefault(alone.format(value), []).append(
                    float((term.argmax(1) == y).mean())
                )
                for w in WEIGHTS:
                    acc = float(((net + scale * w * term).argmax(1) == y).mean())
                    results.setdefault(summed.format(value, w), []).append(acc)
        print(f"order {t} done", flush=True)
    for key, accs in results.items():
        print(f"{key:24s} {100 * np.mean(accs):6.2f}  {[round(100 * a, 2) for a in accs]}")
    print(json.dumps({"name": name, "trials": trials, "over": overrides, "results": results}))


if __name__ == "__main__":
    over = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
    main(sys.argv[1], [int(t) for t in sys.argv[2].split(",")], over)
