"""Selective retraining (the paper's Algorithm 2): select the sub-network that feeds the task's
output units, breadth-first over non-zero weights, and retrain it alone with the drift
penalty (Eq. 3). The output-layer phase before it (Eq. 2) is :func:`models.den.phases.
train_output_layer`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from models.den.phases import train_masked
from models.den.reports import PhaseReport
from models.den.tasks import TaskData

if TYPE_CHECKING:
    from models.den.head import DenHead


def select_subnetwork(
    head: DenHead, target_outputs: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Breadth-first selection over non-zero weights, from the target outputs down.

    Returns boolean masks over h1 and h2 units.
    """
    tgt = torch.as_tensor(list(target_outputs), dtype=torch.long)
    s2 = (head.wo[tgt] != 0).any(dim=0)
    s1 = ((head.w2[s2] != 0) & head.w2_mask[s2]).any(dim=0)
    return s1, s2


def subnetwork_masks(head: DenHead, s1: torch.Tensor, s2: torch.Tensor) -> dict[str, torch.Tensor]:
    """Which entries of the six tensors belong to the sub-network of units ``s1``, ``s2``: the
    selected units' incoming weights and biases, and every output's weights from ``s2``."""
    return {
        "w1": s1[:, None].expand_as(head.w1).contiguous(),
        "b1": s1.clone(),
        "w2": (s2[:, None] & s1[None, :]) & head.w2_mask,
        "b2": s2.clone(),
        "wo": s2[None, :].expand_as(head.wo).contiguous(),
        "bo": torch.ones_like(head.bo, dtype=torch.bool),
    }


def selective_retrain(
    head: DenHead,
    data: TaskData,
    s1: torch.Tensor,
    s2: torch.Tensor,
    gen: torch.Generator,
    targets: Sequence[int] | None = None,
) -> PhaseReport:
    """Retrain only the selected sub-network (Eq. 3) with L1 and a drift penalty.

    ``targets`` (the task's output units): with ``input_skip``, only their skip rows train
    here; the output-layer phase before trains every row."""
    masks = subnetwork_masks(head, s1, s2)
    return train_masked(
        head, "selective-retraining", data, masks, gen, drift=True, skip_rows=targets
    )
