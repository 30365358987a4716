"""The head's analytic output term: a closed-form streaming classifier on the backbone features.

Every training row the head is taught adds ``x x^T`` to a Gram matrix ``G`` and ``x`` to its
category's sum ``S_c`` (``x`` unit length, ``n_c`` rows). The statistics are exact over every
row taught so far, without replay and without forgetting, cost ``dim x dim`` numbers whatever
the number of categories, and a task's update costs ``n_rows x dim^2``. Two rules read them:

* ``ridge``: ``x^T (G + lambda I)^-1 S^T``, the least-squares fit of one-hot targets (RanPAC,
  McDonnell et al. 2023, on the features themselves; a large ``lambda`` tends to class means).
* ``lda``: linear discriminant analysis with one shared covariance, the within-class scatter
  ``W = G - sum_c S_c S_c^T / n_c`` over the rows, shrunk towards its mean variance:
  ``Sigma = W / n + a * tr(W / n) / dim * I``; a category scores
  ``x^T Sigma^-1 m_c - m_c^T Sigma^-1 m_c / 2`` (``m_c = S_c / n_c``), multiplied by the mean
  variance ``tr(Sigma) / dim`` so that the scores are in the units of a cosine whatever the
  spread of the features (a Euclidean class-mean rule when every variance is equal). With one
  row per category there is no scatter yet and it is that class-mean rule.

The DEN layers (hidden units, cosine outputs) are learned beside it as before; the served score
adds the two (:meth:`models.den.head.DenHead._forward`). docs/den.md has the measurements.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from models.errors import HeadFormatError

_EPS = 1e-8


AnalyticRule = Literal["ridge", "lda"]

_FLOOR = 1e-3
"""The least ridge added to the LDA covariance, relative to the rows' mean square per feature
(``tr(G) / (n dim)``, ``1 / dim`` for unit rows): far below any real within-class variance, far
above the float32 rounding of a scatter that is zero (one row per category)."""


class AnalyticTerm:
    """Streaming statistics over unit-length feature rows, one sum per category, and the
    ``rule`` that scores with them (``lam``: the ridge coefficient, or LDA's shrinkage ``a``).

    ``gram`` (dim x dim) and ``sums`` (categories x dim) are float32 between tasks (what is
    stored), accumulated in float64 within one :meth:`add`. ``counts`` are rows per category.
    """

    def __init__(
        self, dim: int, n_categories: int = 0, lam: float = 1.0, rule: AnalyticRule = "ridge"
    ) -> None:
        self.dim = int(dim)
        self.lam = float(lam)
        self.rule: AnalyticRule = rule
        self.gram = torch.zeros((dim, dim))
        self.sums = torch.zeros((n_categories, dim))
        self.counts = torch.zeros(n_categories)
        self._solved: tuple[tuple[object, ...], tuple[torch.Tensor, torch.Tensor]] | None = None
        """What :meth:`_weights` computed, and the statistics' state it was computed for."""

    @property
    def num_categories(self) -> int:
        return int(self.sums.shape[0])

    @property
    def rows(self) -> int:
        """Training rows the statistics hold."""
        return int(self.counts.sum())

    def param_count(self) -> int:
        """Numbers stored: the Gram matrix's upper triangle, the sums and the counts."""
        return self.dim * (self.dim + 1) // 2 + int(self.sums.numel()) + self.num_categories

    # ------------------------------------------------------------------ updates
    def add_categories(self, n: int) -> None:
        """Append ``n`` categories with no rows yet."""
        if n > 0:
            self.sums = torch.cat([self.sums, torch.zeros((n, self.dim))])
            self.counts = torch.cat([self.counts, torch.zeros(n)])
            self._solved = None

    def add(self, x: torch.Tensor, labels: torch.Tensor) -> None:
        """Add feature rows ``x`` (n x dim, any scale) of categories ``labels`` (indices)."""
        if len(x) == 0:
            return
        z = F.normalize(x.double(), dim=1, eps=_EPS)
        gram = self.gram.double() + z.T @ z
        # Exactly symmetric, so the stored upper triangle gives back the same matrix.
        self.gram = ((gram + gram.T) / 2).float()
        sums = self.sums.double()
        sums.index_add_(0, labels.long(), z)
        self.sums = sums.float()
        self.counts = self.counts.index_add(
            0, labels.long(), torch.ones(len(labels), dtype=self.counts.dtype)
        )
        self._solved = None

    def remove_categories(self, keep: Sequence[int]) -> None:
        """Keep only these categories' sums (their rows stay in the Gram matrix until the
        statistics are rebuilt from the rows that remain: :meth:`rebuilt`)."""
        index = torch.as_tensor(list(keep), dtype=torch.long)
        self.sums = self.sums.index_select(0, index).clone()
        self.counts = self.counts.index_select(0, index).clone()
        self._solved = None

    @classmethod
    def rebuilt(
        cls,
        dim: int,
        lam: float,
        categories: Sequence[str],
        rows: Mapping[str, np.ndarray],
        rule: AnalyticRule = "ridge",
    ) -> AnalyticTerm:
        """Statistics of exactly ``rows`` (category -> feature rows), in ``categories`` order."""
        term = cls(dim, len(categories), lam, rule)
        for i, name in enumerate(categories):
            x = rows.get(name)
            if x is not None and len(x):
                t = torch.as_tensor(np.asarray(x, dtype=np.float32))
                term.add(t, torch.full((len(t),), i, dtype=torch.long))
        return term

    # ------------------------------------------------------------------ scores
    def _weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(A, b)`` (float64) with scores ``z A + b``, cached until the statistics or the
        rule change: one ``dim^3 / 3`` factorisation per head state, whatever the categories."""
        key = (
            id(self.gram),
            self.gram._version,
            id(self.sums),
            self.sums._version,
            self.lam,
            self.rule,
        )
        if self._solved is not None and self._solved[0] == key:
            return self._solved[1]
        gram, sums = self.gram.double(), self.sums.double()
        eye = torch.eye(self.dim, dtype=torch.float64)
        if self.rule == "ridge":
            factor = torch.linalg.cholesky(gram + self.lam * eye)
            weights = (
                torch.cholesky_solve(sums.T, factor),
                torch.zeros(len(sums), dtype=torch.float64),
            )
        else:
            weights = self._lda(gram, sums, eye)
        self._solved = (key, weights)
        return weights

    def _lda(
        self, gram: torch.Tensor, sums: torch.Tensor, eye: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        counts = self.counts.double()
        seen = counts > 0
        inverse = torch.where(seen, 1.0 / counts.clamp(min=1.0), torch.zeros_like(counts))
        means = sums * inverse[:, None]
        scatter = gram - sums.T @ means  # within-class: G - sum_c S_c S_c^T / n_c
        n = max(float(counts.sum()), 1.0)
        cov = (scatter + scatter.T) / (2 * n)
        variance = float(torch.trace(cov)) / self.dim
        ridge = max(self.lam * variance, _FLOOR * float(torch.trace(gram)) / (n * self.dim), 1e-12)
        factor = torch.linalg.cholesky(cov + ridge * eye)
        solved = torch.cholesky_solve(means.T, factor)  # Sigma^-1 m_c, one column per category
        scale = variance + ridge  # tr(Sigma) / dim
        bias = -0.5 * (solved * means.T).sum(0)
        return solved * scale, torch.where(seen, bias * scale, torch.zeros_like(bias))

    def scores(self, x: torch.Tensor) -> torch.Tensor:
        """Scores (n x categories) of feature rows ``x`` (any scale) under the term's rule."""
        z = F.normalize(x.double(), dim=1, eps=_EPS)
        weights, bias = self._weights()
        return (z @ weights + bias).float()

    # ------------------------------------------------------------------ bytes
    def tensors(self) -> dict[str, torch.Tensor]:
        """What :mod:`models.den.serialization` stores: the Gram matrix's upper triangle."""
        iu = torch.triu_indices(self.dim, self.dim)
        return {
            "ridge_gram": self.gram[iu[0], iu[1]].contiguous(),
            "ridge_sums": self.sums.contiguous(),
            "ridge_counts": self.counts.contiguous(),
        }

    @classmethod
    def from_tensors(
        cls,
        tensors: Mapping[str, torch.Tensor],
        dim: int,
        n_categories: int,
        lam: float,
        rule: AnalyticRule = "ridge",
    ) -> AnalyticTerm:
        """The inverse of :meth:`tensors`; raise HeadFormatError on inconsistent shapes."""
        packed, sums, counts = (tensors[k] for k in ("ridge_gram", "ridge_sums", "ridge_counts"))
        if (
            packed.shape != (dim * (dim + 1) // 2,)
            or sums.shape != (n_categories, dim)
            or counts.shape != (n_categories,)
        ):
            raise HeadFormatError("head analytic statistics have inconsistent shapes")
        term = cls(dim, n_categories, lam, rule)
        iu = torch.triu_indices(dim, dim)
        gram = torch.zeros((dim, dim))
        gram[iu[0], iu[1]] = packed
        gram[iu[1], iu[0]] = packed
        term.gram, term.sums, term.counts = gram, sums.clone(), counts.clone()
        return term
