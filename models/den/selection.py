"""Selective retraining (the paper's Algorithm 2): select the sub-network that feeds the task's
output units, breadth-first over non-zero weights, and retrain it alone with the drift
penalty (Eq. 3). The output-layer phase before it (Eq. 2) is :func:`models.den.phases.
train_output_layer`."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from models.den.params import DenHyperParams
from models.den.phases import train_masked
from models.den.reports import PhaseReport
from models.den.tasks import TaskData
from models.den.weights import DenWeights


def select_subnetwork(
    weights: DenWeights, hp: DenHyperParams, target_outputs: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Breadth-first selection over non-zero weights, from the target outputs down.

    With ``select_mass`` set, each layer keeps only the fewest of those units that carry that
    share of the absolute weight mass from the layer above (:func:`_by_mass`).
    Returns boolean masks over h1 and h2 units; every unit without ``selective``.
    """
    if not hp.selective:
        h1, h2 = weights.hidden_sizes
        return torch.ones(h1, dtype=torch.bool), torch.ones(h2, dtype=torch.bool)
    q = hp.select_mass
    tgt = torch.as_tensor(list(target_outputs), dtype=torch.long)
    wo = weights.wo[tgt].abs()
    s2 = (wo != 0).any(dim=0)
    if q is not None:
        s2 = _by_mass(wo.sum(dim=0), q)
    w2 = (weights.w2[s2] * weights.w2_mask[s2]).abs()
    s1 = (w2 != 0).any(dim=0)
    if q is not None:
        s1 = _by_mass(w2.sum(dim=0), q)
    return s1, s2


def _by_mass(mass: torch.Tensor, q: float) -> torch.Tensor:
    """The fewest units whose ``mass`` adds up to at least ``q`` of the total (zero-mass units
    never); ties broken by unit index, so the selection is deterministic."""
    selected = torch.zeros(len(mass), dtype=torch.bool)
    total = float(mass.sum())
    if total <= 0:
        return selected
    order = torch.argsort(-mass, stable=True)
    cumulative = torch.cumsum(mass[order], dim=0)
    # The first index at which the running mass reaches q * total, inclusive.
    n = int(torch.searchsorted(cumulative, torch.tensor(q * total * (1 - 1e-6)))) + 1
    selected[order[: min(n, len(mass))]] = True
    return selected & (mass > 0)


def subnetwork_masks(
    weights: DenWeights, s1: torch.Tensor, s2: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Which entries of the six tensors belong to the sub-network of units ``s1``, ``s2``: the
    selected units' incoming weights and biases, and every output's weights from ``s2``."""
    return {
        "w1": s1[:, None].expand_as(weights.w1).contiguous(),
        "b1": s1.clone(),
        "w2": (s2[:, None] & s1[None, :]) & weights.w2_mask,
        "b2": s2.clone(),
        "wo": s2[None, :].expand_as(weights.wo).contiguous(),
        "bo": torch.ones_like(weights.bo, dtype=torch.bool),
    }


def selective_retrain(
    weights: DenWeights,
    data: TaskData,
    hp: DenHyperParams,
    gen: torch.Generator,
    s1: torch.Tensor,
    s2: torch.Tensor,
    targets: Sequence[int] | None = None,
) -> PhaseReport:
    """Retrain only the selected sub-network (Eq. 3) with L1 and a drift penalty.

    ``targets`` (the task's output units): with ``input_skip``, only their skip rows train
    here; the output-layer phase before trains every row, or (``output_skip_rows='targets'``,
    the ``fast`` preset) the same rows."""
    masks = subnetwork_masks(weights, s1, s2)
    return train_masked(
        weights,
        data,
        hp,
        gen,
        name="selective-retraining",
        masks=masks,
        drift=True,
        skip_rows=targets,
    )
