"""DEN3D_DEN_OPTIONS: head hyper-parameters over the preset, checked at start-up."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, replace

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from models.den import DenHyperParams
from service.learning.den_options import OWNED_ELSEWHERE as OWNED
from service.learning.worker import hyper_parameters
from service.settings import Settings, SettingsError, load_settings
from tests.service.conftest import READ, run_worker, teach_synthetic

FIXED = '{"hidden": [512, 256], "tau": 0}'


def test_options_apply_over_the_preset() -> None:
    today = hyper_parameters(Settings(den_options=FIXED, learn_seed=3))
    assert today == replace(DenHyperParams.fast(seed=3), hidden=(512, 256), tau=0.0)
    assert isinstance(today.hidden, tuple)  # the JSON list compares equal to a stored head's
    assert hyper_parameters(Settings(den_options="  ")) == DenHyperParams.fast()
    paper = hyper_parameters(Settings(den_preset="paper", den_options='{"mu": 0.01}'))
    assert paper == DenHyperParams.paper(mu=0.01)


def test_a_head_learned_under_the_options_follows_todays_kernels() -> None:
    today = hyper_parameters(Settings(den_options=FIXED))
    stored = replace(today, adam="foreach", output_skip_rows="all", replay_categories=None)
    assert stored.following(today) == replace(stored, adam="fused", output_skip_rows="targets")
    # a head of another shape (learned before the options were set) keeps all of its values
    before = DenHyperParams.fast(adam="foreach")
    assert before.following(today) == before


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ('{"taux": 1}', r"DEN3D_DEN_OPTIONS: unknown key 'taux' \(the head's are: .*\btau\b"),
        ('{"seed": 1}', "DEN3D_DEN_OPTIONS: 'seed' is set by DEN3D_LEARN_SEED"),
        ('{"replay_categories": 8}', "is set by DEN3D_REPLAY_CATEGORIES"),
        ('{"tau": "high"}', 'DEN3D_DEN_OPTIONS: tau="high": Input should be a valid number'),
        ('{"k": 2.5}', "DEN3D_DEN_OPTIONS: k=2.5: Input should be a valid integer"),
        ('{"hidden": [512]}', r"DEN3D_DEN_OPTIONS: hidden=\[512\]: too few elements"),
        ('{"analytic": "lasso"}', "analytic=\"lasso\": Input should be 'none', 'ridge' or 'lda'"),
        ('{"tau": -1}', r"DEN3D_DEN_OPTIONS: tau must be >= 0 .*\(with \{\"tau\": -1\}\)"),
        ('{"hidden": [512, 256]', "DEN3D_DEN_OPTIONS is not valid JSON"),
        ("[512, 256]", "DEN3D_DEN_OPTIONS must be a JSON object .* not a list"),
    ],
)
def test_a_bad_option_stops_start_up_naming_the_variable_and_the_key(
    options: str, message: str
) -> None:
    with pytest.raises(ValidationError, match=message):
        Settings(den_options=options)


def test_options_are_checked_against_the_chosen_preset(monkeypatch: pytest.MonkeyPatch) -> None:
    if "analytic" not in {f.name for f in fields(DenHyperParams)}:
        pytest.skip("this head has no analytic term (its rule across fields is what is checked)")
    monkeypatch.setenv("DEN3D_DEN_PRESET", "paper")
    monkeypatch.setenv("DEN3D_DEN_OPTIONS", '{"analytic": "ridge"}')
    with pytest.raises(ValidationError, match=r"needs cosine outputs .*\"analytic\": \"ridge\""):
        Settings()
    monkeypatch.setenv("DEN3D_DEN_PRESET", "fast")
    assert Settings().den_options == '{"analytic": "ridge"}'


def test_the_worker_starts_new_heads_with_the_options(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(api_keys="", den_options='{"hidden": [24, 12], "tau": 0}')
    teach_synthetic(client, 0)
    teach_synthetic(client, 1)
    assert run_worker(client) >= 1
    teach_synthetic(client, 2)
    assert run_worker(client) == 1
    for version in (1, 2):
        model = client.get(f"/v1/models/{version}", headers=READ).json()
        assert model["hidden_sizes"] == [24, 12]  # tau 0: never expanded


def test_start_up_names_the_variable_once() -> None:
    with pytest.raises(SettingsError) as caught:
        load_settings(den_options='{"taux": 1}', image_size=33)
    assert str(caught.value).splitlines() == [
        "  DEN3D_IMAGE_SIZE must be a multiple of 32 between 32 and 1024",
        "  DEN3D_DEN_OPTIONS: unknown key 'taux' (the head's are: "
        + ", ".join(sorted(f.name for f in fields(DenHyperParams) if f.name not in OWNED))
        + ")",
    ]
