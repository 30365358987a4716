"""A task's data (models/den/tasks.py) and category names (models/den/params.py): checked
examples, Algorithm 1's replay, the validation split."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.den import DenHead, validate_category_name
from models.den.tasks import split_task
from models.errors import LearningError
from models.rehearsal import InMemoryRehearsal, rehearsal_quota
from tests.models.den.helpers import DIM, small


def test_bad_examples_are_rejected() -> None:
    head = DenHead(DIM, small())
    ok = np.zeros((3, DIM), np.float32)
    with pytest.raises(LearningError, match="shape"):
        head.learn({"a": np.zeros((3, DIM + 1)), "b": ok})
    with pytest.raises(LearningError, match="NaN"):
        head.learn({"a": np.full((3, DIM), np.nan), "b": ok})
    with pytest.raises(LearningError):
        head.learn({})
    for bad in ["", " x", "x" * 65, "a\nb"]:
        with pytest.raises(LearningError):
            validate_category_name(bad)


def test_rehearsal_quota_is_algorithm_1() -> None:
    assert rehearsal_quota(10, ["a", "b"], rho=20) == {"a": 20, "b": 20}
    assert rehearsal_quota(100, ["a", "b"], rho=20) == {"a": 50, "b": 50}
    assert rehearsal_quota(100, ["a", "b"], rho=20, cap=30) == {"a": 30, "b": 30}
    assert rehearsal_quota(5, [], rho=20) == {}
    store = InMemoryRehearsal({"a": np.arange(40, dtype=np.float32).reshape(20, 2)})
    s1 = store.sample({"a": 5, "missing": 3}, seed=1)
    assert list(s1) == ["a"] and s1["a"].shape == (5, 2)
    assert np.array_equal(s1["a"], store.sample({"a": 5}, seed=1)["a"])
    assert not np.array_equal(s1["a"], store.sample({"a": 5}, seed=2)["a"])


def _prepare(rows: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(rows)


def test_split_holds_out_a_share_of_each_category_and_labels_by_category_order() -> None:
    rows = {n: np.full((10, 2), i, np.float32) for i, n in enumerate(["a", "b", "c"])}
    gen = torch.Generator().manual_seed(0)
    data = split_task(["a", "b", "c"], {"c": rows["c"]}, {"a": rows["a"]}, 0.2, _prepare, gen)
    assert data.held_out
    assert data.y_val.tolist() == [0, 0, 2, 2]  # b has no rows in this task
    assert data.y_train.tolist() == [0] * 8 + [2] * 8
    assert torch.equal(data.x_train[:, 0], data.y_train.to(torch.float32))  # rows kept with labels


def test_split_validates_on_training_rows_when_too_few_to_hold_out() -> None:
    gen = torch.Generator().manual_seed(0)
    two = {"a": np.zeros((2, 2), np.float32), "b": np.ones((2, 2), np.float32)}
    data = split_task(["a", "b"], two, {}, 0.2, _prepare, gen)
    assert not data.held_out
    assert data.x_val is data.x_train and data.y_val is data.y_train
    none_held = split_task(
        ["a", "b"], {n: np.tile(r, (5, 1)) for n, r in two.items()}, {}, 0.0, _prepare, gen
    )
    assert not none_held.held_out and len(none_held.y_train) == 20
