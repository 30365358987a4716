"""Open-ended metrics over one trial's accuracy matrix, and their mean/std over trials.

Notation (``shared/docs/method.md``): tasks ``i = 0..T-1``; categories in the order they were
introduced; ``R[i][j]`` = test accuracy on category ``j`` after task ``i`` (NaN while ``j`` is
unseen); ``task_of[j]`` = the task that introduced ``j``; ``acc[i]`` = accuracy on the test
examples of every category seen after task ``i``.

* GCA = ``acc[T-1]``; APA = mean of ``acc`` over the T tasks (the true mean);
* APA (paper variant) = ``sum(acc) / (T + 1)``: the published number divides the sum of T (39)
  per-task accuracies by the number of categories (40). Reported only so results compare, and
  labelled as such;
* forgetting (Chaudhry 2018) = mean over categories introduced before the last task of
  ``max_{task_of[j] <= i < T-1} R[i][j] - R[T-1][j]``;
* BWT (Lopez-Paz 2017) = mean over the same categories of ``R[T-1][j] - R[task_of[j]][j]``;
* old / new accuracy after task i: on the categories known before task i / introduced by it.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrialMetrics:
    gca: float
    apa: float
    apa_paper: float
    alc: int
    forgetting: float
    bwt: float
    old_accuracy: list[float]
    new_accuracy: list[float]


def _nanmean(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def apa_true(acc: Sequence[float]) -> float:
    """Mean accuracy over the tasks."""
    return float(np.mean(acc))


def apa_paper(acc: Sequence[float]) -> float:
    """The paper's APA: sum over T tasks divided by T + 1 (the number of categories)."""
    return float(np.sum(acc) / (len(acc) + 1))


def forgetting(r: np.ndarray, task_of: Sequence[int]) -> float:
    """Average forgetting (Chaudhry et al. 2018); NaN with a single task."""
    t = r.shape[0]
    vals = [
        float(np.max(r[task_of[j] : t - 1, j]) - r[t - 1, j])
        for j in range(r.shape[1])
        if task_of[j] < t - 1
    ]
    return _nanmean(vals)


def backward_transfer(r: np.ndarray, task_of: Sequence[int]) -> float:
    """BWT (Lopez-Paz & Ranzato 2017): final minus just-learned accuracy, old categories."""
    t = r.shape[0]
    vals = [float(r[t - 1, j] - r[task_of[j], j]) for j in range(r.shape[1]) if task_of[j] < t - 1]
    return _nanmean(vals)


def old_new_accuracy(
    r: np.ndarray, task_of: Sequence[int], test_counts: Sequence[int]
) -> tuple[list[float], list[float]]:
    """Per task: test accuracy on old categories (NaN at task 0) and on the new ones."""
    olds: list[float] = []
    news: list[float] = []
    w = np.asarray(test_counts, dtype=float)
    for i in range(r.shape[0]):
        old = [j for j in range(r.shape[1]) if task_of[j] < i]
        new = [j for j in range(r.shape[1]) if task_of[j] == i]
        for group, out in ((old, olds), (new, news)):
            if group:
                out.append(float(np.sum(r[i, group] * w[group]) / np.sum(w[group])))
            else:
                out.append(float("nan"))
    return olds, news


def trial_metrics(
    r: np.ndarray, acc: Sequence[float], task_of: Sequence[int], test_counts: Sequence[int]
) -> TrialMetrics:
    """All per-trial metrics from the accuracy matrix and the per-task overall accuracy."""
    olds, news = old_new_accuracy(r, task_of, test_counts)
    return TrialMetrics(
        gca=float(acc[-1]),
        apa=apa_true(acc),
        apa_paper=apa_paper(acc),
        alc=int(r.shape[1]),
        forgetting=forgetting(r, task_of),
        bwt=backward_transfer(r, task_of),
        old_accuracy=olds,
        new_accuracy=news,
    )


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and not math.isnan(float(v))]


def mean_std(values: Sequence[float | None]) -> tuple[float, float]:
    """Mean and *sample* std (ddof=1), ignoring NaN; the std is NaN for fewer than two values
    (one order says nothing about the spread over orders), both NaN when nothing is finite."""
    finite = _finite(values)
    if not finite:
        return float("nan"), float("nan")
    std = float(np.std(finite, ddof=1)) if len(finite) > 1 else float("nan")
    return float(np.mean(finite)), std


# Two-sided 95 % quantiles of Student's t, t_{0.975, df}, df = 1..30 (standard tables).
_T975 = (
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
)


def t_quantile_975(df: int) -> float:
    """t_{0.975, df}; beyond 30 degrees of freedom 2.0 (the exact value is 1.96-2.04)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    return _T975[df - 1] if df <= len(_T975) else 2.0


def t_interval(values: Sequence[float | None]) -> tuple[float, float]:
    """95 % t-interval of the mean, ``mean +- t_{0.975, n-1} * s / sqrt(n)``; NaN for n < 2."""
    finite = _finite(values)
    if len(finite) < 2:
        return float("nan"), float("nan")
    mean, std = mean_std(finite)
    half = t_quantile_975(len(finite) - 1) * std / math.sqrt(len(finite))
    return mean - half, mean + half


def mean_curve(curves: Sequence[Sequence[float]]) -> list[float]:
    """Element-wise mean of equally long per-task lists, ignoring NaN."""
    if not curves:
        return []
    arr = np.asarray(curves, dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns give NaN, on purpose
        out = np.nanmean(arr, axis=0)
    return [float(v) for v in out]
