"""Dynamic expansion (the paper's Algorithm 3): ``k`` new units per hidden layer, trained alone
(Eq. 4), then the new units that turned out useless removed.

New h1 units read every input; new h2 units read every h1 unit (old and new); old h2 units
never read new h1 units (``w2_mask``, kept for the life of the head); new h2 units feed every
output."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from models.den.network import hidden, init_weights, outputs, zero_small
from models.den.reports import PhaseReport
from models.den.tasks import TaskData
from models.den.training import Objective, fit

if TYPE_CHECKING:
    from models.den.head import DenHead


def expand(head: DenHead, k: int, gen: torch.Generator) -> tuple[int, int]:
    """Add ``k`` units to each hidden layer. Old weights are untouched."""
    std = head.hparams.init_std
    h1, h2 = head.hidden_sizes
    head.w1 = torch.cat([head.w1, init_weights((k, head.feature_dim), gen, std)])
    head.b1 = torch.cat([head.b1, torch.zeros(k)])
    w2 = torch.zeros((h2 + k, h1 + k))
    w2[:h2, :h1] = head.w2
    w2[h2:, :] = init_weights((k, h1 + k), gen, std)
    head.w2 = w2
    head.b2 = torch.cat([head.b2, torch.zeros(k)])
    mask = torch.zeros((h2 + k, h1 + k), dtype=torch.bool)
    mask[:h2, :h1] = head.w2_mask
    mask[h2:, :] = True
    head.w2_mask = mask
    head.wo = torch.cat([head.wo, init_weights((head.wo.shape[0], k), gen, std)], dim=1)
    return k, k


def train_new_units(
    head: DenHead, data: TaskData, added: tuple[int, int], gen: torch.Generator
) -> PhaseReport:
    """Eq. 4: only the new units' weights train; old activations are precomputed once."""
    k1, k2 = added
    h1, h2 = head.hidden_sizes
    o1, o2 = h1 - k1, h2 - k2
    with torch.no_grad():
        old = (head.w1[:o1], head.b1[:o1], head.w2[:o2, :o1], head.b2[:o2])
        a1_tr, base_tr = hidden(data.x_train, *old)
        a1_va, base_va = hidden(data.x_val, *old)
    w1n = head.w1[o1:].clone().requires_grad_(True)
    b1n = head.b1[o1:].clone().requires_grad_(True)
    w2n = head.w2[o2:].clone().requires_grad_(True)
    b2n = head.b2[o2:].clone().requires_grad_(True)
    won = head.wo[:, o2:].clone().requires_grad_(True)
    scale = head.hparams.cosine_scale

    def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        if val:
            x, a1, base = data.x_val, a1_va, base_va
        elif idx is None:
            x, a1, base = data.x_train, a1_tr, base_tr
        else:
            x, a1, base = data.x_train[idx], a1_tr[idx], base_tr[idx]
        n1 = torch.relu(x @ w1n.T + b1n)
        n2 = torch.relu(torch.cat([a1, n1], dim=1) @ w2n.T + b2n)
        if scale is not None:
            wo = torch.cat([head.wo[:, :o2], won], dim=1)
            return outputs(scale, torch.cat([base, n2], dim=1), wo, head.bo, x, head.wx)
        out = base @ head.wo[:, :o2].T + head.bo + n2 @ won.T
        return out + x @ head.wx.T if head.wx.shape[1] > 0 else out

    objective = Objective(
        [w1n, b1n, w2n, b2n, won], forward, [(w1n, None), (w2n, None), (won, None)]
    )
    rep = fit(head.hparams, "dynamic-expansion", data, objective, gen)

    def trained(w: torch.Tensor) -> torch.Tensor:
        everywhere = torch.ones_like(w, dtype=torch.bool)
        return zero_small(w.detach(), everywhere, head.hparams.zero_threshold)

    with torch.no_grad():
        head.w1[o1:] = trained(w1n)
        head.b1[o1:] = b1n.detach()
        head.w2[o2:] = trained(w2n)
        head.b2[o2:] = b2n.detach()
        head.wo[:, o2:] = trained(won)
    return rep


def prune_new_units(head: DenHead, added: tuple[int, int], eps: float) -> tuple[int, int]:
    """Remove new units whose outgoing weights are all below ``eps`` (top layer first)."""
    k1, k2 = added
    h1, h2 = head.hidden_sizes
    o1, o2 = h1 - k1, h2 - k2
    useless2 = (head.wo[:, o2:].abs() < eps).all(dim=0)
    keep2 = torch.cat([torch.ones(o2, dtype=torch.bool), ~useless2])
    head.w2 = head.w2[keep2]
    head.w2_mask = head.w2_mask[keep2]
    head.b2 = head.b2[keep2]
    head.wo = head.wo[:, keep2]
    # Outgoing weights of a new h1 unit go only to (surviving) new h2 units.
    useless1 = (head.w2[o2:, o1:].abs() < eps).all(dim=0)
    keep1 = torch.cat([torch.ones(o1, dtype=torch.bool), ~useless1])
    head.w1 = head.w1[keep1]
    head.b1 = head.b1[keep1]
    head.w2 = head.w2[:, keep1]
    head.w2_mask = head.w2_mask[:, keep1]
    return int(useless1.sum()), int(useless2.sum())
