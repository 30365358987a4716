"""The head's network as one object: :class:`DenWeights` holds its tensors and the operations
on them (the hidden layers, the output layer, adding and dropping output units, adding and
pruning hidden units, parameter counts).

Architecture: ``features -> h1 -> h2 -> one output unit per category`` (ReLU hidden layers);
the output layer is linear or scaled cosines, plus the optional skip term output <- input.
The training phases (:mod:`models.den.phases`, :mod:`models.den.selection`,
:mod:`models.den.expansion`) act on a :class:`DenWeights` through these methods.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import torch
import torch.nn.functional as F

from models.den.network import cosines, hidden, init_weights

TRAINED = ("w1", "b1", "w2", "b2", "wo", "bo")
"""The six tensors every phase may train (``wx``, the skip weights, comes with the outputs)."""


@dataclass
class DenWeights:
    """The tensors of a head's network.

    ``wx`` (outputs x features) has zero columns without ``input_skip``. ``w2_mask`` is True
    where a W2 connection exists and False for the new-h1 -> old-h2 pairs an expansion leaves
    absent (Algorithm 3), for the life of the head.
    """

    w1: torch.Tensor
    b1: torch.Tensor
    w2: torch.Tensor
    b2: torch.Tensor
    wo: torch.Tensor
    bo: torch.Tensor
    wx: torch.Tensor
    w2_mask: torch.Tensor
    _normalised: Any = field(default=None, init=False, repr=False, compare=False)
    """Inference's unit-row ``wo`` and ``wx``, with what they were computed from."""

    @classmethod
    def initial(
        cls,
        feature_dim: int,
        sizes: tuple[int, int],
        input_skip: bool,
        gen: torch.Generator,
        std: float | None,
    ) -> DenWeights:
        """Random hidden layers of ``sizes`` (:func:`~models.den.network.init_weights`), zero
        biases, and no output units yet."""
        h1, h2 = sizes
        w1 = init_weights((h1, feature_dim), gen, std)
        w2 = init_weights((h2, h1), gen, std)
        return cls(
            w1=w1,
            b1=torch.zeros(h1),
            w2=w2,
            b2=torch.zeros(h2),
            wo=torch.zeros((0, h2)),
            bo=torch.zeros(0),
            wx=torch.zeros((0, feature_dim if input_skip else 0)),
            w2_mask=torch.ones((h2, h1), dtype=torch.bool),
        )

    # ------------------------------------------------------------------ shape and size
    @property
    def hidden_sizes(self) -> list[int]:
        return [int(self.w1.shape[0]), int(self.w2.shape[0])]

    @property
    def has_skip(self) -> bool:
        """Whether the skip term output <- input has weights (``input_skip``)."""
        return self.wx.shape[1] > 0

    def tensors(self) -> dict[str, torch.Tensor]:
        """The seven weight tensors by name (the W2 mask not among them)."""
        return {n: getattr(self, n) for n in (*TRAINED, "wx")}

    def param_count(self) -> int:
        """Parameters that exist (masked-out W2 connections do not)."""
        return int(
            self.w1.numel()
            + self.b1.numel()
            + int(self.w2_mask.sum())
            + self.b2.numel()
            + self.wo.numel()
            + self.bo.numel()
            + self.wx.numel()
        )

    def nonzero_param_count(self) -> int:
        return sum(int((t != 0).sum()) for t in self.tensors().values())

    def update(self, **tensors: torch.Tensor) -> None:
        """Replace some of the tensors (a phase's trained values)."""
        for name, tensor in tensors.items():
            if name not in (*TRAINED, "wx", "w2_mask"):
                raise AttributeError(f"DenWeights has no tensor {name!r}")
            setattr(self, name, tensor)

    # ------------------------------------------------------------------ arithmetic
    def hidden(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two ReLU hidden layers: ``(h1, h2)``."""
        return hidden(x, self.w1, self.b1, self.w2, self.b2)

    def outputs(
        self,
        scale: float | None,
        h2: torch.Tensor,
        x: torch.Tensor,
        cos_x: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The output layer over ``h2``: linear (``scale`` None, paper) or ``scale`` times
        cosines, plus the input skip term when ``wx`` has columns (``input_skip``). ``cos_x``:
        the skip term's cosines, when the caller has them (selective retraining)."""
        skip = self.has_skip
        if scale is None:
            out = h2 @ self.wo.T + self.bo
            return out + x @ self.wx.T if skip else out
        cos = cosines(h2, self.wo)
        if not skip:
            return scale * cos
        if cos_x is None:
            cos_x = cosines(x, self.wx)
        return (scale / 2) * (cos + cos_x)

    def logits(self, x: torch.Tensor, scale: float | None) -> torch.Tensor:
        """The network's scores of the rows ``x``."""
        _, h2 = self.hidden(x)
        if scale is None or torch.is_grad_enabled():
            return self.outputs(scale, h2, x)
        # Inference in cosine mode: the output and skip rows normalised once per weight
        # state, not on every call (at 1,000 categories that was most of a prediction).
        wo_n, wx_n = self.normalised_outputs()
        cos = F.normalize(h2, dim=1, eps=1e-8) @ wo_n.T
        if wx_n.shape[1] == 0:
            return scale * cos
        return (scale / 2) * (cos + F.normalize(x, dim=1, eps=1e-8) @ wx_n.T)

    def normalised_outputs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``wo`` and ``wx`` with unit rows, cached until either tensor is replaced or changed
        in place (the cache holds the tensors themselves, compared by identity, and PyTorch's
        version counters)."""
        wo, wx = self.wo, self.wx
        cached = self._normalised
        if (
            cached is not None
            and cached[0] is wo
            and cached[1] is wx
            and cached[2] == (wo._version, wx._version)
        ):
            return cached[3]
        pair = (F.normalize(wo, dim=1, eps=1e-8), F.normalize(wx, dim=1, eps=1e-8))
        self._normalised = (wo, wx, (wo._version, wx._version), pair)
        return pair

    # ------------------------------------------------------------------ output units
    def add_outputs(self, n: int, gen: torch.Generator, std: float | None) -> None:
        """Append ``n`` output units: random weights from h2, zero bias and skip rows."""
        if n == 0:
            return
        self.wo = torch.cat([self.wo, init_weights((n, self.wo.shape[1]), gen, std)], dim=0)
        self.bo = torch.cat([self.bo, torch.zeros(n)])
        self.wx = torch.cat([self.wx, torch.zeros((n, self.wx.shape[1]))], dim=0)

    def keep_outputs(self, rows: torch.Tensor) -> None:
        """Keep only the output units ``rows`` (indices, in that order)."""
        self.wo = self.wo.index_select(0, rows).clone()
        self.bo = self.bo.index_select(0, rows).clone()
        self.wx = self.wx.index_select(0, rows).clone()

    def with_outputs(self, rows: torch.Tensor) -> DenWeights:
        """A network sharing these hidden layers with copies of the output units ``rows``."""
        sub = replace(self)
        sub.keep_outputs(rows)
        return sub

    def write_back(self, sub: DenWeights, rows: torch.Tensor) -> None:
        """Take the hidden layers of ``sub`` (made by :meth:`with_outputs` of ``rows``) and its
        first ``len(rows)`` output units into ``rows``; append its other output units. The
        other units read the hidden units ``sub`` added with zero weights."""
        n = len(rows)
        h2_old, h2_new = self.wo.shape[1], sub.wo.shape[1]
        wo = torch.cat([self.wo, torch.zeros((self.wo.shape[0], h2_new - h2_old))], dim=1)
        wo[rows] = sub.wo[:n]
        bo, wx = self.bo.clone(), self.wx.clone()
        bo[rows] = sub.bo[:n]
        wx[rows] = sub.wx[:n]
        self.wo = torch.cat([wo, sub.wo[n:]], dim=0)
        self.bo = torch.cat([bo, sub.bo[n:]])
        self.wx = torch.cat([wx, sub.wx[n:]], dim=0)
        self.update(w1=sub.w1, b1=sub.b1, w2=sub.w2, b2=sub.b2, w2_mask=sub.w2_mask)

    # ------------------------------------------------------------------ hidden units
    def expand(self, k: int, gen: torch.Generator, std: float | None) -> tuple[int, int]:
        """Add ``k`` units to each hidden layer (Algorithm 3). Old weights are untouched; new
        h1 units read every input, new h2 units every h1 unit, old h2 units no new h1 unit,
        and new h2 units feed every output."""
        h1, h2 = self.hidden_sizes
        self.w1 = torch.cat([self.w1, init_weights((k, self.w1.shape[1]), gen, std)])
        self.b1 = torch.cat([self.b1, torch.zeros(k)])
        w2 = torch.zeros((h2 + k, h1 + k))
        w2[:h2, :h1] = self.w2
        w2[h2:, :] = init_weights((k, h1 + k), gen, std)
        self.w2 = w2
        self.b2 = torch.cat([self.b2, torch.zeros(k)])
        mask = torch.zeros((h2 + k, h1 + k), dtype=torch.bool)
        mask[:h2, :h1] = self.w2_mask
        mask[h2:, :] = True
        self.w2_mask = mask
        self.wo = torch.cat([self.wo, init_weights((self.wo.shape[0], k), gen, std)], dim=1)
        return k, k

    def prune_new_units(self, added: tuple[int, int], eps: float) -> tuple[int, int]:
        """Remove the last ``added`` units whose outgoing weights are all below ``eps`` (top
        layer first); how many went from each layer."""
        k1, k2 = added
        h1, h2 = self.hidden_sizes
        o1, o2 = h1 - k1, h2 - k2
        useless2 = (self.wo[:, o2:].abs() < eps).all(dim=0)
        keep2 = torch.cat([torch.ones(o2, dtype=torch.bool), ~useless2])
        self.w2 = self.w2[keep2]
        self.w2_mask = self.w2_mask[keep2]
        self.b2 = self.b2[keep2]
        self.wo = self.wo[:, keep2]
        # Outgoing weights of a new h1 unit go only to (surviving) new h2 units.
        useless1 = (self.w2[o2:, o1:].abs() < eps).all(dim=0)
        keep1 = torch.cat([torch.ones(o1, dtype=torch.bool), ~useless1])
        self.w1 = self.w1[keep1]
        self.b1 = self.b1[keep1]
        self.w2 = self.w2[:, keep1]
        self.w2_mask = self.w2_mask[:, keep1]
        return int(useless1.sum()), int(useless2.sum())
