"""The training phases that update existing weights: the first task's whole network (Eq. 1),
the output layer alone (Eq. 2), and the masked trainer behind both Eq. 1 and selective
retraining (Eq. 3, :mod:`models.den.selection`); and the imprinting of new categories' output
weights in cosine mode before them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from models.den.network import cosines, zero_small
from models.den.params import DenHyperParams
from models.den.reports import PhaseReport
from models.den.tasks import TaskData
from models.den.training import Forward, Objective, fit
from models.den.weights import TRAINED, DenWeights

_PENALISED = ("w1", "w2", "wo")
_HIDDEN = ("w1", "w2")
FAST_MASKS = True
"""Skip the masking a free mask does not need, and add the hidden layers' drift gradient in
the gradient hook (:func:`train_masked`); False runs the plain graph the fast path must match
byte for byte (tests/models/den/test_phases.py)."""


def imprint(weights: DenWeights, data: TaskData, labels: Sequence[int]) -> None:
    """Cosine mode: a new category's weights = mean h2 activation of its training rows (and its
    skip row the mean direction of its inputs); old rows keep their scale."""
    with torch.no_grad():
        _, h2 = weights.hidden(data.x_train)
        h2 = F.normalize(h2, dim=1, eps=1e-8)
        old = [i for i in range(weights.wo.shape[0]) if i not in set(labels)]
        norm = float(weights.wo[old].norm(dim=1).mean()) if old else 1.0
        for label in labels:
            rows = h2[data.y_train == label]
            if len(rows):
                weights.wo[label] = F.normalize(rows.mean(0), dim=0, eps=1e-8) * norm
        if weights.has_skip:
            xn = F.normalize(data.x_train, dim=1, eps=1e-8)
            for label in labels:
                rows = xn[data.y_train == label]
                if len(rows):
                    weights.wx[label] = F.normalize(rows.mean(0), dim=0, eps=1e-8)


class SkipRows:
    """Training only some rows of the skip weights (cosine mode with ``input_skip``): ``rows``
    train as :attr:`weights`, every other row's cosines are fixed for the phase (computed
    once, here), so a phase's cost does not grow with every category the head knows."""

    def __init__(self, net: DenWeights, data: TaskData, rows: Sequence[int]) -> None:
        self.rows = torch.as_tensor(list(rows), dtype=torch.long)
        self.weights = net.wx[self.rows].clone().requires_grad_(True)
        with torch.no_grad():
            self._train = cosines(data.x_train, net.wx)
            self._val = cosines(data.x_val, net.wx)

    def cosines(self, x: torch.Tensor, idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        """The skip term's cosines of the rows ``x`` (validation, all training or ``idx``)."""
        fixed = self._val if val else (self._train if idx is None else self._train[idx])
        return fixed.index_copy(1, self.rows, cosines(x, self.weights))

    def written_into(self, wx: torch.Tensor) -> torch.Tensor:
        """A copy of ``wx`` with the trained rows in place."""
        out = wx.clone()
        out[self.rows] = self.weights.detach()
        return out


def _skip_rows(
    weights: DenWeights, data: TaskData, hp: DenHyperParams, rows: Sequence[int] | None
) -> SkipRows | None:
    """A :class:`SkipRows` where ``rows`` are given and the network has a cosine skip term."""
    if rows is None or not weights.has_skip or hp.cosine_scale is None:
        return None
    return SkipRows(weights, data, rows)


def train_all(
    weights: DenWeights, data: TaskData, hp: DenHyperParams, gen: torch.Generator
) -> PhaseReport:
    """Eq. 1: the first task trains every weight."""
    masks = {n: torch.ones_like(getattr(weights, n), dtype=torch.bool) for n in TRAINED}
    masks["w2"] = weights.w2_mask.clone()
    return train_masked(weights, data, hp, gen, name="initial", masks=masks, drift=False)


def train_output_layer(
    weights: DenWeights,
    data: TaskData,
    hp: DenHyperParams,
    gen: torch.Generator,
    skip_rows: Sequence[int] | None = None,
) -> PhaseReport:
    """Eq. 2: all weights into the output layer, hidden layers frozen (features precomputed).

    ``skip_rows``: in cosine mode with ``input_skip``, only these rows of the skip weights
    train (``output_skip_rows='targets'``: the task's categories) and the other rows' cosines
    are computed once for the phase; None trains every row."""
    with torch.no_grad():
        _, h2_tr = weights.hidden(data.x_train)
        _, h2_va = weights.hidden(data.x_val)
    wo = weights.wo.clone().requires_grad_(True)
    bo = weights.bo.clone().requires_grad_(True)
    scale = hp.cosine_scale
    partial = _skip_rows(weights, data, hp, skip_rows)
    wx = partial.weights if partial is not None else weights.wx.clone().requires_grad_(True)
    net = replace(weights, wo=wo, bo=bo, wx=weights.wx if partial is not None else wx)

    def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        if val:
            h, x = h2_va, data.x_val
        elif idx is None:
            h, x = h2_tr, data.x_train
        else:
            h, x = h2_tr[idx], data.x_train[idx]
        cos_x = partial.cosines(x, idx, val) if partial is not None else None
        return net.outputs(scale, h, x, cos_x)

    params = [wo, bo, wx] if weights.has_skip else [wo, bo]
    rep = fit(hp, "output-layer", data, Objective(params, forward, [(wo, None)]), gen)
    everywhere = torch.ones_like(weights.wo, dtype=torch.bool)
    weights.update(
        wo=zero_small(wo.detach(), everywhere, hp.zero_threshold),
        bo=bo.detach(),
        wx=partial.written_into(weights.wx) if partial is not None else wx.detach(),
    )
    return rep


def train_masked(
    weights: DenWeights,
    data: TaskData,
    hp: DenHyperParams,
    gen: torch.Generator,
    *,
    name: str,
    masks: Mapping[str, torch.Tensor],
    drift: bool,
    skip_rows: Sequence[int] | None = None,
) -> PhaseReport:
    """Train the entries of the six tensors where ``masks`` is True; the rest stay bitwise.

    ``name``: the phase's name in its report. ``drift``: add ``lam * ||W - W_old||^2`` over
    the trained entries (selective retraining). ``skip_rows``: in cosine mode with
    ``input_skip``, only these rows of the skip weights train (the rest stay bitwise); None
    trains them all."""
    # Selective retraining in cosine mode trains only the target categories' skip rows: the
    # other rows' cosine terms are fixed, computed once per phase. Training every category's
    # skip row at every step made a task's cost grow with every category (docs/den.md).
    partial = _skip_rows(weights, data, hp, skip_rows)
    names = list(TRAINED)
    if weights.has_skip and partial is None:
        # The skip weights are part of the output layer: trained wherever outputs are.
        names.append("wx")
        masks = {**masks, "wx": torch.ones_like(weights.wx, dtype=torch.bool)}
    run = _MaskedRun.start(weights, masks, names, hp, drift)
    objective = Objective(
        list(run.params.values()) + ([partial.weights] if partial is not None else []),
        _masked_forward(weights, data, hp.cosine_scale, run.params, partial),
        [(run.params[n], run.fmask[n]) for n in _PENALISED],
        extra_penalty=run.drift_penalty if drift and hp.lam > 0 else None,
        grad_hook=run.grad_hook,
        after_step=run.after_step,
    )
    rep = fit(hp, name, data, objective, gen)
    weights.update(**run.trained(hp.zero_threshold))
    if partial is not None:
        weights.update(wx=partial.written_into(weights.wx))
    return rep


@dataclass
class _MaskedRun:
    """One masked phase's trainable copies (``params``) of the tensors it trains, the values
    they started from (``old``), their masks, and the hooks that keep frozen entries fixed and
    add the drift penalty."""

    masks: Mapping[str, torch.Tensor]
    old: dict[str, torch.Tensor]
    params: dict[str, torch.Tensor]
    fmask: dict[str, torch.Tensor]
    free: dict[str, bool]
    hooked: tuple[str, ...]
    lam: float

    @classmethod
    def start(
        cls,
        weights: DenWeights,
        masks: Mapping[str, torch.Tensor],
        names: Sequence[str],
        hp: DenHyperParams,
        drift: bool,
    ) -> _MaskedRun:
        old = {n: getattr(weights, n).clone() for n in names}
        params = {n: old[n].clone().requires_grad_(True) for n in names}
        fmask = {n: masks[n].to(torch.float32) for n in names}
        # A mask that frees every entry (mu = 0 selects every unit, and without expansion W2
        # has no absent connections) needs no masking: multiplying by 1.0 and keeping every
        # entry are exact, so skipping them leaves the learned bytes as they were
        # (tests/models/den).
        free = {n: FAST_MASKS and bool(masks[n].all()) for n in names}
        # The drift penalty's gradient on the hidden weights, ``2 lam (W - W_old)`` over the
        # trained entries, is added to the data gradient in the hook instead of
        # back-propagated through a loss term: the arithmetic autograd does, without the
        # graph, and the same bytes because a weight used once in the forward pass receives
        # two gradients and a + b = b + a. Not for ``wo`` (a cosine output layer uses it
        # twice, through its norm) nor beside an L1 term: three gradients could be summed in
        # another order.
        in_hook = FAST_MASKS and drift and hp.lam > 0 and (hp.mu == 0 or hp.l1_mode == "proximal")
        return cls(masks, old, params, fmask, free, _HIDDEN if in_hook else (), hp.lam)

    def drift_penalty(self) -> torch.Tensor:
        total = torch.zeros(())
        for n in _PENALISED:
            if n in self.hooked:
                continue
            delta = self.params[n] - self.old[n]
            total = (
                total + self.lam * ((delta if self.free[n] else delta * self.fmask[n]) ** 2).sum()
            )
        return total

    def after_step(self) -> None:
        # Masked gradients keep frozen entries fixed; re-asserting them guards against any
        # optimizer state leaking into them.
        with torch.no_grad():
            for n, p in self.params.items():
                if not self.free[n]:
                    p.copy_(torch.where(self.masks[n], p, self.old[n]))

    def grad_hook(self) -> None:
        with torch.no_grad():
            for n in self.hooked:
                g = self.params[n].grad
                if g is not None:
                    mask = None if self.free[n] else self.fmask[n]
                    g.add_(_drift_gradient(self.params[n], self.old[n], mask, self.lam))
            for n, p in self.params.items():
                g = p.grad
                if g is not None and not self.free[n]:
                    g.mul_(self.fmask[n])

    def trained(self, zero_threshold: float) -> dict[str, torch.Tensor]:
        """The trained values, weights below ``zero_threshold`` where trained set to 0."""
        out = {}
        for n, p in self.params.items():
            value = p.detach()
            if n.startswith("w"):
                value = zero_small(value, self.masks[n], zero_threshold)
            out[n] = value
        return out


def _drift_gradient(
    p: torch.Tensor, old: torch.Tensor, fmask: torch.Tensor | None, lam: float
) -> torch.Tensor:
    """The gradient of ``lam * sum(((p - old) * fmask) ** 2)`` in the order autograd computes
    it: ``lam * (2 * delta)``, times the mask again on the way back through the product."""
    delta = p - old if fmask is None else (p - old) * fmask
    grad = torch.mul(delta, 2.0).mul_(lam)
    return grad if fmask is None else grad.mul_(fmask)


def _masked_forward(
    weights: DenWeights,
    data: TaskData,
    scale: float | None,
    params: Mapping[str, torch.Tensor],
    partial: SkipRows | None,
) -> Forward:
    """The forward pass over ``params`` (the skip weights frozen where ``params`` has none);
    ``partial``: only those skip rows train."""
    net = DenWeights(**{**weights.tensors(), **params}, w2_mask=weights.w2_mask)

    def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        x = data.x_val if val else (data.x_train if idx is None else data.x_train[idx])
        _, h2 = net.hidden(x)
        cos_x = None if partial is None else partial.cosines(x, idx, val)
        return net.outputs(scale, h2, x, cos_x)

    return forward
