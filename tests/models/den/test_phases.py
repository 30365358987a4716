"""The phases that train existing weights and the imprinting of new categories
(models/den/phases.py)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from models.den import DenHead, DenHyperParams, PhaseReport, phases
from models.den.tasks import TaskData
from models.den.weights import DenWeights
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import DIM, clusters, skip_head_on_two, skip_params, small


def test_proximal_l1_produces_exact_zeros() -> None:
    train, _ = clusters(seed=6)
    dense = DenHead(DIM, small())
    sparse = DenHead(DIM, small(l1_mode="proximal", mu=5.0))
    for head in (dense, sparse):
        head.learn({"c0": train["c0"], "c1": train["c1"]})
    assert sparse.nonzero_param_count() < 0.8 * dense.nonzero_param_count()


def test_input_skip_imprints_class_means_and_round_trips() -> None:
    train, test = clusters()
    head, store = skip_head_on_two(train)
    assert head.wx.shape == (2, DIM)
    before = head.wx.clone()
    # A new category's skip row starts as its class mean direction (nearest class mean) and
    # the old rows keep their trained values until the output phases train them.
    data_mean = torch.nn.functional.normalize(torch.as_tensor(train["c2"]), dim=1).mean(0)
    head.hparams = DenHyperParams.fast(
        hidden=(32, 16), steps_per_phase=1, input_skip=True, seed=3, lr=1e-12, analytic="none"
    )
    head.learn({"c2": train["c2"]}, store)
    cos = torch.nn.functional.cosine_similarity(head.wx[2], data_mean, dim=0)
    assert float(cos) > 0.99, float(cos)
    assert torch.allclose(head.wx[:2], before, atol=1e-6)
    assert head.param_count() == DenHead(DIM, skip_params()).param_count() + 3 * (DIM + 16 + 1)
    blob = head.to_bytes()
    again = DenHead.from_bytes(blob)
    assert torch.equal(again.wx, head.wx) and again.to_bytes() == blob
    assert np.array_equal(again.logits(test["c0"]), head.logits(test["c0"]))
    with pytest.raises(ValueError, match="input_skip"):
        head.with_hparams(input_skip=False)


def test_output_layer_phase_trains_only_the_output_layer() -> None:
    from models.den.phases import train_output_layer

    train, _ = clusters(seed=2)
    head, _ = skip_head_on_two(train)
    gen = torch.Generator().manual_seed(0)
    data = head._split({"c0": train["c0"], "c1": train["c1"]}, {}, gen)
    hidden_before = [t.clone() for t in (head.w1, head.b1, head.w2, head.b2)]
    out_before = [t.clone() for t in (head.wo, head.wx)]
    report = train_output_layer(head.weights, data, head.hparams, gen)
    assert report.name == "output-layer"
    assert report.trained_params == head.wo.numel() + head.bo.numel() + head.wx.numel()
    for old, now in zip(hidden_before, (head.w1, head.b1, head.w2, head.b2), strict=True):
        assert torch.equal(old, now)
    assert not torch.equal(out_before[0], head.wo) and not torch.equal(out_before[1], head.wx)


def test_the_output_layer_phase_can_train_only_the_task_s_skip_rows() -> None:
    """``output_skip_rows='targets'``: every output row trains, but only the task's skip rows;
    the others are the same bytes (their cosines were fixed for the phase), and None (the
    'all' of older heads) trains them all."""
    from models.den.phases import train_output_layer

    train, _ = clusters(seed=2)
    head, store = skip_head_on_two(train)
    head.learn({"c2": train["c2"]}, store)
    gen = torch.Generator().manual_seed(0)
    data = head._split({"c0": train["c0"], "c1": train["c1"], "c2": train["c2"]}, {}, gen)
    wo, wx = head.wo.clone(), head.wx.clone()
    report = train_output_layer(head.weights, data, head.hparams, gen, [2])
    assert report.trained_params == head.wo.numel() + head.bo.numel() + head.wx.shape[1]
    assert torch.equal(head.wx[:2], wx[:2]) and not torch.equal(head.wx[2], wx[2])
    assert all(not torch.equal(head.wo[i], wo[i]) for i in range(3))
    everything = train_output_layer(head.weights, data, head.hparams, gen)
    assert everything.trained_params == head.wo.numel() + head.bo.numel() + head.wx.numel()
    assert not torch.equal(head.wx[:2], wx[:2])


def test_a_head_with_target_skip_rows_keeps_old_skip_rows_through_the_output_phase(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Through ``learn``: with 'targets' the output-layer phase is handed the task's rows."""
    seen: list[object] = []
    real = phases.train_output_layer

    def spy(
        weights: DenWeights,
        data: TaskData,
        hp: DenHyperParams,
        gen: torch.Generator,
        rows: list[int] | None = None,
    ) -> PhaseReport:
        seen.append(rows)
        return real(weights, data, hp, gen, rows)

    monkeypatch.setattr(phases, "train_output_layer", spy)
    train, _ = clusters(seed=2)
    for rows in ("all", "targets"):
        head, store = skip_head_on_two(train)
        head.hparams = DenHyperParams.fast(
            hidden=(32, 16), steps_per_phase=5, output_skip_rows=rows
        )
        head.learn({"c2": train["c2"]}, store)
    assert seen == [None, [2]]


@pytest.mark.parametrize(
    "overrides",
    [
        # the fast preset's shape: cosine outputs, the skip term, no L1, every unit selected
        {"cosine_scale": 24.0, "input_skip": True, "steps_per_phase": 20, "lam": 0.01, "mu": 0.0},
        # proximal L1: sparse selections (masked entries), expansion on every task (tau > 1)
        # leaves absent W2 connections, and the drift gradient goes through the hook
        {"l1_mode": "proximal", "mu": 0.5, "lam": 0.7, "tau": 1.5, "steps_per_phase": 20},
        # the paper's L1 penalty: the drift stays a loss term, only free masks are skipped
        {"mu": 1e-3, "lam": 0.7, "tau": 1.5, "max_epochs": 5},
    ],
)
def test_the_fast_masked_trainer_learns_the_same_bytes_as_the_plain_graph(
    monkeypatch: pytest.MonkeyPatch, overrides: dict[str, object]
) -> None:
    """``train_masked`` skips the masking a free mask does not need and adds the hidden
    layers' drift gradient in its hook; every head it learns must be the bytes of the plain
    graph (masks applied everywhere, drift back-propagated), so no reported figure moves."""
    train, _ = clusters(seed=7, n=8)
    blobs, reports = [], []
    for fast in (True, False):
        monkeypatch.setattr(phases, "FAST_MASKS", fast)
        head = DenHead(DIM, small(**overrides))
        store = InMemoryRehearsal()
        reports.append([head.learn({"c0": train["c0"], "c1": train["c1"]}, store)])
        for name in ("c0", "c1"):
            store.add(name, train[name])
        for c in range(2, 6):
            reports[-1].append(head.learn({f"c{c}": train[f"c{c}"]}, store))
            store.add(f"c{c}", train[f"c{c}"])
        blobs.append(hashlib.sha256(head.to_bytes()).hexdigest())
    assert blobs[0] == blobs[1]
    phases_run = {p.name for r in reports[0] for p in r.phases}
    assert "selective-retraining" in phases_run  # the drift phase ran
    if overrides.get("tau") == 1.5:
        assert reports[0][-1].hidden_sizes[0] > 32  # expanded: W2 has absent connections
