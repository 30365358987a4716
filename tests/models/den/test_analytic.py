"""The analytic output term (models/den/analytic.py) and how the head serves it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.den import DenHead, DenHyperParams
from models.den.analytic import AnalyticTerm
from models.errors import HeadFormatError
from models.evaluation.methods import SldaMethod
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import DIM, N_CAT, accuracy, clusters


def ridged(**kw: object) -> DenHyperParams:
    base: dict = {"hidden": (16, 8), "steps_per_phase": 20, "seed": 1, "analytic": "ridge"}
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
    assert head.analytic_term is not None and head.analytic_term.rows == 5 * 12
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
    assert again.analytic_term is not None and head.analytic_term is not None
    assert torch.equal(again.analytic_term.gram, head.analytic_term.gram)
    np.testing.assert_array_equal(again.logits(test["c1"]), head.logits(test["c1"]))


def test_a_blob_with_mangled_statistics_is_rejected() -> None:
    head, _, _ = taught(["c0", "c1"])
    assert head.analytic_term is not None
    head.analytic_term.sums = head.analytic_term.sums[:1]
    with pytest.raises(HeadFormatError):
        DenHead.from_bytes(head.to_bytes())


def test_a_head_learned_without_the_term_builds_it_from_its_store() -> None:
    names = ["c0", "c1", "c2", "c3"]
    old, train, test = taught(names[:3], ridged(analytic="none"))
    assert old.analytic_term is None
    store = InMemoryRehearsal({n: train[n] for n in names[:3]})
    head = old.with_hparams(analytic="ridge")
    head.learn({"c3": train["c3"]}, store)
    assert head.analytic_term is not None and head.analytic_term.rows == 4 * 12
    w = closed_form(train, names, head.hparams.ridge_lambda)
    probe = test["c3"].astype(np.float64)
    expected = (probe / np.linalg.norm(probe, axis=1, keepdims=True)) @ w
    np.testing.assert_allclose(head.logits(test["c3"], "analytic"), expected, atol=1e-4)


def test_forgotten_rows_leave_the_statistics_when_refitted() -> None:
    names = ["c0", "c1", "c2"]
    head, train, _ = taught(names)
    head.remove_categories(["c1"])
    assert head.analytic_term is not None and head.analytic_term.num_categories == 2
    head.refit_analytic(InMemoryRehearsal({"c0": train["c0"][:6], "c2": train["c2"]}))
    fresh = AnalyticTerm.rebuilt(
        DIM,
        head.hparams.ridge_lambda,
        ["c0", "c2"],
        {
            "c0": train["c0"][:6],
            "c2": train["c2"],
        },
    )
    assert torch.equal(head.analytic_term.gram, fresh.gram)
    assert head.analytic_term.counts.tolist() == [6.0, 12.0]


def test_expansion_reads_the_network_accuracy_not_the_served_one() -> None:
    """With the term the served score is near perfect; the trigger must still see the network
    (here one h2 unit without the skip term, which cannot separate six clusters), so it
    expands, while the served score stays right."""
    names = [f"c{i}" for i in range(6)]
    head, _, test = taught(names, ridged(hidden=(2, 1), input_skip=False, tau=0.99))
    assert head.hidden_sizes[0] > 2 and head.hidden_sizes[1] > 1
    assert accuracy(head, test, names) >= 0.9


def unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_the_lda_rule_is_shrunk_lda_on_the_same_statistics_in_cosine_units() -> None:
    names = [f"c{i}" for i in range(5)]
    head, train, test = taught(names, ridged(analytic="lda", lda_shrinkage=0.3))
    slda = SldaMethod(DIM, "lda-shrunk", 0.3, relative=True)
    slda.learn({n: unit(train[n]) for n in names})
    assert slda._w is not None and slda._b is not None
    probe = unit(np.concatenate([test[n] for n in names]))
    expected = probe @ slda._w.T + slda._b
    # The same discriminant, times the shrunk covariance's mean variance tr(Sigma) / dim.
    scale = (1 + 0.3) * np.trace(slda.cov) / DIM
    got = head.logits(probe, "analytic")
    np.testing.assert_allclose(got, scale * expected, rtol=1e-3, atol=1e-4)
    assert (got.argmax(1) == expected.argmax(1)).all()


def test_with_one_row_per_category_the_lda_rule_is_the_euclidean_class_mean() -> None:
    term = AnalyticTerm(DIM, 3, 0.1, "lda")
    rows = unit(np.random.default_rng(0).normal(size=(3, DIM)))
    term.add(torch.as_tensor(rows, dtype=torch.float32), torch.arange(3))
    probe = unit(np.random.default_rng(1).normal(size=(4, DIM)))
    expected = probe @ rows.T - 0.5 * (rows**2).sum(1)
    got = term.scores(torch.as_tensor(probe, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-2, atol=1e-3)


def test_the_same_statistics_serve_either_rule_and_round_trip() -> None:
    names = ["c0", "c1", "c2"]
    head, _, test = taught(names)
    lda = head.with_hparams(analytic="lda")
    assert lda.analytic_term is not None and head.analytic_term is not None
    assert torch.equal(lda.analytic_term.gram, head.analytic_term.gram)
    assert lda.analytic_term.rule == "lda" and head.analytic_term.rule == "ridge"
    assert not np.allclose(lda.logits(test["c1"], "analytic"), head.logits(test["c1"], "analytic"))
    blob = lda.to_bytes()
    again = DenHead.from_bytes(blob)
    assert again.hparams.analytic == "lda" and again.to_bytes() == blob
    np.testing.assert_array_equal(again.logits(test["c1"]), lda.logits(test["c1"]))
