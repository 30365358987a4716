"""Choose joint-lr's weight decay on validation rows only: never reads the test split.

For each fusion's cached COIL-100 features (``den3d evaluate`` fills the cache), the training
rows of every category are split as ``den3d evaluate --validation`` does (the last 25 %, i.e.
training angles k = 9..11, are measured; k = 0..8 learn), optionally cut to N triplets per
category as ``--train-triplets N``, and :class:`LogisticMethod` is fitted once on all 100
categories: what joint-lr's last task fits. Prints validation accuracy per weight decay.

    .venv/bin/python docs/evaluation/tuning/joint_lr_weight_decay.py [FUSION ...]
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from models.backbone import build_backbone
from models.evaluation.datasets import load_dataset
from models.evaluation.features import dataset_features
from models.evaluation.methods import LogisticConfig, LogisticMethod
from models.evaluation.runner import few_shot, validation_split

torch.set_num_threads(1)
fusions = sys.argv[1:] or ["per-view-max-colour"]
ds = load_dataset("coil-100", "../shared/datasets/coil-100")
bb = build_backbone(num_threads=1)
for fusion in fusions:
    fs = dataset_features(ds, bb, fusion, progress=False)
    seen, held = validation_split(fs.by_category("train"), 0.25)
    x_val = np.concatenate(list(held.values()))
    y_val = [c for c, r in held.items() for _ in r]
    for shots in (None, 1):
        train = few_shot(seen, shots) if shots else seen
        for wd in (1e-5, 1e-4, 1e-3, 1e-2, 1e-1):
            method = LogisticMethod(
                "joint-lr", x_val.shape[1], LogisticConfig(weight_decay=wd), fusion
            )
            method.learn(train)
            acc = float(np.mean(np.array(method.predict(x_val)) == np.array(y_val)))
            label = f"{shots} triplet(s)" if shots else "all 9 triplets"
            print(
                f"{fusion:22s} {label:15s} weight_decay={wd:g}: validation {100 * acc:.2f} %",
                flush=True,
            )
