"""The learners of models/evaluation/methods.py that have closed forms: each against the
formula it implements."""

from __future__ import annotations

import numpy as np

from models.evaluation.methods import AnalyticMethod, RanpacMethod, method_factory

DIM = 24


def _tasks(seed: int = 0) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(4, DIM))

    def rows(i: int, n: int) -> np.ndarray:
        return (centres[i] + 0.7 * rng.normal(size=(n, DIM))).astype(np.float32)

    tasks = [{"a": rows(0, 6), "b": rows(1, 6)}, {"c": rows(2, 6)}, {"d": rows(3, 6)}]
    return tasks, np.concatenate([rows(i, 5) for i in range(4)])


def test_den_no_hidden_scores_exactly_what_dens_analytic_term_scores() -> None:
    tasks, probe = _tasks()
    den, alone = method_factory("den")(DIM, 0), method_factory("den-no-hidden")(DIM, 0)
    assert isinstance(alone, AnalyticMethod)
    for task in tasks:
        den.learn(task)
        alone.learn(task)
    head = den.head  # type: ignore[attr-defined]
    np.testing.assert_allclose(head.logits(probe, "analytic"), alone.logits(probe), atol=1e-5)


def test_ranpac_is_ridge_regression_on_the_random_relu_features() -> None:
    tasks, probe = _tasks(1)
    method = method_factory("ranpac")(DIM, 3)
    assert isinstance(method, RanpacMethod)
    for task in tasks:
        method.learn(task)
    names = ["a", "b", "c", "d"]
    x = np.concatenate([t[n] for t in tasks for n in sorted(t)]).astype(np.float64)
    labels = np.repeat(np.arange(4), 6)

    def features(rows: np.ndarray) -> np.ndarray:
        z = rows / np.linalg.norm(rows, axis=1, keepdims=True)
        return np.maximum(z @ method.proj.numpy(), 0)

    h = features(x)
    w = np.linalg.solve(h.T @ h + method.cfg.lam * np.eye(h.shape[1]), h.T @ np.eye(4)[labels])
    expected = [names[i] for i in (features(probe.astype(np.float64)) @ w).argmax(1)]
    assert method.predict(probe) == expected


def test_params_count_the_rows_a_replaying_method_keeps() -> None:
    tasks, _ = _tasks()
    den = method_factory("den")(DIM, 0)
    for task in tasks:
        den.learn(task)
    head = den.head  # type: ignore[attr-defined]
    assert den.param_count() == head.param_count() + 4 * 6 * DIM
