"""The arithmetic under the head's network: initial weights, the two hidden layers, cosines,
accuracy, and the exact zeros after a phase. No state: :class:`~models.den.weights.DenWeights`
holds the tensors."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

_EPS = 1e-8


def init_weights(shape: tuple[int, int], gen: torch.Generator, std: float | None) -> torch.Tensor:
    """2-sigma truncated normal; ``std`` None: He, ``sqrt(2 / fan_in)``."""
    std = std or math.sqrt(2.0 / shape[1])
    t = torch.empty(shape)
    # Truncated normal like the TF reference; generator-driven for determinism.
    t.normal_(0.0, std, generator=gen)
    return t.clamp_(-2 * std, 2 * std)


def hidden(
    x: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The two ReLU hidden layers: ``(h1, h2)``."""
    h1 = torch.relu(x @ w1.T + b1)
    return h1, torch.relu(h1 @ w2.T + b2)


def cosines(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of every row of ``a`` with every row of ``b``."""
    return F.normalize(a, dim=1, eps=_EPS) @ F.normalize(b, dim=1, eps=_EPS).T


def accuracy(logits: torch.Tensor, labels: torch.Tensor) -> float:
    """Share of rows whose arg-max is their label."""
    return float((logits.argmax(dim=1) == labels).float().mean())


def zero_small(w: torch.Tensor, trained: torch.Tensor, threshold: float) -> torch.Tensor:
    """Set the trained entries (``trained`` True) below ``threshold`` in magnitude exactly to 0."""
    small = (w.abs() < threshold) & trained
    return torch.where(small, torch.zeros_like(w), w)
