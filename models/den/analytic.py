"""The head's analytic output term: streaming ridge regression on the backbone features.

Every training row the head is taught adds ``x x^T`` to a Gram matrix and ``x`` to its
category's sum (``x`` unit length); the term scores a row as ``x^T (G + lambda I)^-1 S^T``,
the exact least-squares fit of one-hot targets to every row taught so far, without replay and
without forgetting (RanPAC, McDonnell et al. 2023, on the features themselves; with a large
``lambda`` it tends to a class-mean rule). It costs ``dim x dim`` numbers whatever the number
of categories, and a task's update costs ``n_rows x dim^2``: flat in the categories.

The DEN layers (hidden units, cosine outputs) are learned beside it as before; the served score
adds the two (:meth:`models.den.head.DenHead._forward`). docs/den.md has the measurements.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from models.errors import HeadFormatError

_EPS = 1e-8


class RidgeTerm:
    """Streaming ridge statistics over unit-length feature rows, one sum per category.

    ``gram`` (dim x dim) and ``sums`` (categories x dim) are float32 between tasks (what is
    stored), accumulated in float64 within one :meth:`add`. ``counts`` are rows per category.
    """

    def __init__(self, dim: int, n_categories: int = 0, lam: float = 1.0) -> None:
        self.dim = int(dim)
        self.lam = float(lam)
        self.gram = torch.zeros((dim, dim))
        self.sums = torch.zeros((n_categories, dim))
        self.counts = torch.zeros(n_categories)
        self._solved: tuple[tuple[int, int, float], torch.Tensor] | None = None
        """The factor of :meth:`_factor` and the statistics' state it was computed for."""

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
        cls, dim: int, lam: float, categories: Sequence[str], rows: Mapping[str, np.ndarray]
    ) -> RidgeTerm:
        """Statistics of exactly ``rows`` (category -> feature rows), in ``categories`` order."""
        term = cls(dim, len(categories), lam)
        for i, name in enumerate(categories):
            x = rows.get(name)
            if x is not None and len(x):
                t = torch.as_tensor(np.asarray(x, dtype=np.float32))
                term.add(t, torch.full((len(t),), i, dtype=torch.long))
        return term

    # ------------------------------------------------------------------ scores
    def _factor(self) -> torch.Tensor:
        """The Cholesky factor of ``G + lambda I`` (float64), cached until the statistics
        change: one ``dim^3 / 3`` factorisation per head state, whatever the categories."""
        key = (id(self.gram), self.gram._version, self.lam)
        if self._solved is not None and self._solved[0] == key:
            return self._solved[1]
        a = self.gram.double() + self.lam * torch.eye(self.dim, dtype=torch.float64)
        factor = torch.linalg.cholesky(a)
        self._solved = (key, factor)
        return factor

    def scores(self, x: torch.Tensor) -> torch.Tensor:
        """Ridge scores (n x categories) of feature rows ``x`` (any scale)."""
        z = F.normalize(x.double(), dim=1, eps=_EPS)
        solved = torch.cholesky_solve(z.T, self._factor())  # (G + lambda I)^-1 z^T
        return (solved.T @ self.sums.double().T).float()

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
        cls, tensors: Mapping[str, torch.Tensor], dim: int, n_categories: int, lam: float
    ) -> RidgeTerm:
        """The inverse of :meth:`tensors`; raise HeadFormatError on inconsistent shapes."""
        packed, sums, counts = (tensors[k] for k in ("ridge_gram", "ridge_sums", "ridge_counts"))
        if (
            packed.shape != (dim * (dim + 1) // 2,)
            or sums.shape != (n_categories, dim)
            or counts.shape != (n_categories,)
        ):
            raise HeadFormatError("head ridge statistics have inconsistent shapes")
        term = cls(dim, n_categories, lam)
        iu = torch.triu_indices(dim, dim)
        gram = torch.zeros((dim, dim))
        gram[iu[0], iu[1]] = packed
        gram[iu[1], iu[0]] = packed
        term.gram, term.sums, term.counts = gram, sums.clone(), counts.clone()
        return term
