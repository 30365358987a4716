"""The dynamically expandable head of 3D_DEN (Jain & Kasaei), see ``shared/docs/method.md``.

Architecture: ``features -> h1 -> h2 -> one output unit per category`` (ReLU hidden layers). A
task is learned as the paper's Algorithm 4 does, with the reference code's hyper-parameters
(:class:`DenHyperParams`) and without its flaws:

* task 1 (two or more categories): train the whole network, cross-entropy + ``mu * L1``;
* later tasks: rehearsal sampling (Algorithm 1), then **selective retraining** (Algorithm 2):
  train the output layer alone, select the top hidden units with a non-zero weight into a target
  output, walk down breadth-first over non-zero weights, and retrain that sub-network alone with a
  drift penalty ``lam * ||W_S - W_S_old||^2``;
* if the accuracy on a **validation split of the taught data** (never test data) is below ``tau``:
  **dynamic expansion** (Algorithm 3): ``k`` new units per hidden layer; new units read every unit
  of the layer below but feed only new units of the layer above (and the outputs); only new units
  are trained; afterwards new units whose outgoing weights are all below ``eps`` are removed.

After every training phase, trained weights with ``|w| < zero_threshold`` are set exactly to zero;
that sparsity is what makes the selection in Algorithm 2 select anything less than everything.

The "structurally absent" connections (old h2 units never read new h1 units) are kept as a boolean
mask on ``W2`` for the life of the head, so later tasks cannot silently re-wire them.
"""

from __future__ import annotations

import copy
import json
import math
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from models.errors import HeadFormatError, LearningError
from models.rehearsal import RehearsalSource, rehearsal_quota

FORMAT_VERSION = "den3d-head-v1"
MAX_CATEGORY_NAME = 64

InputNorm = Literal["none", "l2"]
L1Mode = Literal["penalty", "proximal"]


@dataclass(frozen=True)
class DenHyperParams:
    """Every tuning knob of the head. Defaults are the reference code's values (method.md)."""

    hidden: tuple[int, int] = (1024, 256)
    """Hidden sizes at start: the reference code's 1280 -> 1024 -> 256 -> outputs."""
    k: int = 5
    """Units added to each hidden layer on expansion (reference code)."""
    lr: float = 1e-3
    """Adam learning rate (paper: Adam with defaults)."""
    mu: float = 1e-3
    """L1 coefficient on the trained weights (reference code); drives the sparsity Alg. 2 uses."""
    lam: float = 0.7
    """Drift coefficient on ``||W_S - W_S_old||^2`` (reference code uses L2, not the paper's L1)."""
    zero_threshold: float = 1e-5
    """Trained weights below this magnitude are set exactly to zero after each phase."""
    rho: int = 20
    """Minimum replayed examples per old category (Algorithm 1)."""
    rehearsal_cap: int | None = None
    """Optional upper bound on replayed examples per old category (None: Algorithm 1 as written)."""
    batch_size: int = 5
    """Mini-batch size (reference code)."""
    max_epochs: int = 50
    """Epoch budget per training phase (reference code)."""
    perfect_epochs_to_stop: int = 10
    """Stop a phase after this many epochs at 100 % training accuracy (reference code)."""
    max_steps: int | None = None
    """Optional cap on mini-batch steps per phase in the epoch mode (None: epochs only, as the
    reference code): early stopping still ends small tasks sooner, the cap bounds large ones
    (not in the paper)."""
    steps_per_phase: int | None = None
    """None: epochs and early stopping as the reference code. An int: every phase runs exactly
    this many mini-batch steps (batches drawn across epochs), checks validation accuracy ten
    times and keeps the best weights. With rehearsal the task data grows with every known
    category, so an epoch budget makes a task's cost grow linearly with the categories (the
    paper's ~9x); a step budget makes it flat (not in the paper)."""
    val_patience: int = 0
    """>0: also stop when validation accuracy has not improved for this many epochs and keep the
    best epoch's weights (not in the reference code; 0 keeps it faithful)."""
    tau: float = 0.85
    """Expand when validation accuracy after selective retraining is below this (paper)."""
    prune_eps: float = 1e-2
    """A new unit whose outgoing |w| are all below this is removed (the paper sets it
    empirically and the reference code gives no value; 1e-2 is ~10x Adam's step, the noise floor
    an L1-pressed weight hovers in)."""
    val_fraction: float = 0.2
    """Share of each category's task data held out to decide expansion (never test data)."""
    input_norm: InputNorm = "none"
    """'l2': scale every feature vector to norm sqrt(dim) before the head (not in the paper)."""
    init_std: float | None = None
    """Std of the (2-sigma truncated) normal initial weights; None: He, sqrt(2 / fan_in), which
    keeps ReLU activations alive under the L1 pressure (a fixed 0.01 left units dead)."""
    l1_mode: L1Mode = "penalty"
    """'penalty': ``mu * |W|`` in the loss, as the paper writes it (Adam then leaves weights
    hovering near zero, so few are ever exactly zero); 'proximal': a soft-threshold step after
    every update (ISTA), which produces the exact zeros Algorithm 2's selection relies on."""
    cosine_scale: float | None = None
    """None: a linear output layer (paper). A float ``s``: cosine outputs,
    ``s * cos(h2, w_c)`` with no bias, and each new category's weights imprinted with the mean
    of its training rows' h2 activations (not in the paper). Old and new categories then score
    on one scale, so the head is not biased towards the category trained last, and the
    imprinted row is exactly zero on the units the new category does not use, which gives
    Algorithm 2 a real sub-network to select."""
    input_skip: bool = False
    """True: the output layer also reads the (normalised) input features directly,
    ``s/2 * (cos(h2, w_c) + cos(x, v_c))`` in cosine mode (``+ x @ v_c`` when linear), with
    ``v_c`` imprinted as the class mean of ``x``: a new category starts as a nearest-class-mean
    classifier on the backbone features and the DEN hidden layers (selected, retrained,
    expanded, pruned as before) add what the raw features miss. The hidden layers alone lose
    information the 1,280-d features hold (COIL-100: 82 % after 99 tasks vs 92 % for NCM on the
    same features). Not in the paper; the skip weights are not L1-penalised; selective
    retraining trains only the task's own rows of them (every row trains in the output-layer
    phase)."""
    seed: int = 0
    """Seed of initialisation, shuffling, sampling and the validation split."""

    def __post_init__(self) -> None:
        if len(self.hidden) != 2 or min(self.hidden) < 1:
            raise ValueError("hidden must be two positive sizes")
        if self.k < 1 or self.batch_size < 1 or self.max_epochs < 1:
            raise ValueError("k, batch_size and max_epochs must be >= 1")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError("max_steps must be >= 1 or None")
        if self.steps_per_phase is not None and self.steps_per_phase < 1:
            raise ValueError("steps_per_phase must be >= 1 or None")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError("val_fraction must be in [0, 1)")
        if self.tau < 0.0:
            raise ValueError("tau must be >= 0 (above 1 expands on every task)")
        if self.input_norm not in ("none", "l2"):
            raise ValueError("input_norm must be 'none' or 'l2'")
        if self.l1_mode not in ("penalty", "proximal"):
            raise ValueError("l1_mode must be 'penalty' or 'proximal'")
        if self.cosine_scale is not None and self.cosine_scale <= 0:
            raise ValueError("cosine_scale must be > 0 or None")

    @classmethod
    def paper(cls, **overrides: Any) -> DenHyperParams:
        """The faithful configuration (reference hyper-parameters)."""
        return cls(**overrides)

    @classmethod
    def fast(cls, **overrides: Any) -> DenHyperParams:
        """Service/evaluation defaults: the same method, with a bounded cost per task.

        Every choice was measured on cached COIL-100 features, 3 category orders, 99 tasks
        (docs/evaluation/ablation.md has each run and its command):

        * ``mu=0`` (no L1): with Adam, ``mu * |w|`` moves every weight whose data gradient is
          small by a full learning-rate step towards zero, whatever ``mu`` is (Adam normalises
          the step). Over 99 tasks of ~200 steps that erased what old categories relied on:
          81.3 % GCA, 16 % forgetting with ``mu=1e-3``; 91.7 %, 6 % with ``mu=0``. Proximal L1
          strong enough to make selection sparse (``mu=0.2``) cost 6.6 points on synthetic40.
          Without L1 the sub-network selection of Algorithm 2 covers (nearly) every unit, so
          selective retraining retrains the whole head under the drift penalty; ``den-paper``
          (:meth:`paper`) keeps the reference L1.
        * ``input_skip`` (+0.8) and ``cosine_scale=24`` (+1.0 over 16; 32 was better on
          COIL-100 but 1.1 worse on synthetic40): 93.5 % on COIL-100, above SLDA (92.9) and
          the joint upper bound (92.8); 77.0 % on synthetic40 (joint 78.5).
        * ``val_fraction=0.1``: with 12 triplets per category, 20 % held out is 2-3 fewer
          training examples per category (same GCA, APA 95.6 vs 95.3 %).
        * ``steps_per_phase=100`` makes a task's cost flat (task 99 / task 10 = 1.1-1.2x, about
          1 s each on this 2-core machine) where the epoch budget grew with the rehearsed set;
          200 steps cost twice as much for no gain.
        * ``lam=0.01``: the reference drift coefficient (0.7 on a sum of squares over every
          selected weight) froze the sub-network (10 points lost on 40 categories); without any
          drift, 100 steps on a three-category task of 12 triplets each overfit.
        * hidden 256/128 starts at 384 units instead of 1,280 (512/256: 92.8 %, 1.8x slower);
          the rehearsal cap bounds the replayed set; normalised inputs make one learning rate
          fit every backbone; cosine outputs with imprinted new weights remove the bias
          towards the newest category.
        """
        base: dict[str, Any] = {
            "hidden": (256, 128),
            "batch_size": 32,
            "max_epochs": 40,
            "perfect_epochs_to_stop": 3,
            "val_patience": 5,
            "max_steps": 150,
            "steps_per_phase": 100,
            "mu": 0.0,
            "lam": 0.01,
            "rehearsal_cap": 30,
            "rho": 10,
            "val_fraction": 0.1,
            "input_norm": "l2",
            "cosine_scale": 24.0,
            "input_skip": True,
        }
        base.update(overrides)
        return cls(**base)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> DenHyperParams:
        known = {f.name for f in fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in known}
        if "hidden" in kwargs:
            kwargs["hidden"] = tuple(int(x) for x in kwargs["hidden"])
        return cls(**kwargs)


@dataclass
class PhaseReport:
    """One training phase of a task."""

    name: str
    epochs: int
    seconds: float
    train_accuracy: float
    val_accuracy: float | None
    trained_params: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class LearningReport:
    """What :meth:`DenHead.learn` did, for the job record and the evaluation."""

    kind: str  # "initial" | "new-categories" | "refine"
    new_categories: list[str]
    refined_categories: list[str]
    n_train: int
    n_val: int
    validation_source: str  # "held-out" | "training" (too few examples to hold any out)
    rehearsal: dict[str, int]
    phases: list[PhaseReport] = field(default_factory=list)
    selected_units: list[int] = field(default_factory=list)
    val_accuracy_before: float | None = None
    val_accuracy: float | None = None
    expanded: bool = False
    units_added: list[int] = field(default_factory=lambda: [0, 0])
    units_pruned: list[int] = field(default_factory=lambda: [0, 0])
    hidden_sizes: list[int] = field(default_factory=list)
    params: int = 0
    nonzero_params: int = 0
    seconds: float = 0.0

    @property
    def phase_names(self) -> list[str]:
        return [p.name for p in self.phases]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["phase_names"] = self.phase_names
        return d


@dataclass
class _TaskData:
    x_train: torch.Tensor
    y_train: torch.Tensor
    x_val: torch.Tensor
    y_val: torch.Tensor
    held_out: bool


def validate_category_name(name: str) -> str:
    """Category names are non-empty, trimmed, printable strings of at most 64 characters."""
    if not isinstance(name, str):
        raise LearningError(f"category name must be a string, got {type(name).__name__}")
    if not name or name != name.strip():
        raise LearningError(f"category name {name!r} is empty or has surrounding whitespace")
    if len(name) > MAX_CATEGORY_NAME:
        raise LearningError(f"category name is longer than {MAX_CATEGORY_NAME} characters")
    if not name.isprintable():
        raise LearningError(f"category name {name!r} contains control characters")
    return name


class DenHead:
    """A dynamically expandable classification head over frozen backbone features.

    Categories are strings mapped to output units in the order they were learned; that order
    never changes. ``learn`` mutates the head in place; ``clone`` first to keep the parent.
    """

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
        h1, h2 = self.hparams.hidden
        gen = torch.Generator().manual_seed(self.hparams.seed)
        self.w1 = self._init((h1, feature_dim), gen)
        self.b1 = torch.zeros(h1)
        self.w2 = self._init((h2, h1), gen)
        self.b2 = torch.zeros(h2)
        self.wo = torch.zeros((0, h2))
        self.bo = torch.zeros(0)
        # Skip weights output <- input (``input_skip``); zero columns when off.
        self.wx = torch.zeros((0, feature_dim if self.hparams.input_skip else 0))
        # True where a W2 connection exists; False for new-h1 -> old-h2 pairs (Algorithm 3).
        self.w2_mask = torch.ones((h2, h1), dtype=torch.bool)

    # ------------------------------------------------------------------ basic properties
    @property
    def hidden_sizes(self) -> list[int]:
        return [int(self.w1.shape[0]), int(self.w2.shape[0])]

    @property
    def num_categories(self) -> int:
        return len(self.categories)

    @property
    def is_trained(self) -> bool:
        """A head can predict once it has learned its first (two-category) task."""
        return self.num_categories >= 2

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
        return int(
            sum(
                int((t != 0).sum())
                for t in (self.w1, self.b1, self.w2, self.b2, self.wo, self.bo, self.wx)
            )
        )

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

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        h1 = torch.relu(x @ self.w1.T + self.b1)
        h2 = torch.relu(h1 @ self.w2.T + self.b2)
        return self._outputs(h2, self.wo, self.bo, x, self.wx)

    def _outputs(
        self,
        h2: torch.Tensor,
        wo: torch.Tensor,
        bo: torch.Tensor,
        x: torch.Tensor,
        wx: torch.Tensor,
        cos_x: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The output layer: linear (paper) or scaled cosine (``cosine_scale``), plus the
        input skip term when ``input_skip`` (``wx`` has zero columns otherwise). ``cos_x``:
        the skip term's cosines, when the caller has them (selective retraining)."""
        scale = self.hparams.cosine_scale
        skip = wx.shape[1] > 0
        if scale is None:
            out = h2 @ wo.T + bo
            return out + x @ wx.T if skip else out
        cos = F.normalize(h2, dim=1, eps=1e-8) @ F.normalize(wo, dim=1, eps=1e-8).T
        if not skip:
            return scale * cos
        if cos_x is None:
            cos_x = F.normalize(x, dim=1, eps=1e-8) @ F.normalize(wx, dim=1, eps=1e-8).T
        return (scale / 2) * (cos + cos_x)

    def _imprint(self, data: _TaskData, labels: Sequence[int]) -> None:
        """Cosine mode: a new category's weights = mean h2 activation of its training rows."""
        with torch.no_grad():
            h1 = torch.relu(data.x_train @ self.w1.T + self.b1)
            h2 = F.normalize(torch.relu(h1 @ self.w2.T + self.b2), dim=1, eps=1e-8)
            old = [i for i in range(self.wo.shape[0]) if i not in set(labels)]
            norm = float(self.wo[old].norm(dim=1).mean()) if old else 1.0
            for label in labels:
                rows = h2[data.y_train == label]
                if len(rows):
                    self.wo[label] = F.normalize(rows.mean(0), dim=0, eps=1e-8) * norm
            if self.wx.shape[1] > 0:
                xn = F.normalize(data.x_train, dim=1, eps=1e-8)
                for label in labels:
                    rows = xn[data.y_train == label]
                    if len(rows):
                        self.wx[label] = F.normalize(rows.mean(0), dim=0, eps=1e-8)

    def logits(self, features: np.ndarray | torch.Tensor) -> np.ndarray:
        """Raw output scores (n x categories)."""
        if not self.is_trained:
            raise LearningError("the head has not learned two categories yet")
        with torch.inference_mode():
            return self._forward(self._prepare(features)).numpy()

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
        hp = self.hparams
        seed = hp.seed + self.tasks_learned if seed is None else seed
        gen = torch.Generator().manual_seed(seed)
        new = self._check_examples(new_examples)
        new_names = sorted(n for n in new if n not in self.categories)
        refined = sorted(n for n in new if n in self.categories)
        initial = not self.is_trained
        if initial and len(self.categories) + len(new_names) < 2:
            raise LearningError(
                "the first task needs examples of at least two categories; "
                f"got {sorted(new) or 'none'}"
            )

        quota: dict[str, int] = {}
        replay: dict[str, np.ndarray] = {}
        if not initial and rehearsal is not None:
            n_new = sum(len(v) for v in new.values())
            quota = rehearsal_quota(n_new, self.categories, hp.rho, hp.rehearsal_cap)
            sampled = rehearsal.sample(quota, seed)
            replay = {k: np.asarray(v, np.float32) for k, v in sampled.items()}
            for name, rows in replay.items():
                if name not in self.categories:
                    raise LearningError(f"rehearsal returned unknown category {name!r}")
                if rows.ndim != 2 or rows.shape[1] != self.feature_dim:
                    raise LearningError(f"rehearsal rows for {name!r} have shape {rows.shape}")

        kind = "initial" if initial else ("new-categories" if new_names else "refine")
        self.categories.extend(new_names)
        self._grow_outputs(len(new_names), gen)
        data = self._split(new, replay, gen)
        if hp.cosine_scale is not None and new_names:
            self._imprint(data, [self.categories.index(n) for n in new_names])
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
            report.phases.append(self._train_all(data, gen))
            report.val_accuracy = self._accuracy(data.x_val, data.y_val)
        else:
            targets = [self.categories.index(n) for n in new_names + refined]
            report.phases.append(self._train_output_layer(data, gen))
            s1, s2 = self.select_subnetwork(targets)
            report.selected_units = [int(s1.sum()), int(s2.sum())]
            report.phases.append(self.selective_retrain(data, s1, s2, gen, targets))
            acc = self._accuracy(data.x_val, data.y_val)
            report.val_accuracy_before = acc
            report.val_accuracy = acc
            if acc < hp.tau:
                added = self.expand(hp.k, gen)
                report.expanded = True
                report.units_added = list(added)
                report.phases.append(self._train_new_units(data, added, gen))
                report.units_pruned = list(self.prune_new_units(added, hp.prune_eps))
                report.val_accuracy = self._accuracy(data.x_val, data.y_val)

        self.tasks_learned += 1
        report.hidden_sizes = self.hidden_sizes
        report.params = self.param_count()
        report.nonzero_params = self.nonzero_param_count()
        report.seconds = time.perf_counter() - t0
        return report

    def _check_examples(self, new_examples: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not new_examples:
            raise LearningError("a task needs at least one example")
        out: dict[str, np.ndarray] = {}
        for name, rows in new_examples.items():
            validate_category_name(name)
            arr = np.asarray(rows, dtype=np.float32)
            if arr.ndim == 1:
                arr = arr[None, :]
            if arr.ndim != 2 or arr.shape[1] != self.feature_dim or len(arr) == 0:
                raise LearningError(
                    f"examples of {name!r} must have shape (n>=1, {self.feature_dim}), "
                    f"got {arr.shape}"
                )
            if not np.isfinite(arr).all():
                raise LearningError(f"examples of {name!r} contain NaN or inf")
            out[name] = arr
        return out

    def _split(
        self,
        new: Mapping[str, np.ndarray],
        replay: Mapping[str, np.ndarray],
        gen: torch.Generator,
    ) -> _TaskData:
        """Per category, hold out ``val_fraction`` (at least one row when it has >= 3)."""
        xs_tr: list[np.ndarray] = []
        ys_tr: list[np.ndarray] = []
        xs_va: list[np.ndarray] = []
        ys_va: list[np.ndarray] = []
        frac = self.hparams.val_fraction
        for name in self.categories:
            parts = [a for a in (replay.get(name), new.get(name)) if a is not None]
            if not parts:
                continue
            rows = np.concatenate(parts, axis=0)
            label = self.categories.index(name)
            n = len(rows)
            n_val = 0 if frac == 0 or n < 3 else max(1, round(n * frac))
            perm = torch.randperm(n, generator=gen).numpy()
            xs_va.append(rows[perm[:n_val]])
            ys_va.append(np.full(n_val, label))
            xs_tr.append(rows[perm[n_val:]])
            ys_tr.append(np.full(n - n_val, label))
        x_tr = self._prepare(np.concatenate(xs_tr))
        y_tr = torch.as_tensor(np.concatenate(ys_tr), dtype=torch.long)
        x_va_np = np.concatenate(xs_va) if xs_va else np.zeros((0, self.feature_dim), np.float32)
        y_va = torch.as_tensor(np.concatenate(ys_va), dtype=torch.long)
        if len(y_va) == 0:
            # Too few examples to hold any out: decide on the training data and say so.
            return _TaskData(x_tr, y_tr, x_tr, y_tr, held_out=False)
        return _TaskData(x_tr, y_tr, self._prepare(x_va_np), y_va, held_out=True)

    def _accuracy(self, x: torch.Tensor, y: torch.Tensor) -> float:
        if len(y) == 0:
            return 1.0
        with torch.no_grad():
            return float((self._forward(x).argmax(dim=1) == y).float().mean())

    def _init(self, shape: tuple[int, int], gen: torch.Generator) -> torch.Tensor:
        std = self.hparams.init_std or math.sqrt(2.0 / shape[1])
        t = torch.empty(shape)
        # Truncated normal like the TF reference; generator-driven for determinism.
        t.normal_(0.0, std, generator=gen)
        return t.clamp_(-2 * std, 2 * std)

    def _grow_outputs(self, n: int, gen: torch.Generator) -> None:
        if n == 0:
            return
        self.wo = torch.cat([self.wo, self._init((n, self.wo.shape[1]), gen)], dim=0)
        self.bo = torch.cat([self.bo, torch.zeros(n)])
        self.wx = torch.cat([self.wx, torch.zeros((n, self.wx.shape[1]))], dim=0)

    # -- Algorithm 2 ---------------------------------------------------------------------
    def select_subnetwork(self, target_outputs: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Breadth-first selection over non-zero weights, from the target outputs down.

        Returns boolean masks over h1 and h2 units.
        """
        tgt = torch.as_tensor(list(target_outputs), dtype=torch.long)
        s2 = (self.wo[tgt] != 0).any(dim=0)
        s1 = ((self.w2[s2] != 0) & self.w2_mask[s2]).any(dim=0)
        return s1, s2

    def selective_retrain(
        self,
        data: _TaskData,
        s1: torch.Tensor,
        s2: torch.Tensor,
        gen: torch.Generator,
        targets: Sequence[int] | None = None,
    ) -> PhaseReport:
        """Retrain only the selected sub-network (Eq. 3) with L1 and a drift penalty.

        ``targets`` (the task's output units): with ``input_skip``, only their skip rows train
        here; the output-layer phase before trains every row."""
        m1 = s1[:, None].expand_as(self.w1)
        mb1 = s1.clone()
        m2 = (s2[:, None] & s1[None, :]) & self.w2_mask
        mb2 = s2.clone()
        mo = s2[None, :].expand_as(self.wo)
        mbo = torch.ones_like(self.bo, dtype=torch.bool)
        return self._train(
            "selective-retraining",
            data,
            {
                "w1": m1.contiguous(),
                "b1": mb1,
                "w2": m2,
                "b2": mb2,
                "wo": mo.contiguous(),
                "bo": mbo,
            },
            gen,
            drift=True,
            skip_rows=targets,
        )

    def _train_output_layer(self, data: _TaskData, gen: torch.Generator) -> PhaseReport:
        """Eq. 2: all weights into the output layer, hidden layers frozen (features precomputed)."""
        with torch.no_grad():
            h1 = torch.relu(data.x_train @ self.w1.T + self.b1)
            h2_tr = torch.relu(h1 @ self.w2.T + self.b2)
            h1v = torch.relu(data.x_val @ self.w1.T + self.b1)
            h2_va = torch.relu(h1v @ self.w2.T + self.b2)
        wo = self.wo.clone().requires_grad_(True)
        bo = self.bo.clone().requires_grad_(True)
        wx = self.wx.clone().requires_grad_(True)

        def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
            if val:
                h, x = h2_va, data.x_val
            elif idx is None:
                h, x = h2_tr, data.x_train
            else:
                h, x = h2_tr[idx], data.x_train[idx]
            return self._outputs(h, wo, bo, x, wx)

        params = [wo, bo, wx] if wx.shape[1] > 0 else [wo, bo]
        rep = self._fit("output-layer", data, params, forward, [(wo, None)], gen)
        self.wo = self._zero_small(wo.detach(), torch.ones_like(self.wo, dtype=torch.bool))
        self.bo = bo.detach()
        self.wx = wx.detach()
        return rep

    def _train_all(self, data: _TaskData, gen: torch.Generator) -> PhaseReport:
        """Eq. 1: the first task trains every weight."""
        masks = {
            "w1": torch.ones_like(self.w1, dtype=torch.bool),
            "b1": torch.ones_like(self.b1, dtype=torch.bool),
            "w2": self.w2_mask.clone(),
            "b2": torch.ones_like(self.b2, dtype=torch.bool),
            "wo": torch.ones_like(self.wo, dtype=torch.bool),
            "bo": torch.ones_like(self.bo, dtype=torch.bool),
        }
        return self._train("initial", data, masks, gen, drift=False)

    def _train(
        self,
        name: str,
        data: _TaskData,
        masks: Mapping[str, torch.Tensor],
        gen: torch.Generator,
        *,
        drift: bool,
        skip_rows: Sequence[int] | None = None,
    ) -> PhaseReport:
        """Train the entries of the six tensors where ``masks`` is True; the rest stay bitwise.

        ``skip_rows``: in cosine mode with ``input_skip``, only these rows of the skip weights
        train (the rest stay bitwise); None trains them all."""
        names = ["w1", "b1", "w2", "b2", "wo", "bo"]
        hp = self.hparams
        skip = self.wx.shape[1] > 0
        # Selective retraining in cosine mode trains only the target categories' skip rows: the
        # other rows' cosine terms are fixed, computed once per phase. All categories x 1,280
        # skip weights trained at every step made a task's cost grow with every category
        # (0.61 -> 0.88 s between tasks 10 and 98); freezing all of them cost 1.2-1.4 points.
        partial = skip and skip_rows is not None and hp.cosine_scale is not None
        if skip and not partial:
            # The skip weights are part of the output layer: trained wherever outputs are.
            names.append("wx")
            masks = {**masks, "wx": torch.ones_like(self.wx, dtype=torch.bool)}
        old = {n: getattr(self, n).clone() for n in names}
        params = {n: old[n].clone().requires_grad_(True) for n in names}
        fmask = {n: masks[n].to(torch.float32) for n in names}
        rows = torch.as_tensor(list(skip_rows or []), dtype=torch.long)
        wx_rows = self.wx[rows].clone().requires_grad_(True)
        fixed_tr = fixed_va = torch.zeros(0)
        if partial:
            with torch.no_grad():
                wxn = F.normalize(self.wx, dim=1, eps=1e-8)
                fixed_tr = F.normalize(data.x_train, dim=1, eps=1e-8) @ wxn.T
                fixed_va = F.normalize(data.x_val, dim=1, eps=1e-8) @ wxn.T

        def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
            x = data.x_val if val else (data.x_train if idx is None else data.x_train[idx])
            h1 = torch.relu(x @ params["w1"].T + params["b1"])
            h2 = torch.relu(h1 @ params["w2"].T + params["b2"])
            cos_x = None
            if partial:
                fixed = fixed_va if val else (fixed_tr if idx is None else fixed_tr[idx])
                own = F.normalize(x, dim=1, eps=1e-8) @ F.normalize(wx_rows, dim=1, eps=1e-8).T
                cos_x = fixed.index_copy(1, rows, own)
            wx = params.get("wx", self.wx)
            return self._outputs(h2, params["wo"], params["bo"], x, wx, cos_x)

        def drift_penalty() -> torch.Tensor:
            total = torch.zeros(())
            for n in ("w1", "w2", "wo"):
                total = total + hp.lam * (((params[n] - old[n]) * fmask[n]) ** 2).sum()
            return total

        def after_step() -> None:
            # Masked gradients keep frozen entries fixed; re-asserting them guards against any
            # optimizer state leaking into them.
            with torch.no_grad():
                for n in names:
                    p = params[n]
                    p.copy_(torch.where(masks[n], p, old[n]))

        def grad_hook() -> None:
            for n in names:
                g = params[n].grad
                if g is not None:
                    g.mul_(fmask[n])

        rep = self._fit(
            name,
            data,
            list(params.values()) + ([wx_rows] if partial else []),
            forward,
            [(params[n], fmask[n]) for n in ("w1", "w2", "wo")],
            gen,
            extra_penalty=drift_penalty if drift and hp.lam > 0 else None,
            grad_hook=grad_hook,
            after_step=after_step,
        )
        for n in names:
            value = params[n].detach()
            if n.startswith("w"):
                value = self._zero_small(value, masks[n])
            setattr(self, n, value)
        if partial:
            wx = self.wx.clone()
            wx[rows] = wx_rows.detach()
            self.wx = wx
        return rep

    # -- Algorithm 3 ---------------------------------------------------------------------
    def expand(self, k: int, gen: torch.Generator | None = None) -> tuple[int, int]:
        """Add ``k`` units to each hidden layer. Old weights are untouched.

        New h1 units read all inputs; new h2 units read all h1 units (old and new); old h2 units
        never read new h1 units (mask); new h2 units feed every output.
        """
        gen = gen or torch.Generator().manual_seed(self.hparams.seed)
        h1, h2 = self.hidden_sizes
        self.w1 = torch.cat([self.w1, self._init((k, self.feature_dim), gen)])
        self.b1 = torch.cat([self.b1, torch.zeros(k)])
        w2 = torch.zeros((h2 + k, h1 + k))
        w2[:h2, :h1] = self.w2
        w2[h2:, :] = self._init((k, h1 + k), gen)
        self.w2 = w2
        self.b2 = torch.cat([self.b2, torch.zeros(k)])
        mask = torch.zeros((h2 + k, h1 + k), dtype=torch.bool)
        mask[:h2, :h1] = self.w2_mask
        mask[h2:, :] = True
        self.w2_mask = mask
        self.wo = torch.cat([self.wo, self._init((self.wo.shape[0], k), gen)], dim=1)
        return k, k

    def _train_new_units(
        self, data: _TaskData, added: tuple[int, int], gen: torch.Generator
    ) -> PhaseReport:
        """Eq. 4: only the new units' weights train; old activations are precomputed once."""
        k1, k2 = added
        h1, h2 = self.hidden_sizes
        o1, o2 = h1 - k1, h2 - k2
        with torch.no_grad():

            def frozen(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                a1 = torch.relu(x @ self.w1[:o1].T + self.b1[:o1])
                a2 = torch.relu(a1 @ self.w2[:o2, :o1].T + self.b2[:o2])
                return a1, a2

            a1_tr, base_tr = frozen(data.x_train)
            a1_va, base_va = frozen(data.x_val)
        w1n = self.w1[o1:].clone().requires_grad_(True)
        b1n = self.b1[o1:].clone().requires_grad_(True)
        w2n = self.w2[o2:].clone().requires_grad_(True)
        b2n = self.b2[o2:].clone().requires_grad_(True)
        won = self.wo[:, o2:].clone().requires_grad_(True)

        def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
            if val:
                x, a1, base = data.x_val, a1_va, base_va
            elif idx is None:
                x, a1, base = data.x_train, a1_tr, base_tr
            else:
                x, a1, base = data.x_train[idx], a1_tr[idx], base_tr[idx]
            n1 = torch.relu(x @ w1n.T + b1n)
            n2 = torch.relu(torch.cat([a1, n1], dim=1) @ w2n.T + b2n)
            if self.hparams.cosine_scale is not None:
                return self._outputs(
                    torch.cat([base, n2], dim=1),
                    torch.cat([self.wo[:, :o2], won], dim=1),
                    self.bo,
                    x,
                    self.wx,
                )
            out = base @ self.wo[:, :o2].T + self.bo + n2 @ won.T
            return out + x @ self.wx.T if self.wx.shape[1] > 0 else out

        rep = self._fit(
            "dynamic-expansion",
            data,
            [w1n, b1n, w2n, b2n, won],
            forward,
            [(w1n, None), (w2n, None), (won, None)],
            gen,
        )
        with torch.no_grad():
            self.w1[o1:] = self._zero_small(w1n.detach(), torch.ones_like(w1n, dtype=torch.bool))
            self.b1[o1:] = b1n.detach()
            self.w2[o2:] = self._zero_small(w2n.detach(), torch.ones_like(w2n, dtype=torch.bool))
            self.b2[o2:] = b2n.detach()
            self.wo[:, o2:] = self._zero_small(won.detach(), torch.ones_like(won, dtype=torch.bool))
        return rep

    def prune_new_units(self, added: tuple[int, int], eps: float) -> tuple[int, int]:
        """Remove new units whose outgoing weights are all below ``eps`` (top layer first)."""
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

    # -- the shared optimisation loop ------------------------------------------------------
    def _fit(
        self,
        name: str,
        data: _TaskData,
        params: list[torch.Tensor],
        forward: Callable[[torch.Tensor | None, bool], torch.Tensor],
        l1_terms: Sequence[tuple[torch.Tensor, torch.Tensor | None]],
        gen: torch.Generator,
        *,
        extra_penalty: Callable[[], torch.Tensor] | None = None,
        grad_hook: Callable[[], None] | None = None,
        after_step: Callable[[], None] | None = None,
    ) -> PhaseReport:
        """Adam over mini-batches; L1 on ``l1_terms`` (weight, optional 0/1 mask) as configured.

        Stops after ``perfect_epochs_to_stop`` epochs at 100 % training accuracy, or (with
        ``val_patience``) when validation accuracy stalls, restoring the best epoch.
        """
        hp = self.hparams
        proximal = hp.l1_mode == "proximal"

        def penalty() -> torch.Tensor:
            total = torch.zeros(())
            if not proximal and hp.mu > 0:  # mu = 0 (fast preset): nothing to add or backprop
                for w, m in l1_terms:
                    total = total + hp.mu * (w.abs() if m is None else (w * m).abs()).sum()
            if extra_penalty is not None:
                total = total + extra_penalty()
            return total

        def shrink() -> None:
            # ISTA soft-threshold by lr * mu: exact zeros where the data does not hold a weight up.
            with torch.no_grad():
                step = hp.lr * hp.mu
                for w, m in l1_terms:
                    shrunk = torch.sign(w) * torch.clamp(w.abs() - step, min=0.0)
                    w.copy_(shrunk if m is None else torch.where(m.bool(), shrunk, w))

        t0 = time.perf_counter()
        opt = torch.optim.Adam(params, lr=hp.lr)
        n = len(data.y_train)
        perfect = 0
        best_val = -1.0
        best_state: list[torch.Tensor] | None = None
        since_best = 0
        epochs = 0
        train_acc = 0.0
        val_acc: float | None = None

        def step(idx: torch.Tensor) -> int:
            opt.zero_grad(set_to_none=True)
            out = forward(idx, False)
            loss = F.cross_entropy(out, data.y_train[idx]) + penalty()
            loss.backward()
            if grad_hook is not None:
                grad_hook()
            opt.step()
            if proximal and hp.mu > 0:
                shrink()
            if after_step is not None:
                after_step()
            return int((out.detach().argmax(dim=1) == data.y_train[idx]).sum())

        def validate() -> float:
            with torch.no_grad():
                return float((forward(None, True).argmax(dim=1) == data.y_val).float().mean())

        if hp.steps_per_phase is not None:
            # Fixed budget: the same work whatever the amount of task data; best-on-validation.
            budget = hp.steps_per_phase
            check = max(1, budget // 10)
            done = correct = seen = 0
            while done < budget:
                epochs += 1
                perm = torch.randperm(n, generator=gen)
                for start in range(0, n, hp.batch_size):
                    idx = perm[start : start + hp.batch_size]
                    correct += step(idx)
                    seen += len(idx)
                    done += 1
                    if done % check == 0 or done == budget:
                        val_acc = validate()
                        if val_acc >= best_val:  # ties: the later (longer trained) weights
                            best_val = val_acc
                            best_state = [p.detach().clone() for p in params]
                    if done >= budget:
                        break
            train_acc = correct / max(seen, 1)
        steps = 0
        for _epoch in range(0 if hp.steps_per_phase is not None else hp.max_epochs):
            if hp.max_steps is not None and steps >= hp.max_steps:
                break
            epochs += 1
            perm = torch.randperm(n, generator=gen)
            correct = seen = 0
            for start in range(0, n, hp.batch_size):
                if hp.max_steps is not None and steps >= hp.max_steps:
                    break
                idx = perm[start : start + hp.batch_size]
                correct += step(idx)
                seen += len(idx)
                steps += 1
            train_acc = correct / max(seen, 1)
            with torch.no_grad():
                val_acc = float((forward(None, True).argmax(dim=1) == data.y_val).float().mean())
            if hp.val_patience > 0:
                # Ties keep the later, longer-trained weights: a tiny validation split is at
                # 100 % after one step, and restoring that step left the head untrained.
                if val_acc >= best_val:
                    best_val, since_best = val_acc, 0
                    best_state = [p.detach().clone() for p in params]
                else:
                    since_best += 1
                    if since_best >= hp.val_patience:
                        break
            perfect = perfect + 1 if train_acc >= 1.0 else 0
            if perfect >= hp.perfect_epochs_to_stop:
                break
        if best_state is not None:
            with torch.no_grad():
                for p, b in zip(params, best_state, strict=True):
                    p.copy_(b)
            val_acc = best_val
        trained = sum(int(p.numel()) for p in params)
        return PhaseReport(name, epochs, time.perf_counter() - t0, train_acc, val_acc, trained)

    def _zero_small(self, w: torch.Tensor, trained: torch.Tensor) -> torch.Tensor:
        small = (w.abs() < self.hparams.zero_threshold) & trained
        return torch.where(small, torch.zeros_like(w), w)

    # ------------------------------------------------------------------ serialisation
    def to_bytes(self) -> bytes:
        """Safetensors bytes: six weight tensors, the W2 mask, and JSON metadata. No pickle."""
        meta = {
            "format": FORMAT_VERSION,
            "feature_dim": str(self.feature_dim),
            "categories": json.dumps(self.categories),
            "hparams": json.dumps(self.hparams.to_json()),
            "backbone_identity": self.backbone_identity,
            "tasks_learned": str(self.tasks_learned),
        }
        tensors = {
            "w1": self.w1.contiguous(),
            "b1": self.b1.contiguous(),
            "w2": self.w2.contiguous(),
            "b2": self.b2.contiguous(),
            "wo": self.wo.contiguous(),
            "bo": self.bo.contiguous(),
            "w2_mask": self.w2_mask.to(torch.uint8).contiguous(),
        }
        if self.wx.shape[1] > 0:
            tensors["wx"] = self.wx.contiguous()
        # One metadata key: safetensors stores metadata in a hash map, so several keys would come
        # out in a random order and the same head would not always give the same bytes (sha256).
        return bytes(st_save(tensors, metadata={"den3d": json.dumps(meta, sort_keys=True)}))

    @classmethod
    def from_bytes(cls, blob: bytes) -> DenHead:
        """Load and validate a head written by :meth:`to_bytes`; raise HeadFormatError if bad."""
        try:
            meta = _safetensors_metadata(blob)
            tensors = st_load(blob)
        except HeadFormatError:
            raise
        except Exception as exc:  # safetensors raises several unrelated types on garbage
            raise HeadFormatError(f"head blob is not a valid safetensors file: {exc}") from exc
        if meta.get("format") != FORMAT_VERSION:
            raise HeadFormatError(
                f"unsupported head format {meta.get('format')!r}; expected {FORMAT_VERSION}"
            )
        try:
            feature_dim = int(meta["feature_dim"])
            categories = json.loads(meta["categories"])
            hparams = DenHyperParams.from_json(json.loads(meta["hparams"]))
            tasks = int(meta.get("tasks_learned", "0"))
        except (KeyError, ValueError, TypeError) as exc:
            raise HeadFormatError(f"head metadata is incomplete or invalid: {exc}") from exc
        expected = {"w1", "b1", "w2", "b2", "wo", "bo", "w2_mask"}
        if hparams.input_skip:
            expected.add("wx")
        if set(tensors) != expected:
            raise HeadFormatError(f"head tensors {sorted(tensors)} != {sorted(expected)}")
        if not isinstance(categories, list) or not all(isinstance(c, str) for c in categories):
            raise HeadFormatError("head categories must be a list of strings")
        if len(set(categories)) != len(categories):
            raise HeadFormatError("head categories contain duplicates")
        w1, b1, w2, b2, wo, bo = (tensors[n] for n in ("w1", "b1", "w2", "b2", "wo", "bo"))
        mask = tensors["w2_mask"]
        h1, h2, c = w1.shape[0], w2.shape[0], len(categories)
        shapes_ok = (
            w1.shape == (h1, feature_dim)
            and b1.shape == (h1,)
            and w2.shape == (h2, h1)
            and b2.shape == (h2,)
            and wo.shape == (c, h2)
            and bo.shape == (c,)
            and mask.shape == (h2, h1)
            and (not hparams.input_skip or tensors["wx"].shape == (c, feature_dim))
        )
        if not shapes_ok:
            raise HeadFormatError("head tensor shapes are inconsistent with each other")
        for n in sorted(expected - {"w2_mask"}):
            t = tensors[n]
            if t.dtype != torch.float32 or not torch.isfinite(t).all():
                raise HeadFormatError(f"head tensor {n} is not finite float32")
        head = cls.__new__(cls)
        head.feature_dim = feature_dim
        head.hparams = hparams
        head.backbone_identity = meta.get("backbone_identity", "")
        head.categories = categories
        head.tasks_learned = tasks
        head.w1, head.b1, head.w2, head.b2, head.wo, head.bo = w1, b1, w2, b2, wo, bo
        head.w2_mask = mask.to(torch.bool)
        head.wx = tensors["wx"] if hparams.input_skip else torch.zeros((c, 0))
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
        return head


def _safetensors_metadata(blob: bytes) -> dict[str, str]:
    """Read the ``__metadata__`` of a safetensors buffer (the header is 8-byte length + JSON)."""
    if len(blob) < 8:
        raise HeadFormatError("head blob is truncated")
    (n,) = struct.unpack("<Q", blob[:8])
    if n <= 0 or 8 + n > len(blob):
        raise HeadFormatError("head blob header length is invalid")
    try:
        header = json.loads(blob[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HeadFormatError(f"head blob header is not JSON: {exc}") from exc
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or "den3d" not in meta:
        raise HeadFormatError("head blob has no den3d metadata")
    try:
        inner = json.loads(meta["den3d"])
    except (TypeError, json.JSONDecodeError) as exc:
        raise HeadFormatError(f"head metadata is not JSON: {exc}") from exc
    if not isinstance(inner, dict):
        raise HeadFormatError("head metadata is not a JSON object")
    return {str(k): str(v) for k, v in inner.items()}
