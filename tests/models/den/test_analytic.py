"""The analytic output term (models/den/analytic.py) and how the head serves it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.den import DenHead, DenHyperParams
from models.den.analytic import RidgeTerm
from models.errors import HeadFormatError
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import DIM, N_CAT, accuracy, clusters


def ridged(**kw: object) -> DenHyperParams:
    base: dict = {"hidden": (16, 8), "steps_per_phase": 20, "seed": 1}
    base.update(kw)
    return DenHyperParams.fast(**base)


def taught(names: list[str], hp: DenHyperParams | None = None) -> tuple[DenHead, dict, dict]:
    train, test = clusters(seed=5, n=12)
    head, store = DenHead(DIM, hp or ridged()), InMemoryRehearsal()
    head.learn({n: train[n] for n in names[:2]})
    for n in names[:2]:
        store.add(n, train[n])
    for n in names[2:]:
        head.learn({n: train[n]}, store)
        store.add(n, train[n])
    return head, train, test


def closed_form(rows: dict[str, np.ndarray], names: list[str], lam: float) -> np.ndarray:
    """Ridge regression of one-hot targets on unit rows, solved from scratch (numpy)."""
    x = np.concatenate([rows[n] for n in names]).astype(np.float64)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.zeros((len(x), len(names)))
    y[np.arange(len(x)), np.repeat(np.arange(len(names)), [len(rows[n]) for n in names])] = 1
    return np.linalg.solve(x.T @ x + lam * np.eye(x.shape[1]), x.T @ y)


def test_streaming_statistics_give_the_closed_form_ridge_solution() -> None:
    names = [f"c{i}" for i in range(5)]
    head, train, test = taught(names)
    assert head.ridge is not None and head.ridge.rows == 5 * 12
    w = closed_form(train, names, head.hparams.ridge_lambda)
    probe = test["c0"].astype(np.float64)
    expected = (probe / np.linalg.norm(probe, axis=1, keepdims=True)) @ w
    np.testing.assert_allclose(head.logits(test["c0"], "analytic"), expected, atol=1e-4)


def test_served_score_is_the_network_plus_the_weighted_ridge_scores() -> None:
    head, _, test = taught(["c0", "c1", "c2"], ridged(analytic_weight=0.5))
    x = test["c2"]
    served = head.logits(x)
    parts = head.logits(x, "network") + 24.0 * 0.5 * head.logits(x, "analytic")
    np.testing.assert_allclose(served, parts, atol=1e-4)
    np.testing.assert_allclose(
        head.predict(x), torch.softmax(torch.as_tensor(served), 1).numpy(), atol=1e-5
    )


def test_the_head_learns_every_category_with_the_term() -> None:
    names = [f"c{i}" for i in range(N_CAT)]
    head, _, test = taught(names)
    assert accuracy(head, test, names) >= 0.9


def test_round_trip_keeps_the_statistics_bit_for_bit() -> None:
    head, _, test = taught(["c0", "c1", "c2"])
    blob = head.to_bytes()
    again = DenHead.from_bytes(blob)
    assert again.to_bytes() == blob
    assert again.ridge is not None and head.ridge is not None
    assert torch.equal(again.ridge.gram, head.ridge.gram)
    np.testing.assert_array_equal(again.logits(test["c1"]), head.logits(test["c1"]))


def test_a_blob_with_mangled_statistics_is_rejected() -> None:
    head, _, _ = taught(["c0", "c1"])
    assert head.ridge is not None
    head.ridge.sums = head.ridge.sums[:1]
    with pytest.raises(HeadFormatError):
        DenHead.from_bytes(head.to_bytes())


def test_a_head_learned_without_the_term_builds_it_from_its_store() -> None:
    names = ["c0", "c1", "c2", "c3"]
    old, train, test = taught(names[:3], ridged(analytic="none"))
    assert old.ridge is None
    store = InMemoryRehearsal({n: train[n] for n in names[:3]})
    head = old.with_hparams(analytic="ridge")
    head.learn({"c3": train["c3"]}, store)
    assert head.ridge is not None and head.ridge.rows == 4 * 12
    w = closed_form(train, names, head.hparams.ridge_lambda)
    probe = test["c3"].astype(np.float64)
    expected = (probe / np.linalg.norm(probe, axis=1, keepdims=True)) @ w
    np.testing.assert_allclose(head.logits(test["c3"], "analytic"), expected, atol=1e-4)


def test_forgotten_rows_leave_the_statistics_when_refitted() -> None:
    names = ["c0", "c1", "c2"]
    head, train, _ = taught(names)
    head.remove_categories(["c1"])
    assert head.ridge is not None and head.ridge.num_categories == 2
    head.refit_analytic(InMemoryRehearsal({"c0": train["c0"][:6], "c2": train["c2"]}))
    fresh = RidgeTerm.rebuilt(
        DIM,
        head.hparams.ridge_lambda,
        ["c0", "c2"],
        {
            "c0": train["c0"][:6],
            "c2": train["c2"],
        },
    )
    assert torch.equal(head.ridge.gram, fresh.gram)
    assert head.ridge.counts.tolist() == [6.0, 12.0]


def test_expansion_reads_the_network_accuracy_not_the_served_one() -> None:
    """With the term the served score is near perfect; the trigger must still see the network
    (here one h2 unit without the skip term, which cannot separate six clusters), so it
    expands, while the served score stays right."""
    names = [f"c{i}" for i in range(6)]
    head, _, test = taught(names, ridged(hidden=(2, 1), input_skip=False, tau=0.99))
    assert head.hidden_sizes[0] > 2 and head.hidden_sizes[1] > 1
    assert accuracy(head, test, names) >= 0.9
