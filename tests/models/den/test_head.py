"""DenHead as a whole (models/den/head.py): learning sequences of tasks, the task kinds,
output-unit order and determinism."""

from __future__ import annotations

import pytest

from models.den import DenHead
from models.errors import LearningError
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import (
    DIM,
    N_CAT,
    accuracy,
    clusters,
    learn_sequence,
    skip_params,
    small,
)


def test_rehearsal_keeps_old_categories_and_finetuning_forgets() -> None:
    train, test = clusters()
    den = DenHead(DIM, small())
    learn_sequence(den, train, rehearse=True)
    ft = DenHead(DIM, small())
    learn_sequence(ft, train, rehearse=False)
    first = ["c0", "c1", "c2"]
    den_old, ft_old = accuracy(den, test, first), accuracy(ft, test, first)
    assert den.categories == [f"c{c}" for c in range(N_CAT)]
    assert den_old > 0.8, den_old  # chance is 0.1
    assert accuracy(den, test, list(train)) > 0.8
    assert ft_old < 0.3, ft_old  # without rehearsal the old categories are forgotten
    assert den_old - ft_old > 0.5


def test_first_task_needs_two_categories() -> None:
    train, _ = clusters()
    head = DenHead(DIM, small())
    with pytest.raises(LearningError, match="at least two categories"):
        head.learn({"c0": train["c0"]})
    with pytest.raises(LearningError):
        head.predict(train["c0"])
    report = head.learn({"c0": train["c0"], "c1": train["c1"]})
    assert report.kind == "initial"
    assert report.phase_names == ["initial"]
    assert report.n_val > 0 and report.validation_source == "held-out"


def test_categories_keep_their_output_units_and_refine_adds_none() -> None:
    train, test = clusters()
    head = DenHead(DIM, small())
    store = InMemoryRehearsal({"b": train["c0"][:5]})
    head.learn({"zeta": train["c0"], "alpha": train["c1"]})
    assert head.categories == ["alpha", "zeta"]
    store = InMemoryRehearsal({"alpha": train["c1"], "zeta": train["c0"]})
    head.learn({"beta": train["c2"], "aaa": train["c3"]}, store)
    assert head.categories == ["alpha", "zeta", "aaa", "beta"]  # appended, never reordered
    report = head.learn({"zeta": test["c0"][:10]}, store)
    assert report.kind == "refine"
    assert report.refined_categories == ["zeta"] and report.new_categories == []
    assert head.categories == ["alpha", "zeta", "aaa", "beta"]
    assert head.predict(train["c0"]).shape == (len(train["c0"]), 4)


def test_learning_is_deterministic_for_a_seed() -> None:
    train, _ = clusters(seed=5)
    blobs = []
    for _ in range(2):
        head = DenHead(DIM, small(seed=7))
        store = InMemoryRehearsal({"c0": train["c0"], "c1": train["c1"]})
        head.learn({"c0": train["c0"], "c1": train["c1"]})
        head.learn({"c2": train["c2"]}, store)
        blobs.append(head.to_bytes())
    assert blobs[0] == blobs[1]


def test_input_skip_head_learns_ten_categories() -> None:
    train, test = clusters()
    head = DenHead(DIM, skip_params())
    learn_sequence(head, train, rehearse=True)
    assert accuracy(head, test, list(train)) > 0.9
    assert accuracy(head, test, ["c0", "c1", "c2"]) > 0.85


def test_inference_caches_normalised_outputs_and_follows_every_weight_change() -> None:
    import numpy as np
    import torch

    from models.den import DenHyperParams

    train, test = clusters(seed=2)
    # The network's cached path; the analytic term's scores are tested in test_analytic.py.
    hp = DenHyperParams.fast(hidden=(16, 8), steps_per_phase=20, analytic="none")
    head = DenHead(DIM, hp)
    head.learn({"c0": train["c0"], "c1": train["c1"], "c2": train["c2"]})
    x = np.concatenate([test["c0"], test["c2"]])

    def reference() -> np.ndarray:
        xt = head._prepare(x)
        with torch.no_grad():  # grad mode: the uncached path
            _, h2 = head.weights.hidden(xt)
            logits = head.weights.outputs(head.hparams.cosine_scale, h2, xt)
        return torch.softmax(logits, dim=1).numpy()

    assert np.allclose(head.predict(x), reference(), atol=1e-5)
    head.wx[0] += 3.0  # in place: the cache must notice
    assert np.allclose(head.predict(x), reference(), atol=1e-5)
    head.wo = torch.flip(head.wo, dims=[0])  # replaced
    assert np.allclose(head.predict(x), reference(), atol=1e-5)
    head.learn({"c3": train["c3"]}, InMemoryRehearsal(dict(train)))
    assert np.allclose(head.predict(x), reference(), atol=1e-5)
