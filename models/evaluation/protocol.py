"""The paper's open-ended protocol (Algorithm 4 of 3D_DEN), done right.

Per trial: a seeded random category order, shared by every method; task 1 teaches the first two
categories, every later task one more. A method is only ever given *training* rows of the
task's categories (:meth:`ContinualMethod.learn`); whatever it decides internally (expansion,
early stopping) it must decide on its own split of those. Test rows are only passed to
``predict``, after the task, to fill row ``i`` of the accuracy matrix.

The time of a task is the wall time of ``learn`` alone (as the paper's plot: no feature
extraction, no testing). Peak memory is the resident set size sampled every 20 ms during a
trial, minus the size at its start: what the method's learning and its memory cost.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import numpy as np
from tqdm import tqdm

from models.evaluation.features import FeatureKind
from models.evaluation.methods import ContinualMethod, MethodFactory, TaskInfo
from models.evaluation.metrics import TrialMetrics, trial_metrics

Rows = Mapping[str, np.ndarray]
Probe = Callable[[Rows, Rows, Rows, Any], Any]
"""Called after each task that leaves categories untaught, outside the timed ``learn``:
``probe(taught training rows, taught test rows, untaught test rows, method)``; its results are
kept in :attr:`TrialResult.open_set` (``--open-set``, :mod:`models.evaluation.open_set`)."""


def category_orders(categories: Sequence[str], trials: int, seed: int) -> list[list[str]]:
    """One seeded random order per trial; the same arguments always give the same orders."""
    base = sorted(categories)
    orders = []
    for t in range(trials):
        order = list(base)
        random.Random(f"den3d-order:{seed}:{t}").shuffle(order)
        orders.append(order)
    return orders


def tasks_of(order: Sequence[str]) -> list[list[str]]:
    """Task 1: the first two categories; then one category per task."""
    if len(order) < 2:
        raise ValueError("the protocol needs at least two categories")
    return [list(order[:2])] + [[c] for c in order[2:]]


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        import os

        return pages * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


class PeakRss:
    """Context manager: peak resident memory above the level at entry, sampled in a thread."""

    def __init__(self, interval: float = 0.02) -> None:
        self.interval = interval
        self.start = 0
        self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, _rss_bytes())

    def __enter__(self) -> PeakRss:
        self.start = self.peak = _rss_bytes()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak = max(self.peak, _rss_bytes())

    @property
    def peak_above_start_mb(self) -> float:
        return (self.peak - self.start) / 2**20


@dataclass
class TrialResult:
    """Everything measured in one trial of one method."""

    order: list[str]
    task_of: list[int]
    accuracy: list[float]
    """Accuracy on the test rows of all categories seen, after each task."""
    matrix: list[list[float]]
    """R[i][j], categories in ``order``; NaN while unseen."""
    seconds: list[float]
    hidden_units: list[list[int]] | None
    params: list[int]
    expanded: list[bool | None]
    val_accuracy: list[float | None]
    peak_memory_mb: float
    test_counts: list[int]
    metrics: TrialMetrics | None = None
    selected_units: list[list[int] | None] = field(default_factory=list)
    """Per task, the hidden units per layer selective retraining trained (None: none)."""
    open_set: list[Any] | None = None
    """Per task with untaught categories left, what the probe measured (None: no probe)."""


@dataclass
class MethodResult:
    name: str
    feature_kind: FeatureKind
    trials: list[TrialResult] = field(default_factory=list)


def run_trial(
    factory: MethodFactory,
    train: Rows,
    test: Rows,
    order: Sequence[str],
    seed: int,
    *,
    progress: bool = False,
    label: str = "",
    probe: Probe | None = None,
) -> TrialResult:
    """Teach ``order`` task by task and measure on the test rows after each task."""
    missing = [c for c in order if c not in train or c not in test]
    if missing:
        raise ValueError(f"categories without train or test rows: {missing[:5]}")
    dim = int(next(iter(train.values())).shape[1])
    tasks = tasks_of(order)
    index = {c: j for j, c in enumerate(order)}
    matrix = np.full((len(tasks), len(order)), np.nan)
    log = _TrialLog()
    with PeakRss() as mem:
        method = factory(dim, seed)
        seen: list[str] = []
        bar = tqdm(tasks, desc=label, unit="task", disable=not progress, leave=False)
        for i, cats in enumerate(bar):
            # Only training rows of this task's categories reach the learner.
            new = {c: np.array(train[c], dtype=np.float32, copy=True) for c in cats}
            t0 = time.perf_counter()
            info = method.learn(new)
            log.seconds.append(time.perf_counter() - t0)
            seen += cats
            log.accuracy.append(_test_seen(method, test, seen, index, matrix[i]))
            log.record(method, info)
            if probe is not None and len(seen) < len(order):
                # After the timed learn and the closed-set test: the untaught categories of
                # this order are the unknowns; only taught *training* rows fit the scores.
                open_set = probe(
                    {c: train[c] for c in seen},
                    {c: test[c] for c in seen},
                    {c: test[c] for c in order if c not in seen},
                    method,
                )
                log.open_set.append(open_set)
            bar.set_postfix(acc=f"{log.accuracy[-1]:.3f}")
        bar.close()
    return log.result(order, tasks, test, matrix, mem, probed=probe is not None)


def _test_seen(
    method: ContinualMethod,
    test: Rows,
    seen: Sequence[str],
    index: Mapping[str, int],
    row: np.ndarray,
) -> float:
    """Accuracy on the test rows of every category seen; per category into ``row``."""
    x = np.concatenate([test[c] for c in seen])
    truth = np.concatenate([[c] * len(test[c]) for c in seen])
    correct = np.asarray(method.predict(x)) == truth
    start = 0
    for c in seen:
        n = len(test[c])
        row[index[c]] = float(correct[start : start + n].mean())
        start += n
    return float(correct.mean())


@dataclass
class _TrialLog:
    """What :func:`run_trial` records after each task, until it becomes a :class:`TrialResult`."""

    accuracy: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    hidden: list[list[int]] = field(default_factory=list)
    has_hidden: bool = True
    params: list[int] = field(default_factory=list)
    expanded: list[bool | None] = field(default_factory=list)
    val_acc: list[float | None] = field(default_factory=list)
    selected: list[list[int] | None] = field(default_factory=list)
    open_set: list[Any] = field(default_factory=list)

    def record(self, method: ContinualMethod, info: TaskInfo) -> None:
        """The method's size and what it reported about the task just learned."""
        units = method.hidden_units()
        if units is None:
            self.has_hidden = False
        else:
            self.hidden.append(list(units))
        self.params.append(method.param_count())
        self.expanded.append(info.expanded)
        self.val_acc.append(info.val_accuracy)
        self.selected.append(info.selected_units)

    def result(
        self,
        order: Sequence[str],
        tasks: Sequence[Sequence[str]],
        test: Rows,
        matrix: np.ndarray,
        mem: PeakRss,
        *,
        probed: bool,
    ) -> TrialResult:
        index = {c: j for j, c in enumerate(order)}
        task_of = [0] * len(order)
        for i, cats in enumerate(tasks):
            for c in cats:
                task_of[index[c]] = i
        test_counts = [len(test[c]) for c in order]
        result = TrialResult(
            order=list(order),
            task_of=task_of,
            accuracy=self.accuracy,
            matrix=matrix.tolist(),
            seconds=self.seconds,
            hidden_units=self.hidden if self.has_hidden else None,
            params=self.params,
            expanded=self.expanded,
            val_accuracy=self.val_acc,
            selected_units=self.selected,
            peak_memory_mb=mem.peak_above_start_mb,
            test_counts=test_counts,
            open_set=self.open_set if probed else None,
        )
        result.metrics = trial_metrics(matrix, self.accuracy, task_of, test_counts)
        return result


def run_method(
    name: str,
    factory: MethodFactory,
    feature_kind: FeatureKind,
    train: Mapping[FeatureKind, Rows],
    test: Mapping[FeatureKind, Rows],
    orders: Sequence[Sequence[str]],
    seed: int,
    *,
    progress: bool = True,
    probe: Probe | None = None,
) -> MethodResult:
    """All trials of one method, on the shared orders (trial ``t`` uses seed ``seed + t``)."""
    result = MethodResult(name, feature_kind)
    for t, order in enumerate(orders):
        label = f"{name} trial {t + 1}/{len(orders)}"
        result.trials.append(
            run_trial(
                factory,
                train[feature_kind],
                test[feature_kind],
                order,
                seed + t,
                progress=progress,
                label=label,
                probe=probe,
            )
        )
    return result
