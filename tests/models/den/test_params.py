"""Hyper-parameters and their presets (models/den/params.py)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from models.den import MAX_CATEGORY_NAME, DenHyperParams, validate_category_name


def test_presets_and_json_round_trip() -> None:
    # The reference values, with expansion decided on fixed validation rows.
    assert DenHyperParams.paper() == DenHyperParams(val_rows="fixed")
    fast = DenHyperParams.fast(seed=4)
    assert fast.steps_per_phase == 100 and fast.input_skip and fast.seed == 4
    assert DenHyperParams.from_json(fast.to_json()) == fast
    assert DenHyperParams.from_json({**fast.to_json(), "unknown": 1}) == fast


def test_fields_added_later_are_written_only_when_set() -> None:
    """Heads that do not use val_rows / select_mass keep the bytes of the first format."""
    plain = DenHyperParams().to_json()
    assert "val_rows" not in plain and "select_mass" not in plain
    set_ = DenHyperParams.paper(val_rows="fixed", select_mass=0.5)
    assert set_.to_json()["val_rows"] == "fixed" and set_.to_json()["select_mass"] == 0.5
    assert DenHyperParams.from_json(set_.to_json()) == set_
    assert DenHyperParams.from_json(plain).val_rows == "redrawn"
    assert "output_skip_rows" not in plain and "adam" not in plain
    old = DenHyperParams.from_json(plain)
    assert (old.output_skip_rows, old.adam) == ("all", "foreach")  # as heads learned before


@pytest.mark.parametrize(
    "bad",
    [
        {"hidden": (3,)},
        {"k": 0},
        {"val_fraction": 1.0},
        {"tau": -1},
        {"cosine_scale": 0.0},
        {"val_rows": "sometimes"},
        {"select_mass": 0.0},
        {"select_mass": 1.5},
        {"output_skip_rows": "some"},
        {"adam": "sgd"},
    ],
)
def test_invalid_hyper_parameters_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        DenHyperParams(**bad)


def test_category_names_up_to_the_maximum_are_accepted() -> None:
    assert validate_category_name("x" * MAX_CATEGORY_NAME) == "x" * MAX_CATEGORY_NAME
    assert validate_category_name("Tasse à café") == "Tasse à café"


def test_a_stored_head_of_the_same_preset_follows_todays_kernels() -> None:
    today = DenHyperParams.fast(seed=3, replay_categories=128)
    stored = DenHyperParams.fast(seed=3, output_skip_rows="all", adam="foreach")
    assert stored.following(today) == replace(stored, output_skip_rows="targets", adam="fused")
    assert today.following(today) == today
    # Another preset, seed or architecture keeps every value of its own.
    for other in (
        DenHyperParams.paper(seed=3),
        replace(stored, seed=4),
        replace(stored, hidden=(64, 32)),
        replace(stored, val_rows="redrawn"),
    ):
        assert other.following(today) is other
    # The analytic term sits beside any cosine head: one stored without it takes today's.
    before = replace(stored, analytic="none", ridge_lambda=1.0, analytic_weight=1.0)
    taken = before.following(today)
    assert (taken.analytic, taken.lda_shrinkage, taken.analytic_weight) == ("lda", 0.1, 16.0)
    assert taken == replace(today, replay_categories=None)
    # One stored under the ridge rule takes today's rule: the same statistics serve both.
    ridge = replace(stored, analytic="ridge", ridge_lambda=0.3, analytic_weight=4.0)
    assert ridge.following(today) == replace(today, replay_categories=None)
    assert DenHyperParams.paper(seed=3).following(today).analytic == "none"
