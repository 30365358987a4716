"""The head itself: its categories, hyper-parameters and network (:class:`~models.den.weights.
DenWeights`), inference, and :meth:`DenHead.learn`, the paper's Algorithm 4 driving the steps
in :mod:`models.den.phases`, :mod:`models.den.selection` and :mod:`models.den.expansion`."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any, Literal, overload

import numpy as np
import torch
import torch.nn.functional as F

from models.den import expansion, phases, selection, serialization
from models.den.analytic import AnalyticTerm
from models.den.network import accuracy, cosines
from models.den.params import DenHyperParams
from models.den.reports import LearningReport, PhaseReport
from models.den.tasks import TaskData, check_examples, sample_replay, split_task
from models.den.weights import DenWeights
from models.errors import LearningError
from models.rehearsal import RehearsalSource

ScorePart = Literal["served", "network", "analytic"]


class _OnlyCategories:
    """A rehearsal source restricted to some categories (a sub-head's task)."""

    def __init__(self, source: RehearsalSource, names: set[str]) -> None:
        self._source, self._names = source, names

    def counts(self) -> dict[str, int]:
        return {k: v for k, v in self._source.counts().items() if k in self._names}

    def sample(self, quota: Mapping[str, int], seed: int) -> dict[str, np.ndarray]:
        return self._source.sample({k: v for k, v in quota.items() if k in self._names}, seed)


class _NetworkTensor:
    """One tensor of the head's :class:`DenWeights`, read and replaced through the head."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, head: None, owner: type | None = None) -> _NetworkTensor: ...
    @overload
    def __get__(self, head: DenHead, owner: type | None = None) -> torch.Tensor: ...
    def __get__(
        self, head: DenHead | None, owner: type | None = None
    ) -> torch.Tensor | _NetworkTensor:
        if head is None:
            return self
        return getattr(head.weights, self.name)

    def __set__(self, head: DenHead, value: torch.Tensor) -> None:
        head.weights.update(**{self.name: value})


class DenHead:
    """A dynamically expandable classification head over frozen backbone features.

    Categories are strings mapped to output units in the order they were learned; that order
    never changes. ``learn`` mutates the head in place; ``clone`` first to keep the parent.
    The network's tensors live in :attr:`weights`; ``head.w1`` and the others read them.
    """

    w1 = _NetworkTensor()
    b1 = _NetworkTensor()
    w2 = _NetworkTensor()
    b2 = _NetworkTensor()
    wo = _NetworkTensor()
    bo = _NetworkTensor()
    wx = _NetworkTensor()
    """Skip weights output <- input (``input_skip``); zero columns when off."""
    w2_mask = _NetworkTensor()
    """True where a W2 connection exists; False for new-h1 -> old-h2 pairs (Algorithm 3)."""

    def __init__(
        self,
        feature_dim: int,
        hparams: DenHyperParams | None = None,
        *,
        backbone_identity: str = "",
    ) -> None:
        if feature_dim < 1:
            raise ValueError("feature_dim must be >= 1")
        self.feature_dim = int(feature_dim)
        self.hparams = hparams or DenHyperParams()
        self.backbone_identity = backbone_identity
        self.categories: list[str] = []
        self.tasks_learned = 0
        hp = self.hparams
        gen = torch.Generator().manual_seed(hp.seed)
        self.weights = DenWeights.initial(feature_dim, hp.hidden, hp.input_skip, gen, hp.init_std)
        # The analytic output term (``analytic`` 'ridge' or 'lda'): statistics of every row taught.
        self.analytic_term: AnalyticTerm | None = (
            AnalyticTerm(feature_dim, 0, self.hparams.analytic_lambda, self.hparams.analytic_rule)
            if self.hparams.analytic != "none"
            else None
        )

    # ------------------------------------------------------------------ basic properties
    @property
    def hidden_sizes(self) -> list[int]:
        return self.weights.hidden_sizes

    @property
    def num_categories(self) -> int:
        return len(self.categories)

    @property
    def is_trained(self) -> bool:
        """A head can predict once it has learned its first (two-category) task."""
        return self.num_categories >= 2

    def param_count(self) -> int:
        """Parameters that exist (masked-out W2 connections do not), the analytic term's
        statistics included."""
        term = self.analytic_term
        return (term.param_count() if term is not None else 0) + self.weights.param_count()

    def nonzero_param_count(self) -> int:
        n = self.weights.nonzero_param_count()
        if self.analytic_term is not None:
            n += sum(int((t != 0).sum()) for t in self.analytic_term.tensors().values())
        return n

    def clone(self) -> DenHead:
        return copy.deepcopy(self)

    # ------------------------------------------------------------------ inference
    def _prepare(self, features: np.ndarray | torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(features, dtype=np.float32))
        if x.ndim == 1:
            x = x.unsqueeze(0)
        if x.ndim != 2 or x.shape[1] != self.feature_dim:
            raise ValueError(
                f"features must have shape (n, {self.feature_dim}), got {tuple(x.shape)}"
            )
        if not torch.isfinite(x).all():
            raise ValueError("features contain NaN or inf")
        if self.hparams.input_norm == "l2":
            x = F.normalize(x, dim=1) * math.sqrt(self.feature_dim)
        return x

    def _forward(self, x: torch.Tensor, analytic: bool = True) -> torch.Tensor:
        """The served scores; ``analytic`` False: the DEN network's alone (what learning
        validates, so the expansion trigger reads the hidden layers' capacity)."""
        net = self.weights.logits(x, self.hparams.cosine_scale)
        if (
            not analytic
            or self.analytic_term is None
            or self.hparams.analytic == "none"
            or torch.is_grad_enabled()
        ):
            return net
        assert self.hparams.cosine_scale is not None
        weight = self.hparams.cosine_scale * self.hparams.analytic_weight
        return net + weight * self.analytic_term.scores(x)

    def logits(self, features: np.ndarray | torch.Tensor, part: ScorePart = "served") -> np.ndarray:
        """Raw output scores (n x categories): the served ones, or one ``part`` of them: the
        DEN ``network`` alone, or the ``analytic`` term alone (its rule's scores)."""
        if not self.is_trained:
            raise LearningError("the head has not learned two categories yet")
        with torch.inference_mode():
            x = self._prepare(features)
            if part == "network":
                return self._forward(x, analytic=False).numpy()
            if part == "analytic":
                if self.analytic_term is None:
                    raise LearningError("the head has no analytic term")
                return self.analytic_term.scores(x).numpy()
            return self._forward(x).numpy()

    def predict(self, features: np.ndarray | torch.Tensor) -> np.ndarray:
        """Class probabilities (n x categories, softmax), columns in ``self.categories`` order."""
        if not self.is_trained:
            raise LearningError("the head has not learned two categories yet")
        with torch.inference_mode():
            return torch.softmax(self._forward(self._prepare(features)), dim=1).numpy()

    def predict_labels(self, features: np.ndarray | torch.Tensor) -> list[str]:
        probs = self.predict(features)
        return [self.categories[i] for i in probs.argmax(axis=1)]

    # ------------------------------------------------------------------ learning
    def learn(
        self,
        new_examples: Mapping[str, np.ndarray],
        rehearsal: RehearsalSource | None = None,
        *,
        seed: int | None = None,
    ) -> LearningReport:
        """Learn one task: new categories and/or more examples of known ones.

        ``new_examples`` maps a category name to its new feature rows (n x feature_dim). Names not
        yet in the head become new output units (in sorted order, appended after the existing
        ones); known names make it a "refine" task. ``rehearsal`` supplies stored examples of the
        categories the head already knows (Algorithm 1); without it old categories get no
        replay (the fine-tuning lower bound).
        """
        t0 = time.perf_counter()
        seed = self.hparams.seed + self.tasks_learned if seed is None else seed
        gen = torch.Generator().manual_seed(seed)
        new = check_examples(new_examples, self.feature_dim)
        new_names = sorted(n for n in new if n not in self.categories)
        refined = sorted(n for n in new if n in self.categories)
        initial = not self.is_trained
        if initial and len(self.categories) + len(new_names) < 2:
            raise LearningError(
                "the first task needs examples of at least two categories; "
                f"got {sorted(new) or 'none'}"
            )
        if self.hparams.analytic != "none":
            self._teach_analytic(new, new_names, rehearsal)
        subset = self._replay_subset(new, new_names, refined, seed) if not initial else None
        if subset is not None:
            return self._learn_on_subset(new, rehearsal, subset, seed, t0)
        replay: dict[str, np.ndarray] = {}
        if not initial and rehearsal is not None:
            n_new = sum(len(v) for v in new.values())
            replay = sample_replay(
                rehearsal, n_new, self.categories, self.hparams, seed, self.feature_dim
            )
        kind = "initial" if initial else ("new-categories" if new_names else "refine")
        self.categories.extend(new_names)
        self._grow_outputs(len(new_names), gen)
        data = self._split(new, replay, gen, first_seen=new_names)
        if self.hparams.cosine_scale is not None and new_names:
            phases.imprint(self.weights, data, [self.categories.index(n) for n in new_names])
        report = LearningReport(
            kind=kind,
            new_categories=new_names,
            refined_categories=refined,
            n_train=len(data.y_train),
            n_val=len(data.y_val),
            validation_source="held-out" if data.held_out else "training",
            rehearsal={k: len(v) for k, v in replay.items()},
        )
        if initial:
            report.phases.append(phases.train_all(self.weights, data, self.hparams, gen))
            report.val_accuracy = self._accuracy(data.x_val, data.y_val)
        else:
            targets = [self.categories.index(n) for n in new_names + refined]
            self._retrain_or_expand(report, data, targets, gen)
        self.tasks_learned += 1
        report.hidden_sizes = self.hidden_sizes
        report.params = self.param_count()
        report.nonzero_params = self.nonzero_param_count()
        report.seconds = time.perf_counter() - t0
        return report

    def _teach_analytic(
        self,
        new: Mapping[str, np.ndarray],
        new_names: Sequence[str],
        rehearsal: RehearsalSource | None,
    ) -> None:
        """Add the task's rows to the analytic term (new categories appended in the order
        :meth:`learn` appends their output units). A head without statistics for the
        categories it knows (learned before it had the term) first builds them from every
        stored row of ``rehearsal``."""
        if self.analytic_term is None or self.analytic_term.num_categories != len(self.categories):
            self.refit_analytic(rehearsal)
        assert self.analytic_term is not None
        self._sync_analytic(self.analytic_term)
        self.analytic_term.add_categories(len(new_names))
        index = {c: i for i, c in enumerate(self.categories)}
        index.update({c: len(self.categories) + j for j, c in enumerate(new_names)})
        for name in sorted(new):
            x = torch.as_tensor(new[name])
            self.analytic_term.add(x, torch.full((len(x),), index[name], dtype=torch.long))

    def refit_analytic(self, rehearsal: RehearsalSource | None) -> None:
        """Rebuild the analytic term from every row ``rehearsal`` stores for the head's
        categories (none without it): after examples were forgotten, their rows leave the
        statistics too. A no-op for a head without the term."""
        if self.hparams.analytic == "none":
            return
        rows: dict[str, np.ndarray] = {}
        if rehearsal is not None and self.categories:
            counts = rehearsal.counts()
            quota = {c: counts[c] for c in self.categories if counts.get(c, 0) > 0}
            rows = rehearsal.sample(quota, self.hparams.seed) if quota else {}
        self.analytic_term = AnalyticTerm.rebuilt(
            self.feature_dim,
            self.hparams.analytic_lambda,
            self.categories,
            rows,
            self.hparams.analytic_rule,
        )

    def _sync_analytic(self, term: AnalyticTerm) -> None:
        """Give ``term`` the rule and coefficient of the head's hyper-parameters (the same
        statistics serve either rule)."""
        term.lam = self.hparams.analytic_lambda
        term.rule = self.hparams.analytic_rule

    def _replay_subset(
        self,
        new: Mapping[str, np.ndarray],
        new_names: Sequence[str],
        refined: Sequence[str],
        seed: int,
    ) -> list[str] | None:
        """``replay_categories``: the old categories a task works on, or None for all of them.

        Half are the old categories whose skip rows (class-mean directions) lie nearest the
        task's new class means, the other half are drawn at random (seeded) from the rest, so
        the shared hidden layers keep seeing the whole space."""
        k = self.hparams.replay_categories
        others = [c for c in self.categories if c not in set(refined)]
        if k is None or len(others) <= k:
            return None
        rng = np.random.default_rng(seed)
        n_near = k // 2 if self.weights.has_skip else 0
        near: list[int] = []
        if n_near:
            idx = torch.tensor([self.categories.index(c) for c in others], dtype=torch.long)
            means = torch.stack(
                [F.normalize(self._prepare(new[n]).mean(0), dim=0) for n in sorted(new)]
            )
            sims = cosines(means, self.weights.wx.index_select(0, idx)).max(dim=0).values
            near = torch.topk(sims, n_near).indices.tolist()
        rest = np.setdiff1d(np.arange(len(others)), np.array(near, dtype=np.int64))
        drawn = rng.choice(rest, size=k - len(near), replace=False).tolist()
        chosen = set(near) | {int(i) for i in drawn}
        keep = {others[i] for i in chosen} | set(refined)
        return [c for c in self.categories if c in keep]

    def _learn_on_subset(
        self,
        new: Mapping[str, np.ndarray],
        rehearsal: RehearsalSource | None,
        subset: Sequence[str],
        seed: int,
        t0: float,
    ) -> LearningReport:
        """One task on a sub-head of ``subset`` (plus the task's new categories): the hidden
        layers are shared and written back; only the subset's output rows trained, every other
        category's rows stay bitwise (units added by expansion reach them with zero weights)."""
        rows = torch.tensor([self.categories.index(c) for c in subset], dtype=torch.long)
        sub = copy.copy(self)
        sub.categories = list(subset)
        sub.hparams = replace(self.hparams, replay_categories=None, analytic="none")
        sub.analytic_term = None  # the whole head's term was taught in learn()
        sub.weights = self.weights.with_outputs(rows)
        source = None if rehearsal is None else _OnlyCategories(rehearsal, set(subset))
        report = sub.learn(new, source, seed=seed)
        self.weights.write_back(sub.weights, rows)
        self.categories.extend(sub.categories[len(subset) :])
        self.tasks_learned += 1
        report.replayed_categories = len(subset) - len(report.refined_categories)
        report.hidden_sizes = self.hidden_sizes
        report.params = self.param_count()
        report.nonzero_params = self.nonzero_param_count()
        report.seconds = time.perf_counter() - t0
        return report

    def _retrain_or_expand(
        self, report: LearningReport, data: TaskData, targets: list[int], gen: torch.Generator
    ) -> None:
        """A later task (Algorithm 4): output layer, selective retraining, and expansion with
        pruning when validation accuracy stays below ``tau``."""
        own_rows = targets if self.hparams.output_skip_rows == "targets" else None
        report.phases.append(
            phases.train_output_layer(self.weights, data, self.hparams, gen, own_rows)
        )
        s1, s2 = self.select_subnetwork(targets)
        report.selected_units = [int(s1.sum()), int(s2.sum())]
        report.phases.append(self.selective_retrain(data, s1, s2, gen, targets))
        acc = self._accuracy(data.x_val, data.y_val)
        report.val_accuracy_before = acc
        report.val_accuracy = acc
        if acc >= self.hparams.tau:
            return
        added = self.expand(self.hparams.k, gen)
        report.expanded = True
        report.units_added = list(added)
        report.phases.append(self._train_new_units(data, added, gen))
        report.units_pruned = list(self.prune_new_units(added, self.hparams.prune_eps))
        report.val_accuracy = self._accuracy(data.x_val, data.y_val)

    def _split(
        self,
        new: Mapping[str, np.ndarray],
        replay: Mapping[str, np.ndarray],
        gen: torch.Generator,
        first_seen: Sequence[str] = (),
    ) -> TaskData:
        """Per category, hold out its validation rows (``val_rows``: redrawn or fixed)."""
        hp = self.hparams
        return split_task(
            self.categories,
            new,
            replay,
            hp.val_fraction,
            self._prepare,
            gen,
            rule=hp.val_rows,
            seed=hp.seed,
            first_seen=first_seen,
        )

    def _accuracy(self, x: torch.Tensor, y: torch.Tensor) -> float:
        if len(y) == 0:
            return 1.0
        with torch.no_grad():
            return accuracy(self._forward(x, analytic=False), y)

    def _grow_outputs(self, n: int, gen: torch.Generator) -> None:
        self.weights.add_outputs(n, gen, self.hparams.init_std)

    # ------------------------------------------------------------------ undo
    def rename_category(self, old: str, new: str) -> None:
        """Give an output unit a new label; weights unchanged (a rename is exact)."""
        if old not in self.categories:
            raise LearningError(f"the head has no category {old!r}")
        if new in self.categories:
            raise LearningError(f"the head already has a category {new!r}")
        self.categories[self.categories.index(old)] = new

    def remove_categories(self, names: Sequence[str]) -> None:
        """Drop these categories' output units (their rows of the output and skip layers).

        The softmax then runs over the remaining units only, so the head can never answer a
        removed label; the hidden layers keep what they learned (they serve every category).
        Unknown names are ignored.
        """
        gone = {self.categories.index(n) for n in names if n in self.categories}
        if not gone:
            return
        keep = [i for i in range(len(self.categories)) if i not in gone]
        self.weights.keep_outputs(torch.tensor(keep, dtype=torch.long))
        if self.analytic_term is not None:
            self.analytic_term.remove_categories(keep)
        self.categories = [self.categories[i] for i in keep]

    # -- the DEN steps (Algorithms 2 and 3) on the head's network ---------------------------
    def select_subnetwork(self, target_outputs: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Algorithm 2's selection (:func:`models.den.selection.select_subnetwork`)."""
        return selection.select_subnetwork(self.weights, self.hparams, target_outputs)

    def selective_retrain(
        self,
        data: TaskData,
        s1: torch.Tensor,
        s2: torch.Tensor,
        gen: torch.Generator,
        targets: Sequence[int] | None = None,
    ) -> PhaseReport:
        """Eq. 3 on the units ``s1``, ``s2`` (:func:`models.den.selection.selective_retrain`)."""
        return selection.selective_retrain(self.weights, data, self.hparams, gen, s1, s2, targets)

    def _train_new_units(
        self, data: TaskData, added: tuple[int, int], gen: torch.Generator
    ) -> PhaseReport:
        return expansion.train_new_units(self.weights, data, self.hparams, gen, added)

    def prune_new_units(self, added: tuple[int, int], eps: float) -> tuple[int, int]:
        """Remove the new units whose outgoing weights are all below ``eps``."""
        return self.weights.prune_new_units(added, eps)

    def expand(self, k: int, gen: torch.Generator | None = None) -> tuple[int, int]:
        """Add ``k`` units to each hidden layer (Algorithm 3). Old weights are untouched."""
        gen = gen or torch.Generator().manual_seed(self.hparams.seed)
        return self.weights.expand(k, gen, self.hparams.init_std)

    # ------------------------------------------------------------------ serialisation
    def to_bytes(self) -> bytes:
        """Safetensors bytes: six weight tensors, the W2 mask, and JSON metadata. No pickle."""
        return serialization.encode(
            serialization.HeadRecord(
                self.feature_dim,
                self.hparams,
                self.backbone_identity,
                self.categories,
                self.tasks_learned,
                self.weights,
                self.analytic_term,
            )
        )

    @classmethod
    def from_bytes(cls, blob: bytes) -> DenHead:
        """Load and validate a head written by :meth:`to_bytes`; raise HeadFormatError if bad."""
        decoded = serialization.decode(blob)
        head = cls.__new__(cls)
        head.feature_dim = decoded.feature_dim
        head.hparams = decoded.hparams
        head.backbone_identity = decoded.backbone_identity
        head.categories = decoded.categories
        head.tasks_learned = decoded.tasks_learned
        head.analytic_term = decoded.analytic_term
        head.weights = decoded.weights
        return head

    def describe(self) -> dict[str, Any]:
        """JSON-able summary for model-version metadata."""
        return {
            "categories": list(self.categories),
            "hidden_sizes": self.hidden_sizes,
            "params": self.param_count(),
            "nonzero_params": self.nonzero_param_count(),
            "feature_dim": self.feature_dim,
            "backbone_identity": self.backbone_identity,
            "tasks_learned": self.tasks_learned,
            "hparams": self.hparams.to_json(),
        }

    def with_hparams(self, **changes: Any) -> DenHead:
        """A copy whose future tasks use changed hyper-parameters (weights unchanged)."""
        new = replace(self.hparams, **changes)
        if new.input_skip != self.hparams.input_skip:
            raise ValueError("input_skip is part of the architecture; it cannot change later")
        head = self.clone()
        head.hparams = new
        if new.analytic == "none":
            head.analytic_term = None
        elif head.analytic_term is not None:
            head._sync_analytic(head.analytic_term)
        return head
