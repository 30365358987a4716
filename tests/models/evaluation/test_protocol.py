"""The protocol never lets a learner see test data; orders are seeded and shared."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from models.evaluation.methods import TaskInfo, method_factory
from models.evaluation.protocol import category_orders, run_trial, tasks_of


class SpyLearner:
    """Records every row it is taught; predicts the nearest taught row's category."""

    name = "spy"
    feature_kind = "stacked"

    def __init__(self) -> None:
        self.taught: list[tuple[str, np.ndarray]] = []
        self.tasks: list[list[str]] = []

    def learn(self, new: Mapping[str, np.ndarray]) -> TaskInfo:
        self.tasks.append(sorted(new))
        for c, rows in new.items():
            self.taught.append((c, np.array(rows)))
        return TaskInfo()

    def predict(self, x: np.ndarray) -> list[str]:
        rows = np.concatenate([r for _, r in self.taught])
        labels = [c for c, r in self.taught for _ in range(len(r))]
        d = ((x[:, None, :] - rows[None]) ** 2).sum(-1)
        return [labels[i] for i in d.argmin(1)]

    def hidden_units(self) -> list[int] | None:
        return None

    def param_count(self) -> int:
        return sum(r.size for _, r in self.taught)


def _data(n_cat: int = 5) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    train = {f"c{i}": (i + rng.random((6, 4))).astype(np.float32) for i in range(n_cat)}
    # Test rows live in their own range, so any test row in `taught` is identifiable.
    test = {f"c{i}": (i + 100 + rng.random((3, 4))).astype(np.float32) for i in range(n_cat)}
    return train, test


def test_learner_sees_only_training_rows_of_the_current_task() -> None:
    train, test = _data()
    spy = SpyLearner()
    order = ["c3", "c0", "c4", "c1", "c2"]
    result = run_trial(lambda dim, seed: spy, train, test, order, seed=0)
    assert spy.tasks == [["c0", "c3"], ["c4"], ["c1"], ["c2"]]
    test_rows = np.concatenate(list(test.values()))
    for cat, rows in spy.taught:
        assert np.array_equal(rows, train[cat])  # exactly its training rows
        assert not (rows[:, None, :] == test_rows[None]).all(-1).any()
        assert rows.max() < 100
    assert len(result.accuracy) == len(order) - 1
    assert result.task_of == [0, 0, 1, 2, 3]
    # Row i of the matrix has exactly the categories seen after task i.
    seen = [int(np.isfinite(row).sum()) for row in np.array(result.matrix)]
    assert seen == [2, 3, 4, 5]


def test_orders_are_seeded_and_tasks_add_one_category() -> None:
    cats = [f"c{i}" for i in range(10)]
    a = category_orders(cats, 3, seed=0)
    assert a == category_orders(list(reversed(cats)), 3, seed=0)
    assert a != category_orders(cats, 3, seed=1)
    assert len({tuple(o) for o in a}) == 3 and all(sorted(o) == cats for o in a)
    tasks = tasks_of(a[0])
    assert len(tasks[0]) == 2 and all(len(t) == 1 for t in tasks[1:])


def test_methods_on_the_same_order_give_reproducible_metrics() -> None:
    rng = np.random.default_rng(1)
    centres = np.eye(8)[:5] * 10 + 1

    def draw(i: int, n: int) -> np.ndarray:
        return (centres[i] + rng.random((n, 8))).astype(np.float32)

    train = {f"c{i}": draw(i, 6) for i in range(5)}
    test = {f"c{i}": draw(i, 3) for i in range(5)}
    order = category_orders(list(train), 1, 0)[0]
    for name in ("ncm", "slda", "knn"):
        r1 = run_trial(method_factory(name), train, test, order, seed=0)
        r2 = run_trial(method_factory(name), train, test, order, seed=0)
        assert r1.accuracy == r2.accuracy
        assert r1.accuracy[-1] == 1.0  # well separated clusters
