"""Dynamic expansion (the paper's Algorithm 3): the training of the new units alone (Eq. 4).

:meth:`DenWeights.expand <models.den.weights.DenWeights.expand>` adds ``k`` units per hidden
layer (new h1 units read every input; new h2 units read every h1 unit, old and new; old h2
units never read new h1 units, ``w2_mask``; new h2 units feed every output), and
:meth:`DenWeights.prune_new_units <models.den.weights.DenWeights.prune_new_units>` removes the
new units that turned out useless."""

from __future__ import annotations

from dataclasses import replace

import torch

from models.den.network import hidden, zero_small
from models.den.params import DenHyperParams
from models.den.reports import PhaseReport
from models.den.tasks import TaskData
from models.den.training import Objective, fit
from models.den.weights import DenWeights


def train_new_units(
    weights: DenWeights,
    data: TaskData,
    hp: DenHyperParams,
    gen: torch.Generator,
    added: tuple[int, int],
) -> PhaseReport:
    """Eq. 4: only the weights of the ``added`` (last) units train; old activations are
    precomputed once."""
    k1, k2 = added
    h1, h2 = weights.hidden_sizes
    o1, o2 = h1 - k1, h2 - k2
    with torch.no_grad():
        old = (weights.w1[:o1], weights.b1[:o1], weights.w2[:o2, :o1], weights.b2[:o2])
        a1_tr, base_tr = hidden(data.x_train, *old)
        a1_va, base_va = hidden(data.x_val, *old)
    w1n = weights.w1[o1:].clone().requires_grad_(True)
    b1n = weights.b1[o1:].clone().requires_grad_(True)
    w2n = weights.w2[o2:].clone().requires_grad_(True)
    b2n = weights.b2[o2:].clone().requires_grad_(True)
    won = weights.wo[:, o2:].clone().requires_grad_(True)
    scale = hp.cosine_scale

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
            net = replace(weights, wo=torch.cat([weights.wo[:, :o2], won], dim=1))
            return net.outputs(scale, torch.cat([base, n2], dim=1), x)
        out = base @ weights.wo[:, :o2].T + weights.bo + n2 @ won.T
        return out + x @ weights.wx.T if weights.has_skip else out

    objective = Objective(
        [w1n, b1n, w2n, b2n, won], forward, [(w1n, None), (w2n, None), (won, None)]
    )
    rep = fit(hp, "dynamic-expansion", data, objective, gen)

    def trained(w: torch.Tensor) -> torch.Tensor:
        everywhere = torch.ones_like(w, dtype=torch.bool)
        return zero_small(w.detach(), everywhere, hp.zero_threshold)

    with torch.no_grad():
        weights.w1[o1:] = trained(w1n)
        weights.b1[o1:] = b1n.detach()
        weights.w2[o2:] = trained(w2n)
        weights.b2[o2:] = b2n.detach()
        weights.wo[:, o2:] = trained(won)
    return rep
