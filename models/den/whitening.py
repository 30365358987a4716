"""The whitened skip term (``skip_whiten``): the input-skip cosine measured after whitening by
the within-class covariance of every example the head has trained on.

Plain ``input_skip`` scores ``cos(x, v_c)``, a nearest-class-mean rule, and a class mean in
raw coordinates weighs every direction of the backbone's features alike, the directions in
which examples of one category vary most included. Whitening by the shared within-class
covariance (shrunk towards a multiple of the identity) is the class-mean rule of linear
discriminant analysis; as a cosine it keeps the skip term on the cosine head's scale.

State (kept by :class:`~models.den.head.DenHead`, persisted with it):

* ``wx``: each category's *running mean* of the head's (normalised) inputs, no longer
  trained by gradient: a class mean estimated from every training row ever taught.
* ``skip_n``: the rows behind each mean.
* ``skip_cov``: the pooled within-class covariance of those rows (scatter / rows).

Each task folds its new training rows in (Chan's parallel update, exact in any order of
batches); validation rows are never counted. With one row per category the scatter is zero
and the whitener is the identity: the term is then exactly the plain class-mean cosine.
"""

from __future__ import annotations

import torch

from models.den.network import cosines


def fold_in(
    mean: torch.Tensor, n: float, cov: torch.Tensor, total: float, rows: torch.Tensor
) -> tuple[torch.Tensor, float, torch.Tensor, float]:
    """One category's mean and count, and the pooled covariance over ``total`` rows, after
    adding ``rows`` (m x d) of that category: ``(mean, n, cov, total)``, float64."""
    m = float(len(rows))
    if m == 0:
        return mean, n, cov, total
    r = rows.to(torch.float64)
    b = r.mean(0)
    centred = r - b
    scatter = cov.to(torch.float64) * total + centred.T @ centred
    if n > 0:
        delta = (b - mean.to(torch.float64)).unsqueeze(1)
        scatter = scatter + (n * m / (n + m)) * (delta @ delta.T)
        new_mean = (n * mean.to(torch.float64) + m * b) / (n + m)
    else:
        new_mean = b
    new_total = total + m
    return new_mean, n + m, scatter / new_total, new_total


def whitener(cov: torch.Tensor, shrinkage: float) -> torch.Tensor:
    """``W`` (d x d) with ``x @ W`` whitened by ``cov + lambda * I``, ``lambda = shrinkage *
    trace(cov) / d``: the inverse transpose of its Cholesky factor, so ``(x @ W) . (y @ W) =
    x^T (cov + lambda I)^-1 y``. The identity when ``cov`` holds no scatter yet."""
    d = cov.shape[0]
    c = cov.to(torch.float64)
    trace = float(torch.trace(c))
    if not trace > 1e-12 * d:
        return torch.eye(d)
    lam = shrinkage * trace / d
    chol = torch.linalg.cholesky(c + lam * torch.eye(d, dtype=torch.float64))
    inv = torch.linalg.solve_triangular(chol, torch.eye(d, dtype=torch.float64), upper=False)
    # Scale-free: cosines ignore it, and a unit-trace-like scale keeps float32 well-conditioned.
    w = inv.T * (lam**0.5)
    return w.to(torch.float32)


def skip_cosines(x: torch.Tensor, means: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Cosine of every (whitened) row of ``x`` with every (whitened) class mean."""
    return cosines(x @ w, means @ w)
