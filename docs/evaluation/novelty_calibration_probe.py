"""Validation-only probe of novelty calibration rules; never reads a test split.

For COIL-100, COIL-20 and synthetic40 on the service's default features (cached by ``den3d
evaluate``): the last 25 % of every category's training rows are held back (as ``den3d evaluate
--validation`` does: COIL's training angles 45-55 degrees, synthetic's last training instances).
For 10 category orders and 2, 5, 10, 20, 40 and 70 taught categories, a knn novelty model
(16 banked per category) is fitted on the remaining training rows of the taught categories, and
its threshold is calibrated by each rule to a 5 % false-unknown target. Printed per dataset
and rule: the mean realised false-unknown rate on the held-back rows of taught categories and
the mean share of held-back rows of untaught categories flagged. From the repo root:

    .venv/bin/python docs/evaluation/novelty_calibration_probe.py

Rules (how the calibration scores of banked rows are held out):
``split`` (models/novelty.py's default): each category split in two by similarity,
each half scored against the other half and every other category; ``random-half``: the same
with a random split; ``leave-one-out``: each row against every other row.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from models.backbone import build_backbone
from models.evaluation.datasets import load_dataset
from models.evaluation.features import dataset_features
from models.evaluation.protocol import category_orders
from models.evaluation.runner import validation_split
from models.novelty import NoveltyModel, NoveltyParams, _two_means

ROOT = Path(__file__).resolve().parents[3] / "shared" / "datasets"
TARGET = 0.05
SIZES = (2, 5, 10, 20, 40, 70)


def held_out(bank: np.ndarray, groups: np.ndarray) -> np.ndarray:
    sim = bank @ bank.T
    sim[groups[:, None] == groups[None, :]] = -np.inf
    return 1.0 - sim.max(axis=1)


def threshold(scores: np.ndarray) -> float:
    n = len(scores)
    rank = min(n, math.ceil((n + 1) * (1 - TARGET)))
    return float(np.sort(scores)[rank - 1])


def rule_groups(rule: str, model: NoveltyModel, rng: np.random.Generator) -> np.ndarray:
    labels = model.bank_labels
    groups = np.arange(len(labels)) + 10**6  # leave-one-out: every row its own group
    if rule == "leave-one-out":
        return groups
    for c in np.unique(labels):
        members = np.flatnonzero(labels == c)
        if len(members) < 2:
            continue
        if rule == "split":
            halves = _two_means(model.bank[members])
        else:
            halves = np.zeros(len(members), dtype=np.int64)
            halves[rng.permutation(len(members))[: len(members) // 2]] = 1
        groups[members] = c * 2 + halves
    return groups


def main() -> None:
    backbone = build_backbone("efficientnet-lite0")
    datasets = {
        "coil-100": load_dataset("coil-100", ROOT / "coil-100"),
        "coil-20": load_dataset("coil-20", ROOT / "coil-20"),
        "synthetic40": load_dataset("synthetic"),
    }
    rules = ("split", "random-half", "leave-one-out")
    for name, ds in datasets.items():
        fs = dataset_features(ds, backbone, "per-view-max-colour", progress=False)
        seen_rows, held = validation_split(fs.by_category("train"), 0.25)
        cats = sorted(seen_rows)
        results: dict[str, list[tuple[float, float]]] = {r: [] for r in rules}
        for t, order in enumerate(category_orders(cats, 10, 0)):
            rng = np.random.default_rng(t)
            for n in (s for s in SIZES if s < len(order)):
                taught, untaught = order[:n], order[n:]
                model = NoveltyModel.fit({c: seen_rows[c] for c in taught}, NoveltyParams())
                known = model.score(np.concatenate([held[c] for c in taught]))
                unknown = model.score(np.concatenate([held[c] for c in untaught]))
                for rule in rules:
                    th = threshold(held_out(model.bank, rule_groups(rule, model, rng)))
                    results[rule].append((float((known > th).mean()), float((unknown > th).mean())))
        for rule, values in results.items():
            a = np.array(values)
            print(
                f"{name:12s} {rule:12s} false-unknown {100 * a[:, 0].mean():5.1f} % "
                f"(worst {100 * a[:, 0].max():5.1f} %)  untaught flagged "
                f"{100 * a[:, 1].mean():5.1f} %  [{len(a)} fits]",
                flush=True,
            )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
