"""The training phases that update existing weights: the first task's whole network (Eq. 1),
the output layer alone (Eq. 2), and the masked trainer behind both Eq. 1 and selective
retraining (Eq. 3, :mod:`models.den.selection`); and the imprinting of new categories' output
weights in cosine mode before them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from models.den.network import cosines, hidden, outputs, zero_small
from models.den.reports import PhaseReport
from models.den.tasks import TaskData
from models.den.training import Forward, Objective, fit

if TYPE_CHECKING:
    from models.den.head import DenHead

LAYERS = ("w1", "b1", "w2", "b2", "wo", "bo")
"""The six tensors every phase may train (``wx``, the skip weights, comes with the outputs)."""
_PENALISED = ("w1", "w2", "wo")
_HIDDEN = ("w1", "w2")
FAST_MASKS = True
"""Skip the masking a free mask does not need, and add the hidden layers' drift gradient in
the gradient hook (:func:`train_masked`); False runs the plain graph the fast path must match
byte for byte (tests/models/den/test_phases.py)."""


def imprint(head: DenHead, data: TaskData, labels: Sequence[int]) -> None:
    """Cosine mode: a new category's weights = mean h2 activation of its training rows (and its
    skip row the mean direction of its inputs); old rows keep their scale."""
    with torch.no_grad():
        _, h2 = hidden(data.x_train, head.w1, head.b1, head.w2, head.b2)
        h2 = F.normalize(h2, dim=1, eps=1e-8)
        old = [i for i in range(head.wo.shape[0]) if i not in set(labels)]
        norm = float(head.wo[old].norm(dim=1).mean()) if old else 1.0
        for label in labels:
            rows = h2[data.y_train == label]
            if len(rows):
                head.wo[label] = F.normalize(rows.mean(0), dim=0, eps=1e-8) * norm
        if head.wx.shape[1] > 0:
            xn = F.normalize(data.x_train, dim=1, eps=1e-8)
            for label in labels:
                rows = xn[data.y_train == label]
                if len(rows):
                    head.wx[label] = F.normalize(rows.mean(0), dim=0, eps=1e-8)


class SkipRows:
    """Training only some rows of the skip weights (cosine mode with ``input_skip``): ``rows``
    train as :attr:`weights`, every other row's cosines are fixed for the phase (computed
    once, here), so a phase's cost does not grow with every category the head knows."""

    def __init__(self, head: DenHead, data: TaskData, rows: Sequence[int]) -> None:
        self.rows = torch.as_tensor(list(rows), dtype=torch.long)
        self.weights = head.wx[self.rows].clone().requires_grad_(True)
        with torch.no_grad():
            self._train = cosines(data.x_train, head.wx)
            self._val = cosines(data.x_val, head.wx)

    def cosines(self, x: torch.Tensor, idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        """The skip term's cosines of the rows ``x`` (validation, all training or ``idx``)."""
        fixed = self._val if val else (self._train if idx is None else self._train[idx])
        return fixed.index_copy(1, self.rows, cosines(x, self.weights))

    def written_into(self, wx: torch.Tensor) -> torch.Tensor:
        """A copy of ``wx`` with the trained rows in place."""
        out = wx.clone()
        out[self.rows] = self.weights.detach()
        return out


def _skip_rows(head: DenHead, data: TaskData, rows: Sequence[int] | None) -> SkipRows | None:
    """A :class:`SkipRows` where ``rows`` are given and the head has a cosine skip term."""
    if rows is None or head.wx.shape[1] == 0 or head.hparams.cosine_scale is None:
        return None
    return SkipRows(head, data, rows)


def train_all(head: DenHead, data: TaskData, gen: torch.Generator) -> PhaseReport:
    """Eq. 1: the first task trains every weight."""
    masks = {n: torch.ones_like(getattr(head, n), dtype=torch.bool) for n in LAYERS}
    masks["w2"] = head.w2_mask.clone()
    return train_masked(head, "initial", data, masks, gen, drift=False)


def train_output_layer(
    head: DenHead,
    data: TaskData,
    gen: torch.Generator,
    skip_rows: Sequence[int] | None = None,
) -> PhaseReport:
    """Eq. 2: all weights into the output layer, hidden layers frozen (features precomputed).

    ``skip_rows``: in cosine mode with ``input_skip``, only these rows of the skip weights
    train (``output_skip_rows='targets'``: the task's categories) and the other rows' cosines
    are computed once for the phase; None trains every row."""
    with torch.no_grad():
        _, h2_tr = hidden(data.x_train, head.w1, head.b1, head.w2, head.b2)
        _, h2_va = hidden(data.x_val, head.w1, head.b1, head.w2, head.b2)
    wo = head.wo.clone().requires_grad_(True)
    bo = head.bo.clone().requires_grad_(True)
    scale = head.hparams.cosine_scale
    skip = head.wx.shape[1] > 0
    partial = _skip_rows(head, data, skip_rows)
    wx = partial.weights if partial is not None else head.wx.clone().requires_grad_(True)

    def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        if val:
            h, x = h2_va, data.x_val
        elif idx is None:
            h, x = h2_tr, data.x_train
        else:
            h, x = h2_tr[idx], data.x_train[idx]
        if partial is not None:
            return outputs(scale, h, wo, bo, x, head.wx, partial.cosines(x, idx, val))
        return outputs(scale, h, wo, bo, x, wx)

    params = [wo, bo, wx] if skip else [wo, bo]
    objective = Objective(params, forward, [(wo, None)])
    rep = fit(head.hparams, "output-layer", data, objective, gen)
    head.wo = zero_small(
        wo.detach(), torch.ones_like(head.wo, dtype=torch.bool), head.hparams.zero_threshold
    )
    head.bo = bo.detach()
    head.wx = partial.written_into(head.wx) if partial is not None else wx.detach()
    return rep


def train_masked(
    head: DenHead,
    name: str,
    data: TaskData,
    masks: Mapping[str, torch.Tensor],
    gen: torch.Generator,
    *,
    drift: bool,
    skip_rows: Sequence[int] | None = None,
) -> PhaseReport:
    """Train the entries of the six tensors where ``masks`` is True; the rest stay bitwise.

    ``drift``: add ``lam * ||W - W_old||^2`` over the trained entries (selective retraining).
    ``skip_rows``: in cosine mode with ``input_skip``, only these rows of the skip weights
    train (the rest stay bitwise); None trains them all."""
    hp = head.hparams
    skip = head.wx.shape[1] > 0
    # Selective retraining in cosine mode trains only the target categories' skip rows: the
    # other rows' cosine terms are fixed, computed once per phase. Training every category's
    # skip row at every step made a task's cost grow with every category (docs/den.md).
    partial = _skip_rows(head, data, skip_rows)
    names = list(LAYERS)
    if skip and partial is None:
        # The skip weights are part of the output layer: trained wherever outputs are.
        names.append("wx")
        masks = {**masks, "wx": torch.ones_like(head.wx, dtype=torch.bool)}
    old = {n: getattr(head, n).clone() for n in names}
    params = {n: old[n].clone().requires_grad_(True) for n in names}
    fmask = {n: masks[n].to(torch.float32) for n in names}
    forward = _masked_forward(head, data, params, partial)

    # A mask that frees every entry (mu = 0 selects every unit, and without expansion W2 has
    # no absent connections) needs no masking: multiplying by 1.0 and keeping every entry are
    # exact, so skipping them leaves the learned bytes as they were (tests/models/den).
    free = {n: FAST_MASKS and bool(masks[n].all()) for n in names}
    # The drift penalty's gradient on the hidden weights, ``2 lam (W - W_old)`` over the
    # trained entries, is added to the data gradient in the hook instead of back-propagated
    # through a loss term: the arithmetic autograd does, without the graph, and the same bytes
    # because a weight used once in the forward pass receives two gradients and a + b = b + a.
    # Not for ``wo`` (a cosine output layer uses it twice, through its norm) nor beside an L1
    # term: three gradients could be summed in another order.
    drift_in_hook = FAST_MASKS and drift and hp.lam > 0 and (hp.mu == 0 or hp.l1_mode == "proximal")
    hooked = _HIDDEN if drift_in_hook else ()

    def drift_penalty() -> torch.Tensor:
        total = torch.zeros(())
        for n in _PENALISED:
            if n in hooked:
                continue
            delta = params[n] - old[n]
            total = total + hp.lam * ((delta if free[n] else delta * fmask[n]) ** 2).sum()
        return total

    def after_step() -> None:
        # Masked gradients keep frozen entries fixed; re-asserting them guards against any
        # optimizer state leaking into them.
        with torch.no_grad():
            for n in names:
                if not free[n]:
                    p = params[n]
                    p.copy_(torch.where(masks[n], p, old[n]))

    def grad_hook() -> None:
        with torch.no_grad():
            for n in hooked:
                g = params[n].grad
                if g is not None:
                    mask = None if free[n] else fmask[n]
                    g.add_(_drift_gradient(params[n], old[n], mask, hp.lam))
            for n in names:
                g = params[n].grad
                if g is not None and not free[n]:
                    g.mul_(fmask[n])

    objective = Objective(
        list(params.values()) + ([partial.weights] if partial is not None else []),
        forward,
        [(params[n], fmask[n]) for n in _PENALISED],
        extra_penalty=drift_penalty if drift and hp.lam > 0 else None,
        grad_hook=grad_hook,
        after_step=after_step,
    )
    rep = fit(hp, name, data, objective, gen)
    for n in names:
        value = params[n].detach()
        if n.startswith("w"):
            value = zero_small(value, masks[n], hp.zero_threshold)
        setattr(head, n, value)
    if partial is not None:
        head.wx = partial.written_into(head.wx)
    return rep


def _drift_gradient(
    p: torch.Tensor, old: torch.Tensor, fmask: torch.Tensor | None, lam: float
) -> torch.Tensor:
    """The gradient of ``lam * sum(((p - old) * fmask) ** 2)`` in the order autograd computes
    it: ``lam * (2 * delta)``, times the mask again on the way back through the product."""
    delta = p - old if fmask is None else (p - old) * fmask
    grad = torch.mul(delta, 2.0).mul_(lam)
    return grad if fmask is None else grad.mul_(fmask)


def _masked_forward(
    head: DenHead,
    data: TaskData,
    params: Mapping[str, torch.Tensor],
    partial: SkipRows | None,
) -> Forward:
    """The forward pass over ``params``; ``partial``: only those skip rows train."""
    scale = head.hparams.cosine_scale
    frozen_wx = head.wx

    def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        x = data.x_val if val else (data.x_train if idx is None else data.x_train[idx])
        _, h2 = hidden(x, params["w1"], params["b1"], params["w2"], params["b2"])
        cos_x = None if partial is None else partial.cosines(x, idx, val)
        wx = params.get("wx", frozen_wx)
        return outputs(scale, h2, params["wo"], params["bo"], x, wx, cos_x)

    return forward
