"""The learners compared, all behind one small interface and all on the same features.

A :class:`ContinualMethod` is taught one task at a time (``learn``: category -> training rows,
and nothing else) and asked to predict test rows. Each method keeps whatever memory it is
entitled to itself (the rehearsal store of the replay methods, the class statistics of NCM and
SLDA, the instances of the nearest-neighbour methods); the protocol never hands it test data
to learn from.

* ``den``: :class:`models.den.DenHead` with :meth:`DenHyperParams.fast` (ours, as served);
* ``den-no-skip``: ``den`` without the input skip term (the DEN hidden layers alone), so the
  table shows what the skip's cosine class-mean term carries;
* ``den-no-expansion``: ``den`` that never expands (``tau=0``), the ablation of Algorithm 3;
* ``den-no-selection``: ``den`` whose selective retraining trains every hidden unit
  (``selective=False``), the ablation of Algorithm 2;
* ``den-no-hidden``: ``den``'s analytic term alone (its streaming closed-form scores), so the table
  shows what the DEN network adds to it;
* ``den-no-analytic``: ``den`` without the analytic term (the network with its skip term);
* ``den-fixed``: ``den`` at its final size from the start that never expands (``tau=0``);
* ``den-paper``: :class:`DenHead` with the reference hyper-parameters (batch 5, 50 epochs);
* ``replay-mlp``: the same rehearsal quota, a fixed-size MLP trained whole, no DEN mechanics;
* ``finetune``: that MLP on the new data only (the lower bound);
* ``joint``: offline, a fresh MLP trained on all training data seen so far, for a fixed number
  of epochs with weight decay (not yet tuned: see :data:`JOINT_CONFIG`);
* ``joint-lr``: offline multinomial logistic regression on all training data seen so far
  (L-BFGS to convergence, weight decay chosen on validation runs): the bound quoted;
* ``ncm``: nearest class mean (cosine); ``slda``: streaming LDA (Hayes & Kanan 2020);
  ``lda-shrunk``: the same statistics with a shrinkage tuned on validation rows;
* ``ranpac``: a random ReLU projection of the features, streaming Gram matrix and ridge
  regression (McDonnell et al., NeurIPS 2023);
* ``knn``: 1-nearest neighbour (cosine) over every stored training triplet;
* ``orthographicnet``: the same instance-based 1-NN on OrthographicNet's own input (Kasaei
  2019): per-view grey features max-pooled (``per-view-max``), whatever the run's fusion.

Every other method runs on the run's features (its view fusion), so rows compare learners, not
inputs; :func:`feature_kind_of` says which features a method reads.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from models.den import DenHead, DenHyperParams
from models.den.analytic import AnalyticTerm
from models.den.head import ScorePart
from models.evaluation.features import FeatureKind
from models.rehearsal import InMemoryRehearsal, rehearsal_quota

METHODS = (
    "den",
    "den-no-skip",
    "den-no-expansion",
    "den-no-selection",
    "den-no-hidden",
    "den-no-analytic",
    "den-paper",
    "replay-mlp",
    "finetune",
    "joint",
    "joint-lr",
    "ncm",
    "slda",
    "lda-shrunk",
    "ranpac",
    "knn",
    "orthographicnet",
)


@dataclass
class TaskInfo:
    """What a method reports about one task (beyond time, which the protocol measures)."""

    expanded: bool | None = None
    units_added: list[int] | None = None
    units_pruned: list[int] | None = None
    val_accuracy: float | None = None
    selected_units: list[int] | None = None
    """Hidden units per layer Algorithm 2 selected for retraining (None: no selection)."""
    extra: dict[str, Any] = field(default_factory=dict)


class ContinualMethod(Protocol):
    name: str
    feature_kind: FeatureKind

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        """Learn one task from training rows only (category -> rows)."""
        ...

    def predict(self, x: np.ndarray) -> list[str]:
        """A category name per row."""
        ...

    def hidden_units(self) -> list[int] | None:
        """Sizes of the hidden layers now, or None for methods without any."""
        ...

    def param_count(self) -> int:
        """Numbers the method stores to predict (weights, class statistics or instances)."""
        ...


def _l2(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return (x / np.maximum(n, 1e-12)).astype(np.float32)


# ----------------------------------------------------------------------------- DEN
class DenMethod:
    """A :class:`DenHead` plus the in-memory rehearsal store the service would keep."""

    feature_kind: FeatureKind = "stacked"

    def __init__(
        self, name: str, feature_dim: int, hparams: DenHyperParams, part: ScorePart = "served"
    ) -> None:
        self.name = name
        self.head = DenHead(feature_dim, hparams)
        self.store = InMemoryRehearsal()
        self.part: ScorePart = part

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        rep = self.head.learn(dict(new), self.store if self.head.is_trained else None)
        for cat, rows in new.items():
            self.store.add(cat, rows)
        return TaskInfo(
            expanded=rep.expanded,
            units_added=list(rep.units_added),
            units_pruned=list(rep.units_pruned),
            val_accuracy=rep.val_accuracy,
            selected_units=list(rep.selected_units) or None,
            extra={"phases": rep.phase_names, "epochs": [p.epochs for p in rep.phases]},
        )

    def predict(self, x: np.ndarray) -> list[str]:
        return [self.head.categories[i] for i in self.logits(x).argmax(1)]

    def logits(self, x: np.ndarray) -> np.ndarray:
        """The head's raw scores, the served ones unless ``part`` says (the open-set probe's
        msp / energy)."""
        return self.head.logits(x, self.part)

    def hidden_units(self) -> list[int] | None:
        return self.head.hidden_sizes

    def param_count(self) -> int:
        """The head's numbers and every row of its rehearsal store (what it keeps to learn)."""
        rows = sum(self.store.counts().values())
        return self.head.param_count() + rows * self.head.feature_dim


class AnalyticMethod:
    """``den-no-hidden``: ``den``'s analytic term alone. The term's statistics do not depend on
    the network (it learns beside them, :mod:`models.den.analytic`), so they are kept here
    without learning one: the same scores as ``DenHead.logits(x, "analytic")`` of ``den``."""

    feature_kind: FeatureKind = "stacked"

    def __init__(self, name: str, feature_dim: int, hparams: DenHyperParams) -> None:
        self.name = name
        self.analytic_term = AnalyticTerm(
            feature_dim, 0, hparams.analytic_lambda, hparams.analytic_rule
        )
        self.categories: list[str] = []

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        fresh = sorted(c for c in new if c not in self.categories)
        self.analytic_term.add_categories(len(fresh))
        self.categories += fresh
        for c in sorted(new):
            x = torch.as_tensor(np.asarray(new[c], np.float32))
            self.analytic_term.add(
                x, torch.full((len(x),), self.categories.index(c), dtype=torch.long)
            )
        return TaskInfo()

    def logits(self, x: np.ndarray) -> np.ndarray:
        return self.analytic_term.scores(torch.as_tensor(np.asarray(x, np.float32))).numpy()

    def predict(self, x: np.ndarray) -> list[str]:
        return [self.categories[i] for i in self.logits(x).argmax(1)]

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        return self.analytic_term.param_count()


# ----------------------------------------------------------------------------- MLP baselines
@dataclass(frozen=True)
class MlpConfig:
    """Training of the fixed-size MLP baselines; the same budget knobs as DenHyperParams.fast."""

    hidden: tuple[int, int] = (1024, 256)
    optimizer: str = "adam"
    lr: float = 1e-3
    batch_size: int = 32
    max_epochs: int = 40
    val_patience: int = 5
    val_fraction: float = 0.2
    """Share of each category's rows held out to pick the epoch; 0 trains ``max_epochs`` on
    all rows and keeps the last epoch (how ``joint`` runs once its epochs were chosen)."""
    rho: int = 10
    rehearsal_cap: int | None = 30
    weight_decay: float = 0.0
    """Decoupled (AdamW) weight decay; 0 is plain Adam."""


JOINT_CONFIG = MlpConfig(val_fraction=0.0, max_epochs=10, weight_decay=1e-4)
"""``joint``: every training row, a fixed budget of epochs with weight decay, the last epoch kept.
NOT yet chosen on validation (docs/evaluation/ablation.md says so): per-view features saturate
the validation split, and ``joint-lr`` is the bound quoted; tune with
``den3d evaluate --validation --methods joint --joint-option max_epochs=N ...``."""


class _Mlp:
    """features (L2-normalised, scaled by sqrt(dim)) -> h1 -> h2 -> one output per category."""

    def __init__(self, dim: int, cfg: MlpConfig, gen: torch.Generator) -> None:
        self.dim = dim
        self.cfg = cfg
        self.gen = gen
        h1, h2 = cfg.hidden
        self.layers = [self._linear(h1, dim), self._linear(h2, h1)]
        self.out_w = torch.zeros((0, h2))
        self.out_b = torch.zeros(0)

    def _linear(self, n_out: int, n_in: int) -> list[torch.Tensor]:
        w = torch.empty(n_out, n_in).normal_(0.0, math.sqrt(2.0 / n_in), generator=self.gen)
        return [w, torch.zeros(n_out)]

    def grow(self, n: int) -> None:
        h2 = self.out_w.shape[1]
        w = torch.empty(n, h2).normal_(0.0, math.sqrt(1.0 / h2), generator=self.gen)
        self.out_w = torch.cat([self.out_w, w])
        self.out_b = torch.cat([self.out_b, torch.zeros(n)])

    def prepare(self, x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(_l2(x) * np.float32(math.sqrt(self.dim)))

    def params(self) -> list[torch.Tensor]:
        return [*self.layers[0], *self.layers[1], self.out_w, self.out_b]

    def forward(self, x: torch.Tensor, p: list[torch.Tensor]) -> torch.Tensor:
        h = torch.relu(x @ p[0].T + p[1])
        h = torch.relu(h @ p[2].T + p[3])
        return h @ p[4].T + p[5]

    def fit(self, xs: list[np.ndarray], ys: list[int]) -> float:
        """Train every weight on the given rows; returns the validation accuracy kept."""
        cfg = self.cfg
        x_tr: list[np.ndarray] = []
        x_va: list[np.ndarray] = []
        y_tr: list[int] = []
        y_va: list[int] = []
        for rows, label in zip(xs, ys, strict=True):
            n = len(rows)
            n_val = 0 if n < 3 else max(1, round(n * cfg.val_fraction))
            perm = torch.randperm(n, generator=self.gen).numpy()
            x_va.append(rows[perm[:n_val]])
            y_va += [label] * n_val
            x_tr.append(rows[perm[n_val:]])
            y_tr += [label] * (n - n_val)
        xt, yt = self.prepare(np.concatenate(x_tr)), torch.tensor(y_tr)
        xv, yv = (self.prepare(np.concatenate(x_va)), torch.tensor(y_va)) if y_va else (xt, yt)
        select = bool(y_va)  # without held-out rows, train the full budget and keep the last
        p = [t.clone().requires_grad_(True) for t in self.params()]
        opt: torch.optim.Optimizer
        if cfg.optimizer == "sgd":
            opt = torch.optim.SGD(p, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
        elif cfg.weight_decay:
            opt = torch.optim.AdamW(p, lr=cfg.lr, weight_decay=cfg.weight_decay)
        else:
            opt = torch.optim.Adam(p, lr=cfg.lr)
        best, best_p, since = -1.0, [t.detach().clone() for t in p], 0
        for _ in range(cfg.max_epochs):
            order = torch.randperm(len(yt), generator=self.gen)
            for s in range(0, len(yt), cfg.batch_size):
                idx = order[s : s + cfg.batch_size]
                opt.zero_grad(set_to_none=True)
                F.cross_entropy(self.forward(xt[idx], p), yt[idx]).backward()
                opt.step()
            with torch.no_grad():
                acc = float((self.forward(xv, p).argmax(1) == yv).float().mean())
            # >=: of equally good epochs keep the latest (validation saturates at 100 % early;
            # a strict > froze the first such epoch), as DenHead's selection does.
            if acc >= best or not select:
                best, best_p, since = acc, [t.detach().clone() for t in p], 0
            else:
                since += 1
                if since >= cfg.val_patience:
                    break
        self.layers = [[best_p[0], best_p[1]], [best_p[2], best_p[3]]]
        self.out_w, self.out_b = best_p[4], best_p[5]
        return best

    def logits(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.forward(self.prepare(x), self.params()).numpy()

    def count(self) -> int:
        return int(sum(t.numel() for t in self.params()))


class MlpMethod:
    """``replay-mlp`` (rehearsal as Algorithm 1), ``finetune`` (none) or ``joint`` (everything)."""

    feature_kind: FeatureKind = "stacked"

    def __init__(
        self, name: str, dim: int, cfg: MlpConfig, seed: int, replay: str = "quota"
    ) -> None:
        if replay not in ("quota", "none", "all"):
            raise ValueError(f"replay must be quota, none or all, got {replay!r}")
        self.name = name
        self.dim = dim
        self.cfg = cfg
        self.replay = replay
        self.gen = torch.Generator().manual_seed(seed)
        self.seed = seed
        self.categories: list[str] = []
        self.store = InMemoryRehearsal()
        self.net = _Mlp(dim, cfg, self.gen)
        self.tasks = 0

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        fresh = sorted(c for c in new if c not in self.categories)
        old = list(self.categories)
        self.categories += fresh
        rows: dict[str, np.ndarray] = {}
        if self.replay == "all":
            rows = {c: self.store.sample({c: 10**9}, 0)[c] for c in old}
            self.net = _Mlp(self.dim, self.cfg, self.gen)  # offline: from scratch every time
            self.net.grow(len(self.categories))
        else:
            if self.replay == "quota" and old:
                n_new = sum(len(v) for v in new.values())
                quota = rehearsal_quota(n_new, old, self.cfg.rho, self.cfg.rehearsal_cap)
                rows = self.store.sample(quota, self.seed + self.tasks)
            self.net.grow(len(fresh))
        for c, r in new.items():
            rows[c] = np.concatenate([rows[c], r]) if c in rows else np.asarray(r, np.float32)
            self.store.add(c, r)
        names = sorted(rows, key=self.categories.index)
        val = self.net.fit([rows[c] for c in names], [self.categories.index(c) for c in names])
        self.tasks += 1
        return TaskInfo(val_accuracy=val)

    def predict(self, x: np.ndarray) -> list[str]:
        return [self.categories[i] for i in self.net.logits(x).argmax(1)]

    def logits(self, x: np.ndarray) -> np.ndarray:
        return self.net.logits(x)

    def hidden_units(self) -> list[int] | None:
        return list(self.cfg.hidden)

    def param_count(self) -> int:
        """The network and, for the replaying methods, every stored row."""
        rows = 0 if self.replay == "none" else sum(self.store.counts().values())
        return self.net.count() + rows * self.dim


# ----------------------------------------------------------------------------- logistic regression
@dataclass(frozen=True)
class LogisticConfig:
    """``joint-lr``: multinomial logistic regression on L2-normalised features."""

    weight_decay: float = 1e-2
    """Coefficient of ``0.5 * ||W||^2`` (mean cross-entropy + this). Chosen on validation rows
    only (docs/evaluation/ablation.md): 1e-5..1e-2 tie on every split tried, 1e-1 loses 0.3
    points on one-triplet grey features; the largest tie is kept (better conditioned, faster)."""
    scale: float = 16.0
    """Features are L2-normalised and multiplied by this, so weight decay is not fighting a
    tiny input norm."""
    max_iter: int = 300
    tolerance: float = 1e-6


class LogisticMethod:
    """Offline: after every task, logistic regression refitted on every training row seen.

    The objective is strictly convex, so L-BFGS reaches the same optimum from any start; it is
    warm-started from the previous task's weights (new classes at zero) only to save time.
    """

    def __init__(self, name: str, dim: int, cfg: LogisticConfig, feature_kind: str) -> None:
        self.name = name
        self.dim = dim
        self.cfg = cfg
        self.feature_kind = feature_kind
        self.categories: list[str] = []
        self.rows: dict[str, np.ndarray] = {}
        self.w = torch.zeros((0, dim), dtype=torch.float64)
        self.b = torch.zeros(0, dtype=torch.float64)

    def _prepare(self, x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(_l2(np.asarray(x, np.float32)).astype(np.float64) * self.cfg.scale)

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        for c, r in new.items():
            rows = np.asarray(r, np.float32)
            self.rows[c] = np.concatenate([self.rows[c], rows]) if c in self.rows else rows
            if c not in self.categories:
                self.categories.append(c)
        n_new = len(self.categories) - self.w.shape[0]
        w = torch.cat([self.w, torch.zeros((n_new, self.dim), dtype=torch.float64)])
        b = torch.cat([self.b, torch.zeros(n_new, dtype=torch.float64)])
        x = self._prepare(np.concatenate([self.rows[c] for c in self.categories]))
        y = torch.tensor([i for i, c in enumerate(self.categories) for _ in self.rows[c]])
        w.requires_grad_(True)
        b.requires_grad_(True)
        opt = torch.optim.LBFGS(
            [w, b],
            lr=1.0,
            max_iter=self.cfg.max_iter,
            tolerance_grad=self.cfg.tolerance,
            tolerance_change=1e-10,
            history_size=20,
            line_search_fn="strong_wolfe",
        )
        decay = self.cfg.weight_decay

        def closure() -> torch.Tensor:
            opt.zero_grad(set_to_none=True)
            loss = F.cross_entropy(x @ w.T + b, y) + 0.5 * decay * (w * w).sum()
            loss.backward()
            return loss

        opt.step(closure)
        self.w, self.b = w.detach(), b.detach()
        return TaskInfo()

    def predict(self, x: np.ndarray) -> list[str]:
        return [self.categories[i] for i in self.logits(x).argmax(1).tolist()]

    def logits(self, x: np.ndarray) -> np.ndarray:
        return (self._prepare(x) @ self.w.T + self.b).numpy()

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        return int(self.w.numel() + self.b.numel())


# ----------------------------------------------------------------------------- prototypes
class NcmMethod:
    """Nearest class mean, cosine similarity on L2-normalised features."""

    feature_kind: FeatureKind = "stacked"

    def __init__(self, name: str = "ncm") -> None:
        self.name = name
        self.sums: dict[str, np.ndarray] = {}
        self.counts: dict[str, int] = {}

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        for c, rows in new.items():
            z = _l2(np.asarray(rows, np.float32)).astype(np.float64)
            self.sums[c] = self.sums.get(c, 0.0) + z.sum(0)
            self.counts[c] = self.counts.get(c, 0) + len(z)
        return TaskInfo()

    def predict(self, x: np.ndarray) -> list[str]:
        names = list(self.sums)
        means = _l2(np.stack([self.sums[c] / self.counts[c] for c in names]))
        return [names[i] for i in (_l2(x) @ means.T).argmax(1)]

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        return int(sum(v.size for v in self.sums.values()))


class SldaMethod:
    """Streaming LDA (Hayes & Kanan, CVPR-W 2020): class means + one shared covariance.

    The covariance is updated per task with the exact parallel (Chan et al.) merge, which equals
    Hayes & Kanan's one-sample-at-a-time update; prediction uses the precision of
    ``(1 - eps) * Sigma + eps * I`` with their shrinkage ``eps = 1e-4``.
    """

    feature_kind: FeatureKind = "stacked"

    def __init__(
        self, dim: int, name: str = "slda", shrinkage: float = 1e-4, relative: bool = False
    ) -> None:
        self.name = name
        self.dim = dim
        self.shrinkage = shrinkage
        self.relative = relative
        self.means: dict[str, np.ndarray] = {}
        self.counts: dict[str, int] = {}
        self.cov = np.zeros((dim, dim))
        self.n = 0
        self._w: np.ndarray | None = None
        self._b: np.ndarray | None = None

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        for c, rows in new.items():
            x = np.asarray(rows, np.float64)
            k = len(x)
            m_old = self.means.get(c, np.zeros(self.dim))
            n_old = self.counts.get(c, 0)
            m_batch = x.mean(0)
            # Within-class scatter of the batch, plus the shift of this class's mean.
            d = x - m_batch
            scatter = d.T @ d
            delta = m_batch - m_old
            scatter += np.outer(delta, delta) * (n_old * k / (n_old + k))
            total = self.n + k
            self.cov = (self.cov * self.n + scatter) / total
            self.n = total
            self.means[c] = (m_old * n_old + x.sum(0)) / (n_old + k)
            self.counts[c] = n_old + k
        if self.relative:  # Sigma + a * trace(Sigma) / d * I (``lda-shrunk``)
            # No within-class scatter yet (one row per category): a Euclidean class-mean rule.
            ridge = max(self.shrinkage * float(np.trace(self.cov)) / self.dim, 1e-8)
            precision = np.linalg.inv(self.cov + ridge * np.eye(self.dim))
        else:
            precision = np.linalg.inv(
                (1 - self.shrinkage) * self.cov + self.shrinkage * np.eye(self.dim)
            )
        mu = np.stack(list(self.means.values()))
        self._w = mu @ precision
        self._b = -0.5 * np.sum(self._w * mu, axis=1)
        return TaskInfo()

    def predict(self, x: np.ndarray) -> list[str]:
        assert self._w is not None and self._b is not None
        names = list(self.means)
        scores = np.asarray(x, np.float64) @ self._w.T + self._b
        return [names[i] for i in scores.argmax(1)]

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        return int(len(self.means) * self.dim + self.dim * self.dim)


@dataclass(frozen=True)
class RanpacConfig:
    """``ranpac``'s projection size and ridge coefficient (chosen on validation rows only,
    docs/evaluation/ablation.md)."""

    projection: int = 2048
    """Random ReLU features; RanPAC's 10,000 costs a 10,000^2 Gram matrix and its inverse."""
    lam: float = 100.0
    """Ridge coefficient on the Gram matrix of the projected unit-length features (0.1 to
    1,000 screened; 100 best on synthetic40)."""


class RanpacMethod:
    """RanPAC (McDonnell et al., NeurIPS 2023) on frozen features: ``h = ReLU(x R)`` with a
    fixed Gaussian ``R``, streaming ``G = sum h h^T`` and class sums ``C = sum h y^T``, and
    scores ``h^T (G + lam I)^-1 C``: exact joint ridge regression over every row seen."""

    feature_kind: FeatureKind = "stacked"

    def __init__(self, dim: int, seed: int, cfg: RanpacConfig, name: str = "ranpac") -> None:
        self.name = name
        self.cfg = cfg
        gen = torch.Generator().manual_seed(seed)
        self.proj = torch.randn((dim, cfg.projection), generator=gen, dtype=torch.float64)
        self.gram = torch.zeros((cfg.projection, cfg.projection), dtype=torch.float64)
        self.sums: dict[str, torch.Tensor] = {}
        self._w: torch.Tensor | None = None

    def _features(self, x: np.ndarray) -> torch.Tensor:
        z = torch.as_tensor(_l2(np.asarray(x, np.float32)), dtype=torch.float64)
        return torch.relu(z @ self.proj)

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        for c, rows in new.items():
            h = self._features(rows)
            self.gram += h.T @ h
            self.sums[c] = self.sums.get(c, torch.zeros(self.cfg.projection, dtype=torch.float64))
            self.sums[c] = self.sums[c] + h.sum(0)
        a = self.gram + self.cfg.lam * torch.eye(self.cfg.projection, dtype=torch.float64)
        self._w = torch.cholesky_solve(
            torch.stack(list(self.sums.values())).T, torch.linalg.cholesky(a)
        )
        return TaskInfo()

    def predict(self, x: np.ndarray) -> list[str]:
        assert self._w is not None
        names = list(self.sums)
        return [names[i] for i in (self._features(x) @ self._w).argmax(1).tolist()]

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        """The projection, the Gram matrix's upper triangle and the class sums."""
        m = self.cfg.projection
        return int(self.proj.numel() + m * (m + 1) // 2 + len(self.sums) * m)


class NearestNeighbourMethod:
    """Instance-based 1-NN with cosine similarity over every training row seen."""

    def __init__(self, name: str, feature_kind: FeatureKind) -> None:
        self.name = name
        self.feature_kind = feature_kind
        self.rows: list[np.ndarray] = []
        self.labels: list[str] = []

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        for c, rows in new.items():
            self.rows.append(_l2(np.asarray(rows, np.float32)))
            self.labels += [c] * len(rows)
        return TaskInfo()

    def predict(self, x: np.ndarray) -> list[str]:
        memory = np.concatenate(self.rows)
        return [self.labels[i] for i in (_l2(x) @ memory.T).argmax(1)]

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        return int(sum(r.size for r in self.rows))


# ----------------------------------------------------------------------------- registry
MethodFactory = Callable[[int, int], ContinualMethod]
"""(feature_dim, seed) -> a fresh method for one trial."""


def method_factory(
    name: str,
    *,
    den_overrides: Mapping[str, Any] | None = None,
    joint_config: MlpConfig | None = None,
    logistic_config: LogisticConfig | None = None,
    fusion: FeatureKind = "stacked",
) -> MethodFactory:
    """A factory for the method ``name`` (one of :data:`METHODS`) on ``fusion``'s features."""
    factory = _factory(name, den_overrides, joint_config, logistic_config)
    kind = feature_kind_of(name, fusion)

    def make(dim: int, seed: int) -> ContinualMethod:
        method = factory(dim, seed)
        method.feature_kind = kind
        return method

    return make


def _factory(
    name: str,
    den_overrides: Mapping[str, Any] | None,
    joint_config: MlpConfig | None,
    logistic_config: LogisticConfig | None,
) -> MethodFactory:
    over = dict(den_overrides or {})
    if name == "den":
        return lambda dim, seed: DenMethod(name, dim, DenHyperParams.fast(seed=seed, **over))
    if name == "den-no-skip":
        no_skip = {**over, "input_skip": False}
        return lambda dim, seed: DenMethod(name, dim, DenHyperParams.fast(seed=seed, **no_skip))
    if name == "den-no-expansion":
        never = {**over, "tau": 0.0}
        return lambda dim, seed: DenMethod(name, dim, DenHyperParams.fast(seed=seed, **never))
    if name == "den-no-selection":
        every = {**over, "selective": False}
        return lambda dim, seed: DenMethod(name, dim, DenHyperParams.fast(seed=seed, **every))
    if name == "den-no-hidden":
        return lambda dim, seed: AnalyticMethod(name, dim, DenHyperParams.fast(seed=seed, **over))
    if name == "den-no-analytic":
        none = {**over, "analytic": "none"}
        return lambda dim, seed: DenMethod(name, dim, DenHyperParams.fast(seed=seed, **none))
    if name == "den-paper":
        return lambda dim, seed: DenMethod(name, dim, DenHyperParams.paper(seed=seed, **over))
    if name == "replay-mlp":
        return lambda dim, seed: MlpMethod(name, dim, MlpConfig(), seed, replay="quota")
    if name == "finetune":
        return lambda dim, seed: MlpMethod(name, dim, MlpConfig(), seed, replay="none")
    if name == "joint":
        cfg = joint_config or JOINT_CONFIG
        return lambda dim, seed: MlpMethod(name, dim, cfg, seed, replay="all")
    if name == "joint-lr":
        lcfg = logistic_config or LogisticConfig()
        return lambda dim, seed: LogisticMethod(name, dim, lcfg, "stacked")
    if name == "ncm":
        return lambda dim, seed: NcmMethod(name)
    if name == "slda":
        return lambda dim, seed: SldaMethod(dim, name)
    if name == "lda-shrunk":
        return lambda dim, seed: SldaMethod(dim, name, LDA_SHRINKAGE, relative=True)
    if name == "ranpac":
        return lambda dim, seed: RanpacMethod(dim, seed, RANPAC_CONFIG, name)
    if name == "knn":
        return lambda dim, seed: NearestNeighbourMethod(name, "stacked")
    if name == "orthographicnet":
        return lambda dim, seed: NearestNeighbourMethod(name, "per-view-max")
    raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")


LDA_SHRINKAGE = 0.1
"""``lda-shrunk``: ``Sigma + a * trace(Sigma) / d * I``, ``a`` chosen on validation rows
(docs/evaluation/ablation.md; 0.01 to 0.1 tie on synthetic40, the largest is kept)."""
RANPAC_CONFIG = RanpacConfig()


ORTHOGRAPHICNET_INPUT: FeatureKind = "per-view-max"
"""OrthographicNet's own input: each grey (depth) view embedded alone, features max-pooled."""


def feature_kind_of(name: str, fusion: FeatureKind = "stacked") -> FeatureKind:
    """The features ``name`` reads in a run on ``fusion``: the run's, but OrthographicNet's own."""
    return ORTHOGRAPHICNET_INPUT if name == "orthographicnet" else fusion
