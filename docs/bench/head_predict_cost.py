"""Probe: head predict and novelty score of one row at 100 and 1,000 categories
(random weights and banks of the service's shapes, 4 banked rows per category; 2 torch threads).

    .venv/bin/python docs/bench/head_predict_cost.py
"""

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from models.den.head import DenHead
from models.den.params import DenHyperParams
from models.novelty import NoveltyModel, NoveltyParams

torch.set_num_threads(2)


def per_call_ms(fn: object, x: np.ndarray, n: int = 200) -> float:
    for _ in range(20):
        fn(x)  # type: ignore[operator]
    t = time.perf_counter()
    for _ in range(n):
        fn(x)  # type: ignore[operator]
    return (time.perf_counter() - t) / n * 1000


for n in (100, 1000):
    head = DenHead(1280, DenHyperParams.fast(), backbone_identity="probe")
    head.categories = [f"c{i}" for i in range(n)]
    head.w1, head.b1 = torch.randn(261, 1280), torch.zeros(261)
    head.w2, head.b2 = torch.randn(133, 261), torch.zeros(133)
    head.w2_mask = torch.ones(133, 261, dtype=torch.bool)
    head.wo, head.bo, head.wx = torch.randn(n, 133), torch.zeros(n), torch.randn(n, 1280)
    x = np.random.randn(1, 1280).astype(np.float32)
    bank = {f"c{i}": np.random.randn(4, 1280).astype(np.float32) for i in range(n)}
    novelty = NoveltyModel.fit(bank, NoveltyParams())
    print(
        f"{n} categories: predict {per_call_ms(head.predict, x):.3f} ms, "
        f"novelty score {per_call_ms(novelty.score, x):.3f} ms ({len(novelty.bank)} banked rows)"
    )
