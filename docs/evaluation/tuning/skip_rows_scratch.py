"""Scratch driver (docs/evaluation/ablation.md "Why den trails ncm with one training
triplet"): ``den3d evaluate`` with the ``den`` head's skip rows frozen at their imprint (the
class-mean direction of each category's first training rows) or trained at a fraction of the
learning rate. It patches :mod:`models.den.phases` and :mod:`models.den.training` in this
process only; nothing in the package reads it.

    .venv/bin/python docs/evaluation/tuning/skip_rows_scratch.py frozen|lr0.1 EVALUATE-ARGS...
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import torch

from models.den import phases, training

MODE = sys.argv[1]
SCALE = 0.0 if MODE == "frozen" else float(MODE.removeprefix("lr"))
_init = phases.SkipRows.__init__


def _skip_rows_init(
    self: phases.SkipRows, head: Any, data: Any, rows: Sequence[int] | None
) -> None:
    # Every phase goes through SkipRows (None: every row), so the skip weights are one tensor
    # the optimiser can tell apart; frozen trains none of them.
    if MODE == "frozen":
        rows = []
    elif rows is None:
        rows = range(head.wx.shape[0])
    _init(self, head, data, rows)
    self.weights._den3d_skip = True  # type: ignore[attr-defined]


def _skip_rows(head: Any, data: Any, rows: Sequence[int] | None) -> phases.SkipRows | None:
    if head.wx.shape[1] == 0 or head.hparams.cosine_scale is None:
        return None
    return phases.SkipRows(head, data, rows)  # type: ignore[arg-type]


def _adam(params: list[torch.Tensor], lr: float, kernel: str = "foreach") -> torch.optim.Adam:
    skip = [p for p in params if getattr(p, "_den3d_skip", False) and p.numel()]
    rest = [p for p in params if not getattr(p, "_den3d_skip", False)]
    groups: list[dict[str, Any]] = [{"params": rest}]
    if skip and SCALE > 0:
        groups.append({"params": skip, "lr": lr * SCALE})
    if kernel == "fused":
        return torch.optim.Adam(groups, lr=lr, fused=True)
    return torch.optim.Adam(groups, lr=lr, foreach=True)


if __name__ == "__main__":
    phases.SkipRows.__init__ = _skip_rows_init  # type: ignore[method-assign]
    phases._skip_rows = _skip_rows
    training.adam = _adam
    from service.cli import main

    sys.exit(main(["evaluate", *sys.argv[2:]]))
