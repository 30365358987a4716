"""Open-set evaluation: does a version notice the objects it was never taught?

``den3d evaluate --open-set`` runs the usual protocol (:mod:`models.evaluation.protocol`) and,
after every task that leaves some category of the order untaught, an :class:`OpenSetProbe`:

* **known** rows: the test rows of the categories taught so far (new views or new instances of
  them; never seen by any learner nor by any calibration);
* **unknown** rows: the test rows of every category of the order not taught yet.

Scores, higher = more novel, each fitted only on the *training* rows of the taught categories:

* ``served``: what den3d serves, :class:`models.novelty.NoveltyModel` with the service's
  parameters (``knn`` over a bank of ``bank_per_category`` rows, threshold calibrated to
  ``target_rate``), fitted as the worker fits it;
* ``ncm``: the same model with ``kind="ncm"`` (1 - cosine to the nearest class mean), calibrated
  the same way;
* ``knn-all``: 1 - cosine to the nearest of *all* training rows (no bank cap; a ceiling for
  ``served``, which keeps at most ``bank_per_category``);
* ``mahalanobis``: the smallest Mahalanobis distance to a class mean under one shared,
  Ledoit-Wolf-shrunk covariance of the L2-normalised features (Lee et al., NeurIPS 2018);
* ``msp (M)`` / ``energy (M)``: 1 - the largest softmax probability, and ``-logsumexp`` of the
  logits (Liu et al., NeurIPS 2020), of method ``M``'s head (``den``: the head den3d serves)
  after the task, for methods that have logits.

Per task: AUROC (unknown rows as positives), FPR at 95 % TPR (the share of unknown rows called
known by the threshold that keeps 95 % of the known rows known) and, for the calibrated scores,
the realised false-unknown rate (known rows called unknown by the version's own threshold)
against its target, and the ask rate on new objects (unknown rows called unknown). Per order
these are averaged over its tasks; the report gives mean, sample std and 95 % t-interval over
orders, and the per-order paired AUROC difference of ``served`` against every other score.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from models.evaluation.metrics import mean_curve, mean_std, t_interval
from models.novelty import NoveltyModel, NoveltyParams

CALIBRATED_SCORES = ("served", "ncm")
FEATURE_SCORES = ("served", "ncm", "knn-all", "mahalanobis")
HEAD_SCORES = ("msp", "energy")
TPR = 0.95
"""The known-row acceptance rate FPR is read at (FPR at 95 % TPR)."""


class HasLogits(Protocol):
    def logits(self, x: np.ndarray) -> np.ndarray: ...


# ----------------------------------------------------------------------------- statistics
def auroc(known: NDArray[np.floating], unknown: NDArray[np.floating]) -> float:
    """P(score of an unknown row > score of a known row), ties counted half (Mann-Whitney)."""
    known, unknown = np.asarray(known, np.float64), np.asarray(unknown, np.float64)
    if len(known) == 0 or len(unknown) == 0:
        return float("nan")
    scores = np.concatenate([known, unknown])
    order = np.argsort(scores, kind="mergesort")
    _, inverse, counts = np.unique(scores[order], return_inverse=True, return_counts=True)
    average_rank = np.cumsum(counts) - (counts - 1) / 2.0  # 1-based mean rank of each tie run
    ranks = np.empty(len(scores))
    ranks[order] = average_rank[inverse]
    n_pos, n_neg = len(unknown), len(known)
    return float((ranks[n_neg:].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def fpr_at_tpr(
    known: NDArray[np.floating], unknown: NDArray[np.floating], tpr: float = TPR
) -> float:
    """Share of unknown rows at or below the smallest threshold that keeps ``tpr`` of the known
    rows known (score <= threshold)."""
    if len(known) == 0 or len(unknown) == 0:
        return float("nan")
    threshold = float(np.quantile(np.asarray(known, np.float64), tpr, method="higher"))
    return float((np.asarray(unknown, np.float64) <= threshold).mean())


def ledoit_wolf(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Ledoit-Wolf (2004) shrunk covariance of the rows of ``x`` (already centred): ``(1 - s)
    S + s mu I`` with the shrinkage ``s`` that minimises the expected Frobenius loss; returns
    (covariance, s). The estimator scikit-learn's ``ledoit_wolf`` implements."""
    n, d = x.shape
    s = x.T @ x / n
    mu = float(np.trace(s)) / d
    x2 = x * x
    beta_ = float(((x2.T @ x2) / n - s * s).sum()) / n
    delta = float(((s - mu * np.eye(d)) ** 2).sum())
    beta = min(beta_, delta)
    shrink = 0.0 if delta == 0 else beta / delta
    return (1.0 - shrink) * s + shrink * mu * np.eye(d), shrink


def _l2(x: NDArray[np.floating]) -> NDArray[np.float64]:
    x = np.asarray(x, np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def mahalanobis_scores(
    train: Mapping[str, NDArray[np.floating]], x: NDArray[np.floating]
) -> NDArray[np.float64] | None:
    """Smallest squared Mahalanobis distance of each row of ``x`` to a class mean, under the
    shared Ledoit-Wolf covariance of the class-centred L2-normalised training rows; None when
    no category has two rows (one-shot teaching: no within-category spread to estimate)."""
    rows = {c: _l2(r) for c, r in train.items()}
    if all(len(r) < 2 for r in rows.values()):
        return None
    means = np.stack([r.mean(axis=0) for r in rows.values()])
    centred = np.concatenate([r - m for r, m in zip(rows.values(), means, strict=True)])
    cov, _ = ledoit_wolf(centred)
    precision = np.linalg.inv(cov)
    q = _l2(x)
    qp = q @ precision
    d2 = (
        (qp * q).sum(axis=1)[:, None]
        - 2.0 * qp @ means.T
        + ((means @ precision) * means).sum(axis=1)[None, :]
    )
    return np.asarray(d2.min(axis=1), dtype=np.float64)


def head_scores(logits: NDArray[np.floating]) -> dict[str, NDArray[np.float64]]:
    """``msp``: 1 - max softmax; ``energy``: -logsumexp (temperature 1)."""
    z = np.asarray(logits, np.float64)
    top = z.max(axis=1, keepdims=True)
    lse = top[:, 0] + np.log(np.exp(z - top).sum(axis=1))
    return {"msp": 1.0 - np.exp(top[:, 0] - lse), "energy": -lse}


# ----------------------------------------------------------------------------- the probe
@dataclass
class OpenSetTask:
    """What one task measured."""

    taught: int
    known_rows: int
    unknown_rows: int
    auroc: dict[str, float] = field(default_factory=dict)
    fpr95: dict[str, float] = field(default_factory=dict)
    false_unknown: dict[str, float] = field(default_factory=dict)
    """Known rows called unknown by the score's calibrated threshold (calibrated scores)."""
    flagged: dict[str, float] = field(default_factory=dict)
    """Unknown rows called unknown by that threshold: how often the robot asks on new objects."""
    threshold: dict[str, float] = field(default_factory=dict)
    calibrated: dict[str, bool] = field(default_factory=dict)


class OpenSetProbe:
    """Called by :func:`models.evaluation.protocol.run_trial` after each task."""

    def __init__(self, params: NoveltyParams | None = None, seed: int = 0) -> None:
        self.params = params or NoveltyParams()
        self.seed = seed

    def __call__(
        self,
        taught_train: Mapping[str, NDArray[np.floating]],
        known_test: Mapping[str, NDArray[np.floating]],
        unknown_test: Mapping[str, NDArray[np.floating]],
        method: object,
    ) -> OpenSetTask:
        known = np.concatenate([np.asarray(v, np.float32) for v in known_test.values()])
        unknown = np.concatenate([np.asarray(v, np.float32) for v in unknown_test.values()])
        task = OpenSetTask(len(taught_train), len(known), len(unknown))
        scores: dict[str, tuple[NDArray[np.floating], NDArray[np.floating]]] = {}
        for name, kind in (("served", self.params.kind), ("ncm", "ncm")):
            params = NoveltyParams(
                kind=kind,
                target_rate=self.params.target_rate,
                bank_per_category=self.params.bank_per_category,
                fallback_threshold=self.params.fallback_threshold,
                calibration=self.params.calibration,
            )
            model = NoveltyModel.fit(taught_train, params, seed=self.seed)
            k, u = model.score(known), model.score(unknown)
            scores[name] = (k, u)
            task.false_unknown[name] = float((k > model.threshold).mean())
            task.flagged[name] = float((u > model.threshold).mean())
            task.threshold[name] = model.threshold
            task.calibrated[name] = model.calibration.calibrated
        # The served mechanism with a bank that holds every training row (only ranked: AUROC, FPR).
        largest = max(len(v) for v in taught_train.values())
        everything = NoveltyModel.fit(
            taught_train, replace(self.params, kind="knn", bank_per_category=largest)
        )
        scores["knn-all"] = (everything.score(known), everything.score(unknown))
        k_maha = mahalanobis_scores(taught_train, known)
        u_maha = mahalanobis_scores(taught_train, unknown)
        if k_maha is not None and u_maha is not None:
            scores["mahalanobis"] = (k_maha, u_maha)
        logits = getattr(method, "logits", None)
        if callable(logits):
            k_head, u_head = head_scores(logits(known)), head_scores(logits(unknown))
            for name in HEAD_SCORES:
                scores[name] = (k_head[name], u_head[name])
        for name, (k, u) in scores.items():
            task.auroc[name] = auroc(k, u)
            task.fpr95[name] = fpr_at_tpr(k, u)
        return task


# ----------------------------------------------------------------------------- aggregation
def _per_order(trials: Sequence[Sequence[OpenSetTask]], attr: str, name: str) -> list[float]:
    out = []
    for tasks in trials:
        values = [getattr(t, attr).get(name) for t in tasks]
        finite = [v for v in values if v is not None and math.isfinite(v)]
        out.append(float(np.mean(finite)) if finite else float("nan"))
    return out


def _curve(trials: Sequence[Sequence[OpenSetTask]], attr: str, name: str) -> list[float]:
    curves = [[getattr(t, attr).get(name, float("nan")) for t in tasks] for tasks in trials]
    return mean_curve(curves)


def _stats(values: Sequence[float]) -> dict[str, Any]:
    mean, std = mean_std(values)
    return {"mean": mean, "std": std, "ci95": list(t_interval(values)), "per_order": list(values)}


def summarise_open_set(
    method: str, trials: Sequence[Sequence[OpenSetTask]], params: NoveltyParams
) -> dict[str, Any]:
    """The ``open_set`` block of one method in report.json."""
    if not trials or not trials[0]:
        return {}
    names: list[str] = []
    for tasks in trials:  # every score any task measured, in first-seen order
        for t in tasks:
            names += [n for n in t.auroc if n not in names]
    scores: dict[str, Any] = {}
    served_auroc = _per_order(trials, "auroc", "served")
    for name in names:
        auc = _per_order(trials, "auroc", name)
        block: dict[str, Any] = {
            "auroc": _stats(auc),
            "fpr95": _stats(_per_order(trials, "fpr95", name)),
            "auroc_per_task": _curve(trials, "auroc", name),
            "fpr95_per_task": _curve(trials, "fpr95", name),
        }
        if name != "served":
            block["served_minus"] = _stats([a - b for a, b in zip(served_auroc, auc, strict=True)])
        if name in CALIBRATED_SCORES:
            fu = _per_order(trials, "false_unknown", name)
            block["false_unknown"] = _stats(fu)
            block["flagged"] = _stats(_per_order(trials, "flagged", name))
            block["false_unknown_per_task"] = _curve(trials, "false_unknown", name)
            block["flagged_per_task"] = _curve(trials, "flagged", name)
            tasks = [t for ts in trials for t in ts]
            block["tasks_over_target_plus_3"] = float(
                np.mean([t.false_unknown[name] > params.target_rate + 0.03 for t in tasks])
            )
            block["calibrated_share"] = float(np.mean([t.calibrated[name] for t in tasks]))
        label = f"{name} ({method})" if name in HEAD_SCORES else name
        scores[label] = block
    return {
        "params": {
            "kind": params.kind,
            "target_rate": params.target_rate,
            "bank_per_category": params.bank_per_category,
            "calibration": params.calibration,
        },
        "orders": len(trials),
        "tasks_per_order": len(trials[0]),
        "taught_per_task": [t.taught for t in trials[0]],
        "known_rows_per_task": [t.known_rows for t in trials[0]],
        "unknown_rows_per_task": [t.unknown_rows for t in trials[0]],
        "scores": scores,
    }


def merged_scores(report: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(feature-space scores from the first method with an open-set block, head scores of every
    method): the feature scores do not depend on the method, so they are reported once."""
    features: dict[str, Any] = {}
    heads: dict[str, Any] = {}
    first: dict[str, Any] = {}
    for m in report.get("methods", {}).values():
        block = m.get("open_set") or {}
        if not block:
            continue
        if not first:
            first = block
            features = {k: v for k, v in block["scores"].items() if k in FEATURE_SCORES}
        heads.update({k: v for k, v in block["scores"].items() if k not in FEATURE_SCORES})
    return first, {**features, **heads}


def _pct(v: float | None, digits: int = 1) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.{digits}f}"


def _ci(block: Mapping[str, Any] | None, digits: int = 1) -> str:
    if not block:
        return "-"
    lo, hi = block.get("ci95") or (None, None)
    if lo is None or hi is None:
        return "-"
    return f"[{_pct(lo, digits)}, {_pct(hi, digits)}]"


def _mean_std(block: Mapping[str, Any] | None, digits: int = 1) -> str:
    if not block:
        return "-"
    std = block.get("std")
    tail = f" ± {_pct(std, digits)}" if std is not None and math.isfinite(std) else ""
    return f"{_pct(block.get('mean'), digits)}{tail}"


def open_set_table(report: Mapping[str, Any]) -> str:
    """Markdown: one row per score; empty when the report has no open-set block."""
    first, scores = merged_scores(report)
    if not scores:
        return ""
    target = first["params"]["target_rate"]
    lines = [
        f"| score | orders | AUROC % | AUROC 95 % CI | served - score, AUROC points (95 % CI) "
        f"| FPR at 95 % TPR % | false unknown % (target {_pct(target)}) "
        f"| tasks with false unknown > target + 3 | unknown objects flagged % |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, s in scores.items():
        diff = s.get("served_minus")
        diff_text = (
            "-"
            if not diff
            else f"{100 * diff['mean']:+.2f} {_ci(diff, 2)}"
            if diff.get("mean") is not None and math.isfinite(diff["mean"])
            else "-"
        )
        over = s.get("tasks_over_target_plus_3")
        lines.append(
            f"| {name} | {first['orders']} | {_mean_std(s['auroc'], 2)} | {_ci(s['auroc'], 2)} "
            f"| {diff_text} | {_mean_std(s['fpr95'])} | {_mean_std(s.get('false_unknown'))} "
            f"| {'-' if over is None else f'{100 * over:.0f} %'} "
            f"| {_mean_std(s.get('flagged'))} |"
        )
    return "\n".join(lines) + "\n"


def open_set_at_sizes(report: Mapping[str, Any], sizes: Sequence[int] = (2, 5, 10, 25, 50)) -> str:
    """Markdown: served's AUROC, false-unknown and flagged rates after 2, 5, 10... categories."""
    first, scores = merged_scores(report)
    served = scores.get("served")
    if not served:
        return ""
    taught = first["taught_per_task"]
    cols = [n for n in sizes if n in taught]
    if taught and taught[-1] not in cols:
        cols.append(taught[-1])
    head = "| served, after N taught | " + " | ".join(str(n) for n in cols) + " |"
    lines = [head, "| --- |" + " --- |" * len(cols)]
    for label, key in (
        ("AUROC %", "auroc_per_task"),
        ("false unknown %", "false_unknown_per_task"),
        ("unknown objects flagged %", "flagged_per_task"),
    ):
        curve = served[key]
        lines.append(
            f"| {label} | " + " | ".join(_pct(curve[taught.index(n)]) for n in cols) + " |"
        )
    return "\n".join(lines) + "\n"


def _percent(curve: Sequence[float | None]) -> list[float]:
    return [float("nan") if v is None else 100.0 * v for v in curve]


def write_open_set_plots(report: Mapping[str, Any], out: Any) -> list[str]:
    """open_set_auroc.png (AUROC per task, every score) and ask_rate.png (served and ncm:
    false-unknown and flagged rates per task against the target)."""
    first, scores = merged_scores(report)
    if not scores:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taught = first["taught_per_task"]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, s in scores.items():
        ax.plot(taught, _percent(s["auroc_per_task"]), label=name, lw=1.3)
    ax.set_xlabel("categories taught")
    ax.set_ylabel("AUROC, untaught vs taught (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "open_set_auroc.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    target = 100 * first["params"]["target_rate"]
    ax.axhline(target, color="grey", ls="--", lw=1, label=f"target {target:.0f} %")
    for name in CALIBRATED_SCORES:
        s = scores.get(name)
        if not s:
            continue
        (line,) = ax.plot(
            taught,
            _percent(s["false_unknown_per_task"]),
            lw=1.4,
            label=f"{name}: taught objects called unknown",
        )
        ax.plot(
            taught,
            _percent(s["flagged_per_task"]),
            lw=1.4,
            ls=":",
            color=line.get_color(),
            label=f"{name}: untaught objects flagged (ask)",
        )
    ax.set_xlabel("categories taught")
    ax.set_ylabel("ask rate (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "ask_rate.png", dpi=110)
    plt.close(fig)
    return ["open_set_auroc.png", "ask_rate.png"]


__all__ = [
    "OpenSetProbe",
    "OpenSetTask",
    "auroc",
    "fpr_at_tpr",
    "head_scores",
    "ledoit_wolf",
    "mahalanobis_scores",
    "open_set_at_sizes",
    "open_set_table",
    "summarise_open_set",
    "write_open_set_plots",
]
