"""Metrics on a hand-made accuracy matrix (exact values)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.evaluation.metrics import (
    apa_paper,
    apa_true,
    backward_transfer,
    forgetting,
    mean_curve,
    mean_std,
    old_new_accuracy,
    t_interval,
    t_quantile_975,
    trial_metrics,
)

NAN = float("nan")
# Tasks: 0 teaches A, B; 1 teaches C; 2 teaches D. Equal test counts.
R = np.array(
    [
        [0.8, 0.6, NAN, NAN],
        [0.7, 0.5, 0.9, NAN],
        [0.4, 0.6, 0.8, 0.6],
    ]
)
TASK_OF = [0, 0, 1, 2]
ACC = [0.7, 0.7, 0.6]
COUNTS = [10, 10, 10, 10]


def test_gca_and_both_apas() -> None:
    m = trial_metrics(R, ACC, TASK_OF, COUNTS)
    assert m.gca == pytest.approx(0.6)
    assert m.apa == pytest.approx(2.0 / 3.0)  # the true mean over 3 tasks
    assert m.apa_paper == pytest.approx(2.0 / 4.0)  # the paper divides by T + 1
    assert apa_true(ACC) == pytest.approx(2.0 / 3.0)
    assert apa_paper([0.9] * 39) == pytest.approx(0.9 * 39 / 40)
    assert m.alc == 4


def test_forgetting_and_bwt() -> None:
    # A: best 0.8 -> 0.4; B: best 0.6 -> 0.6; C: best 0.9 -> 0.8. D is the last task's.
    assert forgetting(R, TASK_OF) == pytest.approx((0.4 + 0.0 + 0.1) / 3)
    # BWT: final minus just-learned: A 0.4-0.8, B 0.6-0.6, C 0.8-0.9.
    assert backward_transfer(R, TASK_OF) == pytest.approx((-0.4 + 0.0 - 0.1) / 3)


def test_forgetting_uses_the_best_earlier_accuracy_not_the_first() -> None:
    r = np.array([[0.5, 0.5, NAN], [0.9, 0.5, 1.0], [0.6, 0.5, 1.0]])
    task_of = [0, 0, 1]
    assert forgetting(r, task_of) == pytest.approx(((0.9 - 0.6) + 0.0 + 0.0) / 3)
    assert backward_transfer(r, task_of) == pytest.approx(((0.6 - 0.5) + 0.0 + 0.0) / 3)


def test_old_and_new_accuracy_are_weighted_by_test_counts() -> None:
    olds, news = old_new_accuracy(R, TASK_OF, COUNTS)
    assert math.isnan(olds[0])
    assert olds[1:] == pytest.approx([0.6, 0.6])
    assert news == pytest.approx([0.7, 0.9, 0.6])
    olds, _ = old_new_accuracy(R, TASK_OF, [30, 10, 10, 10])
    assert olds[1] == pytest.approx((0.7 * 30 + 0.5 * 10) / 40)


def test_single_task_has_no_forgetting() -> None:
    r = np.array([[1.0, 0.5]])
    assert math.isnan(forgetting(r, [0, 0]))
    assert math.isnan(backward_transfer(r, [0, 0]))


def test_mean_std_and_curves_ignore_nan() -> None:
    # Sample std (ddof=1): the spread over orders is estimated, not known.
    assert mean_std([0.5, 0.7, NAN]) == pytest.approx((0.6, 0.1 * math.sqrt(2)))
    assert all(math.isnan(v) for v in mean_std([NAN]))
    mean, std = mean_std([0.9])
    assert mean == 0.9 and math.isnan(std)  # one order: no spread to report, not "± 0.0"


def test_t_interval_is_the_95_percent_student_interval() -> None:
    values = [0.90, 0.92, 0.94, 0.96, 0.98]
    low, high = t_interval(values)
    half = 2.776 * float(np.std(values, ddof=1)) / math.sqrt(5)  # t_{0.975, 4}
    assert (low, high) == pytest.approx((0.94 - half, 0.94 + half))
    assert all(math.isnan(v) for v in t_interval([0.9]))
    assert t_quantile_975(9) == pytest.approx(2.262) and t_quantile_975(100) == 2.0
    assert mean_curve([[1.0, NAN], [0.0, 2.0]]) == pytest.approx([0.5, 2.0])
