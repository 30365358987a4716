"""Scratch check (docs/evaluation/ablation.md "Why den trails ncm with one training
triplet"): teach ``den`` each category's one training triplet plus rows pooled from subsets of
its three views (max over each pair of views: ``pairs``; and each view alone:
``pairs+singles``; ``none``: the triplet only, as ``den3d evaluate``), then measure on the
validation rows of ``den3d evaluate --validation --train-triplets 1``, in its category orders.
Also prints cosine NCM on the mean of the same rows. Reads no test split.

    .venv/bin/python docs/evaluation/tuning/view_subsets_scratch.py coil-100 pairs 0,1,2
"""

import sys

import numpy as np
import torch

from models.backbone import build_backbone
from models.evaluation.datasets import load_dataset
from models.evaluation.features import dataset_features
from models.evaluation.methods import method_factory
from models.evaluation.protocol import category_orders, run_trial
from models.evaluation.runner import few_shot, validation_split
from models.fusion import ViewFusion, to_unit_range

torch.set_num_threads(1)
FUSION = "per-view-max-colour"
name = sys.argv[1]
mode = sys.argv[2]
trials = [int(a) for a in sys.argv[3].split(",")]
over = dict(kv.split("=") for kv in sys.argv[4:])
over = {k: (float(v) if "." in v else int(v)) for k, v in over.items()}
data_dir = None if name == "synthetic" else f"../shared/datasets/{name}"
ds = load_dataset(name, data_dir)
bb = build_backbone(num_threads=1)
fs = dataset_features(ds, bb, FUSION, progress=False)
rows = fs.by_category("train")
seen, held = validation_split(rows, 0.25)
shots = 1 if name != "synthetic" else 0
train = few_shot(seen, shots) if shots else seen
# sample indices per category, train split, dataset order
idx = {}
for i, s in enumerate(ds.samples):
    if s.split == "train":
        idx.setdefault(s.category, []).append(i)
fusion = ViewFusion(FUSION)
size = bb.image_size
aug = {}
for c in sorted(train):
    n_seen = len(seen[c])
    if shots:  # the rows few_shot picks from the seen rows, as indices
        picks = np.unique(np.round(np.linspace(0, n_seen - 1, shots)).astype(int))
    else:
        picks = np.arange(n_seen)
    samples = [ds.samples[idx[c][p]] for p in picks]
    grey = np.stack([s.render(size) for s in samples])
    colour = np.stack([s.render_colour(size) for s in samples])
    inputs = fusion.arrays(grey, colour)
    flat = bb.embed(to_unit_range(inputs.reshape(-1, *inputs.shape[2:]))).reshape(
        len(samples), 3, -1
    )
    full = flat.max(1)
    assert np.allclose(full, train[c], atol=1e-4), (c, np.abs(full - train[c]).max())
    out = [full]
    if mode in ("pairs", "pairs+singles"):
        out += [np.maximum(flat[:, a], flat[:, b]) for a, b in ((0, 1), (0, 2), (1, 2))]
    if mode == "pairs+singles":
        out += [flat[:, k] for k in range(3)]
    aug[c] = np.concatenate(out).astype(np.float32)
cats = sorted(set(train) & set(held))
orders = category_orders(cats, 10, 0)
factory = method_factory("den", fusion=FUSION, den_overrides=over)
ncm_means = np.stack([aug[c].mean(0) / np.linalg.norm(aug[c].mean(0)) for c in cats])
xv = np.concatenate([held[c] for c in cats])
yv = np.concatenate([[i] * len(held[c]) for i, c in enumerate(cats)])
xvn = xv / np.linalg.norm(xv, axis=1, keepdims=True)
ncm = 100 * np.mean((xvn @ ncm_means.T).argmax(1) == yv)
print(f"{name} {mode}: ncm on these rows {ncm:.2f}, rows per category {len(aug[cats[0]])}")
res = []
for t in trials:
    r = run_trial(factory, aug, held, orders[t], t)
    res.append(100 * r.accuracy[-1])
    print(f"  order {t}: den {res[-1]:.2f}", flush=True)
print(f"{name} {mode} {over}: mean {np.mean(res):.2f} {[round(x, 2) for x in res]}")
