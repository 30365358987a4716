"""Hyper-parameters and their presets (models/den/params.py)."""

from __future__ import annotations

import pytest

from models.den import MAX_CATEGORY_NAME, DenHyperParams, validate_category_name


def test_presets_and_json_round_trip() -> None:
    assert DenHyperParams.paper() == DenHyperParams()
    fast = DenHyperParams.fast(seed=4)
    assert fast.steps_per_phase == 100 and fast.input_skip and fast.seed == 4
    assert DenHyperParams.from_json(fast.to_json()) == fast
    assert DenHyperParams.from_json({**fast.to_json(), "unknown": 1}) == fast


@pytest.mark.parametrize(
    "bad",
    [{"hidden": (3,)}, {"k": 0}, {"val_fraction": 1.0}, {"tau": -1}, {"cosine_scale": 0.0}],
)
def test_invalid_hyper_parameters_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        DenHyperParams(**bad)


def test_category_names_up_to_the_maximum_are_accepted() -> None:
    assert validate_category_name("x" * MAX_CATEGORY_NAME) == "x" * MAX_CATEGORY_NAME
    assert validate_category_name("Tasse à café") == "Tasse à café"
