"""Scratch check (docs/evaluation/ablation.md "Why den trails ncm with one training
triplet"): teach ``den`` (the ``fast`` preset) one-triplet COIL-100's validation split in the
category orders of ``den3d evaluate --seed 0``, then split the final head's score
``s/2 * (cos(h2, w_c) + cos(x, v_c))`` into its two terms and measure each alone, beside cosine
NCM on the same single training row per category. Prints every validation triplet the head
gets wrong, with what each term and NCM said. Reads no test split.

    .venv/bin/python docs/evaluation/one_triplet_terms.py 0,1,2   # orders (trial indices)
"""

from __future__ import annotations

import sys
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F

from models.backbone import build_backbone
from models.den.network import cosines, hidden
from models.evaluation.datasets import load_dataset
from models.evaluation.features import dataset_features
from models.evaluation.methods import DenMethod, method_factory
from models.evaluation.protocol import category_orders, tasks_of
from models.evaluation.runner import few_shot, validation_split

FUSION = "per-view-max-colour"


def main(trials: list[int]) -> None:
    torch.set_num_threads(1)
    dataset = load_dataset("coil-100", "../shared/datasets/coil-100")
    features = dataset_features(dataset, build_backbone(num_threads=1), FUSION)
    seen, held = validation_split(features.by_category("train"), 0.25)
    train = few_shot(seen, 1)
    orders = category_orders(sorted(set(train) & set(held)), 10, 0)
    factory = method_factory("den", fusion=FUSION)
    for t in trials:
        method = factory(1280, t)
        assert isinstance(method, DenMethod)
        task_of: dict[str, int] = {}
        for i, task in enumerate(tasks_of(orders[t])):
            method.learn({c: np.array(train[c], dtype=np.float32) for c in task})
            task_of.update({c: i for c in task})
        terms(t, method, train, held, task_of)


def terms(
    t: int,
    method: DenMethod,
    train: dict[str, np.ndarray],
    held: Mapping[str, np.ndarray],
    task_of: dict[str, int],
) -> None:
    head = method.head
    cats = head.categories
    x = head._prepare(np.concatenate([held[c] for c in cats]).astype(np.float32))
    y = np.concatenate([[i] * len(held[c]) for i, c in enumerate(cats)])
    rows = head._prepare(np.stack([train[c][0] for c in cats]).astype(np.float32))
    with torch.no_grad():
        _, h2 = hidden(x, head.w1, head.b1, head.w2, head.b2)
        hid = cosines(h2, head.wo).numpy()
        skip = cosines(x, head.wx).numpy()
        ncm = cosines(x, rows).numpy()
        moved = F.cosine_similarity(head.wx, F.normalize(rows, dim=1), dim=1).numpy()

    def acc(scores: np.ndarray) -> str:
        return f"{100 * np.mean(scores.argmax(1) == y):.2f}"

    print(
        f"order {t}: den {acc(hid + skip)}, hidden term alone {acc(hid)}, skip term alone "
        f"{acc(skip)}, ncm {acc(ncm)}, hidden term + ncm {acc(hid + ncm)}; cosine of each "
        f"skip row to its training row: median {np.median(moved):.3f}, min {moved.min():.3f}",
        flush=True,
    )
    for j in np.nonzero((hid + skip).argmax(1) != y)[0]:
        c, p = cats[y[j]], cats[(hid + skip)[j].argmax()]
        said = [cats[s[j].argmax()] for s in (hid, skip, ncm)]
        print(
            f"  wrong: {c} (task {task_of[c]}) -> {p} (task {task_of[p]}); hidden term "
            f"{said[0]}, skip term {said[1]}, ncm {said[2]}"
        )


if __name__ == "__main__":
    main([int(a) for a in (sys.argv[1] if len(sys.argv) > 1 else "0,1,2").split(",")])
