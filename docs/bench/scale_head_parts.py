"""The active version's held-out rows of a kept ``den3d bench scale`` database, scored by the
head's parts: served, the DEN network alone, the analytic term alone, and the term under other
rules on the same statistics.

    .venv/bin/python docs/bench/scale_head_parts.py /tmp/scale2/k1000.db
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from sqlalchemy.orm import Session

from models.den import DenHead
from storage import example_repository, model_repository
from storage.db import make_engine

RULES = (("ridge", 0.3), ("lda", 0.03), ("lda", 0.1), ("lda", 0.3))


def main(path: str) -> None:
    torch.set_num_threads(1)
    with Session(make_engine(f"sqlite:///{path}")) as session:
        active = model_repository.get_active(session)
        if active is None:
            raise SystemExit("no active version in this database")
        version = model_repository.get_version(session, active.version)
        head = DenHead.from_bytes(version.head)
        rows = example_repository.held_out_features(
            session, version.backbone_identity, per_category=1000
        )
    index = {c: i for i, c in enumerate(head.categories)}
    kept = [(index[name], feats) for name, feats in rows.items() if name in index]
    x = np.concatenate([feats for _, feats in kept]).astype(np.float32)
    y = np.concatenate([[i] * len(feats) for i, feats in kept])
    print(f"version {active.version}: {len(head.categories)} categories, {len(y)} held-out rows")

    def accuracy(scores: np.ndarray) -> str:
        return f"{100 * float((scores.argmax(1) == y).mean()):.1f} %"

    print("served", accuracy(head.logits(x)))
    print("network alone", accuracy(head.logits(x, "network")))
    print(f"analytic term alone ({head.hparams.analytic})", accuracy(head.logits(x, "analytic")))
    term = head.analytic_term
    if term is not None:
        for rule, lam in RULES:
            term.rule, term.lam = rule, lam  # type: ignore[assignment]
            print(f"  {rule} {lam}", accuracy(head.logits(x, "analytic")))


if __name__ == "__main__":
    main(sys.argv[1])
