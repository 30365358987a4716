"""The head's hyper-parameters (:class:`DenHyperParams`, with the ``paper`` and ``fast`` presets)
and the rule every category name obeys."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

from models.errors import LearningError
from models.limits import MAX_CATEGORY_NAME

InputNorm = Literal["none", "l2"]
L1Mode = Literal["penalty", "proximal"]
ValRows = Literal["redrawn", "fixed"]
OutputSkipRows = Literal["all", "targets"]
AdamKernel = Literal["foreach", "fused"]
Analytic = Literal["none", "ridge", "lda"]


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
    replay_categories: int | None = None
    """None: every task replays (and trains the output rows of) every old category, as the
    paper. An int ``K``: once the head knows more than ``K`` old categories, a task works on a
    sub-head of the task's categories plus ``K`` old ones (the ``K/2`` whose skip rows lie
    nearest the task's new class means, the confusable ones, and ``K/2`` drawn at random): only
    those are replayed and only their output rows train, the hidden layers are shared and
    written back, and every other category keeps its output rows bitwise. A task's cost then
    stops growing with the categories (toward 1,000 categories). Not in the paper."""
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
    category, so an epoch budget makes a task's cost grow linearly with the categories; a step
    budget makes it flat (not in the paper; docs/den.md)."""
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
    val_rows: ValRows = "redrawn"
    """'redrawn' (reference code): every task draws its validation rows afresh from the task's
    rows, replayed ones included, so rows an earlier task trained on validate later tasks and
    the ``tau`` trigger is close to training accuracy. 'fixed': a row is a validation row for
    the life of the head when a keyed hash of its bytes falls below ``val_fraction``
    (:func:`models.den.tasks.split_task`), so it is never trained on and every task validates
    each category on the same unseen rows (not in the paper)."""
    select_mass: float | None = None
    """None: Algorithm 2 as written, every unit reached over a non-zero weight is selected.
    A float ``q`` in (0, 1]: breadth-first as before, but each layer keeps only the fewest
    units that carry ``q`` of the absolute weight mass into the layer above (the task's output
    rows for h2, the selected h2 rows for h1). Without L1 every weight is non-zero and
    Algorithm 2 selects every unit; this is the magnitude form of its sparsity (not in the
    paper)."""
    selective: bool = True
    """False: selective retraining trains every hidden unit instead of Algorithm 2's selection
    (the ``den-no-selection`` ablation; the drift penalty still applies)."""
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
    information the backbone features hold (docs/den.md). Not in the paper; the skip weights
    are not L1-penalised; selective retraining trains only the task's own rows of them, the
    output-layer phase every row or the same rows (``output_skip_rows``)."""
    output_skip_rows: OutputSkipRows = "all"
    """With ``input_skip`` in cosine mode, which skip rows the output-layer phase (Eq. 2)
    trains: 'all' (every category's, as the first heads of this preset did), or
    'targets' (only the task's new and refined categories'; the other rows' cosines are fixed
    for the phase, as in selective retraining), so the phase's cost does not grow with every
    category learned (learning stays flat). Not in the paper."""
    adam: AdamKernel = "foreach"
    """PyTorch's Adam update: 'foreach' (the multi-tensor loop) or 'fused' (one pass per
    tensor; the same update rounded differently, and less time per task: docs/den.md). Heads
    learned with either are different bytes."""
    analytic: Analytic = "none"
    """'none': the served score is the DEN network's alone (paper). 'ridge' or 'lda': the head
    also keeps streaming statistics of every row it is taught (a Gram matrix of the
    unit-length features and one sum per category, :mod:`models.den.analytic`), and the served
    score adds ``cosine_scale * analytic_weight`` times that rule's scores to the network's
    (ridge regression, or shrunk linear discriminant analysis).
    The network is learned as before, and its own validation accuracy (without the ridge
    term) decides expansion, so expansion reads the capacity of the hidden layers (not in the
    paper; docs/den.md)."""
    ridge_lambda: float = 1.0
    """Ridge coefficient of the analytic term on unit-length rows (large: a class-mean rule)."""
    lda_shrinkage: float = 0.1
    """``a`` of the 'lda' rule: the shared covariance plus ``a`` times its mean variance."""
    analytic_weight: float = 1.0
    """Weight of the analytic scores against the network's scaled cosines in the served score."""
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
        if self.val_rows not in ("redrawn", "fixed"):
            raise ValueError("val_rows must be 'redrawn' or 'fixed'")
        if self.output_skip_rows not in ("all", "targets"):
            raise ValueError("output_skip_rows must be 'all' or 'targets'")
        if self.adam not in ("foreach", "fused"):
            raise ValueError("adam must be 'foreach' or 'fused'")
        if self.replay_categories is not None and self.replay_categories < 2:
            raise ValueError("replay_categories must be >= 2 or None")
        if self.select_mass is not None and not 0.0 < self.select_mass <= 1.0:
            raise ValueError("select_mass must be in (0, 1] or None")
        if self.analytic not in ("none", "ridge", "lda"):
            raise ValueError("analytic must be 'none', 'ridge' or 'lda'")
        if self.ridge_lambda <= 0 or self.lda_shrinkage <= 0 or self.analytic_weight < 0:
            raise ValueError("ridge_lambda and lda_shrinkage must be > 0 and analytic_weight >= 0")
        if self.analytic != "none" and self.cosine_scale is None:
            raise ValueError(f"analytic={self.analytic!r} needs cosine outputs (cosine_scale)")

    @property
    def analytic_lambda(self) -> float:
        """The coefficient of the analytic rule: ``ridge_lambda`` or ``lda_shrinkage``."""
        return self.lda_shrinkage if self.analytic == "lda" else self.ridge_lambda

    @property
    def analytic_rule(self) -> Literal["ridge", "lda"]:
        """The rule of the analytic term (``'ridge'`` when ``analytic`` is ``'none'``)."""
        return "lda" if self.analytic == "lda" else "ridge"

    @classmethod
    def paper(cls, **overrides: Any) -> DenHyperParams:
        """The faithful configuration (reference hyper-parameters), with one flaw of the
        reference code removed: expansion is decided on fixed validation rows that no task
        trains on (``val_rows='fixed'``), not on rows redrawn from the replayed ones."""
        return cls(**{"val_rows": "fixed", **overrides})

    @classmethod
    def fast(cls, **overrides: Any) -> DenHyperParams:
        """Service/evaluation defaults: the same method, with a bounded cost per task.

        Why each value (the measurements behind them are in docs/den.md):

        * ``mu=0`` (no L1): with Adam, ``mu * |w|`` moves every weight whose data gradient is
          small by a full learning-rate step towards zero, whatever ``mu`` is (Adam normalises
          the step); over many tasks that erases what old categories relied on. Without L1 the
          sub-network selection of Algorithm 2 covers (nearly) every unit, so selective
          retraining retrains the whole head under the drift penalty; ``den-paper``
          (:meth:`paper`) keeps the reference L1.
        * ``input_skip`` and ``cosine_scale=24``: the head starts every new category as a
          nearest class mean on the backbone features, and old and new categories score on
          one scale.
        * ``val_fraction=0.1``: with a dozen triplets per category, 20 % held out is 2-3 fewer
          training examples per category.
        * ``val_rows='fixed'``: each category validates on the same never-trained rows in every
          task, so the ``tau`` trigger and the best-weights check see unseen rows; chosen on
          validation runs (synthetic40: 91.2 % against 89.0 % with redrawn rows, 3 orders,
          docs/evaluation/ablation.md), and with it expansion fires where it did not.
        * ``steps_per_phase=100`` makes a task's cost flat where the epoch budget grew with the
          rehearsed set.
        * ``lam=0.01``: the reference drift coefficient (0.7 on a sum of squares over every
          selected weight) froze the sub-network; without any drift, 100 steps on a small task
          overfit.
        * ``output_skip_rows='targets'`` and ``adam='fused'``: the output-layer
          phase trains the skip rows of the task's categories only (every row trained at
          every step made the phase grow with the categories: 0.11 s at 10, 0.47 s at 100),
          and Adam's fused kernel takes about a fifth off a task; learning is then flat
          chosen on validation rows (docs/evaluation/ablation.md).
        * ``analytic='lda'``, ``lda_shrinkage=0.1``, ``analytic_weight=16``: the served score
          adds exact streaming shrunk LDA on the features to the network's; the best mean of
          the validation screen (docs/den.md: synthetic40, synthetic families with 90
          instances and one-triplet COIL-100, 3 orders each; every rule and weight there within
          a few rows of each other); smaller weights let the network pull the sum below the
          term alone. With one row per category it is the cosine class-mean rule.
        * hidden 256/128 starts at 384 units instead of 1,280; the rehearsal cap bounds the
          replayed set; normalised inputs make one learning rate fit every backbone; cosine
          outputs with imprinted new weights remove the bias towards the newest category.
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
            "val_rows": "fixed",
            "input_norm": "l2",
            "cosine_scale": 24.0,
            "input_skip": True,
            "output_skip_rows": "targets",
            "adam": "fused",
            "analytic": "lda",
            "ridge_lambda": 0.3,
            "lda_shrinkage": 0.1,
            "analytic_weight": 16.0,
        }
        base.update(overrides)
        return cls(**base)

    def following(self, current: DenHyperParams) -> DenHyperParams:
        """These values with ``current``'s :data:`PROCEDURE_FIELDS` when they differ from
        ``current`` in those (and ``replay_categories``, a deployment setting) only: a head
        stored under an older release of today's preset learns its next task with today's
        kernels. A head of another preset, seed or shape keeps all of its own values."""
        kernels = {name: getattr(current, name) for name in PROCEDURE_FIELDS}
        # The analytic term sits beside the network whatever its shape: a cosine head takes
        # today's (its statistics are built from the stored rows at its next task).
        cosine = self.cosine_scale is not None and current.cosine_scale is not None
        analytic = {name: getattr(current, name) for name in ANALYTIC_FIELDS} if cosine else {}
        same = replace(self, replay_categories=current.replay_categories, **kernels, **analytic)
        own = replace(self, **kernels) if same == current else self
        if all(getattr(own, name) == value for name, value in analytic.items()):
            return own
        return replace(own, **analytic)

    def to_json(self) -> dict[str, Any]:
        """Every field, except those added after the first head format while they hold their
        default: a head that does not use them is written to the same bytes as before."""
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        for name, default in _LATER_FIELDS.items():
            if d[name] == default:
                del d[name]
        return d

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> DenHyperParams:
        known = {f.name for f in fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in known}
        if "hidden" in kwargs:
            kwargs["hidden"] = tuple(int(x) for x in kwargs["hidden"])
        return cls(**kwargs)


_LATER_FIELDS: dict[str, Any] = {
    "val_rows": "redrawn",
    "select_mass": None,
    "selective": True,
    "replay_categories": None,
    "output_skip_rows": "all",
    "adam": "foreach",
    "analytic": "none",
    "ridge_lambda": 1.0,
    "lda_shrinkage": 0.1,
    "analytic_weight": 1.0,
}
"""Fields added after the first heads of format v1, with the default an older head reads as."""

PROCEDURE_FIELDS = ("output_skip_rows", "adam")
"""Fields that change how fast a head learns, not what it is or what it may learn: the
validation runs behind them found no accuracy difference (docs/evaluation/ablation.md), so
:meth:`DenHyperParams.following` lets a stored head of the same preset take today's values."""


ANALYTIC_FIELDS = ("analytic", "ridge_lambda", "lda_shrinkage", "analytic_weight")
"""The analytic output term's fields, which a stored cosine head takes from today's preset
(:meth:`DenHyperParams.following`)."""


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
