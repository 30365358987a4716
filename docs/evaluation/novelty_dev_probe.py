"""Dev-set probe of novelty threshold rules on COIL-20; tuning only, no test data.

60 trials: 2-12 taught objects, 2-12 taught triplets each, taught angles either spread around
the object or clustered 10 degrees apart; the other COIL-20 objects are the unknowns. Prints,
per threshold rule, the mean (max) false-unknown rate on the untaught angles of taught objects
and the mean (min) share of unknown objects flagged, and the mean AUROC. From the repo root:

    .venv/bin/python docs/evaluation/novelty_dev_probe.py

Rules: ``split`` is what models/novelty.py ships (split-half calibration); ``b05`` raises it to
the 5th percentile of between-category scores; ``g1.5`` multiplies it by 1.5.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.backbone import build_backbone
from models.novelty import NoveltyModel, _between_category_scores
from models.views import ViewTriplet, stack_tensors

ROOT = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "coil-20"


def main() -> None:
    backbone = build_backbone("efficientnet-lite0", runtime="onnxruntime")
    features = {}
    for obj in range(1, 21):
        triplets = [
            ViewTriplet.from_images(
                [(ROOT / f"obj{obj}__{start + k}.png").read_bytes() for k in (0, 24, 48)]
            )
            for start in range(24)
        ]
        features[obj] = backbone.embed(stack_tensors(triplets))
    rng = np.random.default_rng(0)
    results: dict[tuple[str, bool], list[tuple[float, float]]] = {}
    aurocs = []
    for trial in range(60):
        n = int(rng.choice([2, 3, 5, 8, 12]))
        per = int(rng.choice([2, 4, 6, 12]))
        clustered = trial % 2 == 0
        objects = rng.permutation(np.arange(1, 21))
        taught, novel = objects[:n], objects[n:]
        offset = int(rng.integers(0, 24))
        step = 2 if clustered else 24 // per
        taught_idx = [(offset + i * step) % 24 for i in range(per)]
        held_idx = [i for i in range(24) if i not in taught_idx]
        model = NoveltyModel.fit({str(o): features[o][taught_idx] for o in taught})
        known = model.score(np.concatenate([features[o][held_idx] for o in taught]))
        unknown = model.score(np.concatenate([features[o] for o in novel]))
        aurocs.append(float((unknown[:, None] > known[None, :]).mean()))
        between = _between_category_scores("knn", model.bank, model.bank_labels, n)
        rules = {
            "split": model.threshold,
            "b05": max(model.threshold, float(np.quantile(between, 0.05))),
            "g1.5": 1.5 * model.threshold,
        }
        for rule, threshold in rules.items():
            results.setdefault((rule, clustered), []).append(
                (float(np.mean(known > threshold)), float(np.mean(unknown > threshold)))
            )
    for (rule, clustered), values in sorted(results.items()):
        a = np.array(values)
        print(
            f"{rule:6s} {'clustered' if clustered else 'spread':9s} "
            f"false-unknown {a[:, 0].mean():.3f} (max {a[:, 0].max():.2f})  "
            f"unknown flagged {a[:, 1].mean():.3f} (min {a[:, 1].min():.2f})"
        )
    print(f"AUROC mean {np.mean(aurocs):.4f} over {len(aurocs)} trials")


if __name__ == "__main__":
    main()
