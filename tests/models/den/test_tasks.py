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
    # n_new / (t - 1) rounds up: 101 new rows over 2 old categories is 51 each, not 50.
    assert rehearsal_quota(101, ["a", "b"], rho=20) == {"a": 51, "b": 51}
    assert rehearsal_quota(7, ["a", "b", "c"], rho=1) == {"a": 3, "b": 3, "c": 3}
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


def test_fixed_validation_rows_are_the_same_in_every_task_and_never_trained() -> None:
    rng = np.random.default_rng(0)
    rows = {n: rng.normal(size=(20, 4)).astype(np.float32) for n in ("a", "b", "c")}

    def split(new: dict, replay: dict, first_seen: tuple[str, ...]) -> tuple[set, set]:
        gen = torch.Generator().manual_seed(len(replay))
        data = split_task(
            ["a", "b", "c"], new, replay, 0.2, _prepare, gen, rule="fixed", first_seen=first_seen
        )
        assert data.held_out
        val = {r.tobytes() for r in data.x_val.numpy()}
        return val, {r.tobytes() for r in data.x_train.numpy()}

    val_1, train_1 = split({"a": rows["a"], "b": rows["b"]}, {}, ("a", "b"))
    # Later tasks replay a shuffled subset of a and b: their validation rows are a subset of the
    # first task's, and no row that validated ever trains.
    val_2, train_2 = split(
        {"c": rows["c"]}, {"a": rows["a"][::-1][:15], "b": rows["b"][5:]}, ("c",)
    )
    assert val_1 and (val_2 - {r.tobytes() for r in rows["c"]}) <= val_1
    assert not (val_1 | val_2) & (train_1 | train_2)
    # About val_fraction of all rows validate (the rule is a threshold on a uniform key).
    assert 0.05 <= len(val_1) / 40 <= 0.4


def test_fixed_validation_keeps_one_row_for_a_new_category_and_trains_a_lone_row() -> None:
    gen = torch.Generator().manual_seed(0)
    one = np.ones((1, 4), np.float32)
    # A threshold of 0 puts no row below it... yet a first-seen category with >= 3 rows still
    # validates on one row (never trained on yet), and a known one validates on none.
    three = np.arange(12, dtype=np.float32).reshape(3, 4)
    data = split_task(
        ["a", "b"],
        {"a": three},
        {"b": three + 100},
        1e-12,
        _prepare,
        gen,
        rule="fixed",
        first_seen=("a",),
    )
    assert data.y_val.tolist() == [0] and data.y_train.tolist() == [0, 0, 1, 1, 1]
    # A category whose every row would validate trains on all of them.
    lone = split_task(["a"], {"a": one}, {}, 0.999999, _prepare, gen, rule="fixed")
    assert not lone.held_out and lone.y_train.tolist() == [0]


def test_the_default_split_is_redrawn_as_before() -> None:
    rows = {"a": np.arange(40, dtype=np.float32).reshape(10, 4)}
    first = split_task(["a"], rows, {}, 0.2, _prepare, torch.Generator().manual_seed(1))
    again = split_task(["a"], rows, {}, 0.2, _prepare, torch.Generator().manual_seed(2))
    assert len(first.y_val) == len(again.y_val) == 2
    assert not torch.equal(first.x_val, again.x_val)
