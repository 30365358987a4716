"""Scratch check (docs/evaluation/ablation.md "Offline: a whitened class-mean term"):
final accuracy of class-mean and LDA rules on a dataset's validation rows (the split of
``den3d evaluate --validation``), fp32 per-view colour features from the evaluation cache
(embedded on a miss). Not GCA, no category orders: every rule here ends order-independent.

    .venv/bin/python docs/evaluation/whitened_ncm.py synthetic
    .venv/bin/python docs/evaluation/whitened_ncm.py coil-100 1   # one training triplet
"""

from __future__ import annotations

import sys
from collections.abc import Mapping

import numpy as np

from models.backbone import build_backbone
from models.evaluation.datasets import load_dataset
from models.evaluation.features import dataset_features
from models.evaluation.runner import few_shot, validation_split

FUSION = "per-view-max-colour"


def unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def stacked(rows: Mapping[str, np.ndarray], cats: list[str]) -> tuple[np.ndarray, np.ndarray]:
    x = np.concatenate([rows[c] for c in cats]).astype(np.float64)
    y = np.concatenate([[i] * len(rows[c]) for i, c in enumerate(cats)])
    return x, y


def main(name: str, shots: int) -> None:
    data_dir = None if name == "synthetic" else f"../shared/datasets/{name}"
    dataset = load_dataset(name, data_dir)
    features = dataset_features(dataset, build_backbone(runtime="eager", fusion=FUSION), FUSION)
    seen, held = validation_split(features.by_category("train"), 0.25)
    if shots:
        seen = few_shot(seen, shots)
    cats = sorted(seen)
    x_tr, y_tr = stacked(seen, cats)
    x_va, y_va = stacked(held, cats)
    print(f"{name}: {len(x_tr)} training rows, {len(x_va)} validation rows")
    for norm in ("raw", "l2"):
        tr, va = (x_tr, x_va) if norm == "raw" else (unit(x_tr), unit(x_va))
        report(norm, tr, y_tr, va, y_va, len(cats))


def report(
    norm: str, tr: np.ndarray, y_tr: np.ndarray, va: np.ndarray, y_va: np.ndarray, n: int
) -> None:
    means = np.stack([tr[y_tr == i].mean(0) for i in range(n)])
    centred = tr - means[y_tr]
    within = centred.T @ centred / len(tr)
    dim = within.shape[0]

    def acc(scores: np.ndarray) -> float:
        return float(100 * np.mean(scores.argmax(1) == y_va))

    def lda(cov: np.ndarray) -> float:
        w = means @ np.linalg.inv(cov)
        return acc(va @ w.T - 0.5 * np.sum(w * means, axis=1))

    print(f"[{norm}] cosine NCM {acc(unit(va) @ unit(means).T):.2f}")
    print(f"[{norm}] SLDA (shrinkage 1e-4) {lda((1 - 1e-4) * within + 1e-4 * np.eye(dim)):.2f}")
    values, vectors = np.linalg.eigh(within)
    for a in (0.01, 0.1, 0.3, 1.0, 3.0):
        lam = a * np.trace(within) / dim
        whiten = vectors @ np.diag(1 / np.sqrt(np.maximum(values, 0) + lam)) @ vectors.T
        white = acc(unit(va @ whiten) @ unit(means @ whiten).T)
        print(
            f"[{norm}] shrinkage {a} * trace/d: LDA {lda(within + lam * np.eye(dim)):.2f}, "
            f"whitened cosine NCM {white:.2f}"
        )


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 0)
