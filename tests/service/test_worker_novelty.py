"""The worker keeps a parent's novelty block only when the category's stored examples allow it."""

from __future__ import annotations

import numpy as np

from models.novelty import NoveltyModel, NoveltyParams
from service.worker import _kept_blocks

DIM = 16


def _model(per_category: dict[str, int], params: NoveltyParams) -> NoveltyModel:
    rng = np.random.default_rng(0)
    features = {c: rng.normal(size=(n, DIM)) for c, n in per_category.items()}
    ids = {c: [f"{c}-{i}" for i in range(n)] for c, n in per_category.items()}
    return NoveltyModel.fit(features, params, ids=ids)


def test_unchanged_categories_keep_their_blocks() -> None:
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 3, "b": 6}, params)
    stored = {"a": ["a-0", "a-1", "a-2"], "b": [f"b-{i}" for i in range(8)]}  # b: 2 more
    assert set(_kept_blocks(model, params, stored, changed=set())) == {"a", "b"}
    assert set(_kept_blocks(model, params, stored, changed={"a"})) == {"b"}


def test_a_forgotten_or_missing_example_drops_the_block() -> None:
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 3, "b": 3}, params)
    stored = {"a": ["a-0", "a-2"], "b": ["b-0", "b-1", "b-2"]}  # a-1 was forgotten
    assert set(_kept_blocks(model, params, stored, changed=set())) == {"b"}
    assert set(_kept_blocks(model, params, {"b": stored["b"]}, changed=set())) == {"b"}


def test_a_block_smaller_than_a_fresh_draw_is_drawn_again() -> None:
    # More examples stored than the block holds while the bank has room (a rollback to a
    # version from before they were learned): the new bank takes them in.
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 2, "b": 2}, params)
    stored = {"a": ["a-0", "a-1", "a-9"], "b": ["b-0", "b-1"]}
    assert set(_kept_blocks(model, params, stored, changed=set())) == {"b"}
    smaller = NoveltyParams(bank_per_category=1)  # the setting was lowered: redraw all
    assert _kept_blocks(model, smaller, stored, changed=set()) == {}


def test_another_calibration_rule_or_no_parent_keeps_nothing() -> None:
    params = NoveltyParams(bank_per_category=4)
    model = _model({"a": 3, "b": 3}, params)
    stored = {"a": ["a-0", "a-1", "a-2"], "b": ["b-0", "b-1", "b-2"]}
    other = NoveltyParams(bank_per_category=4, calibration="leave-one-out")
    assert _kept_blocks(model, other, stored, changed=set()) == {}
    assert _kept_blocks(None, params, stored, changed=set()) == {}
