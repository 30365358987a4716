"""Selective retraining (models/den/selection.py, Algorithm 2)."""

from __future__ import annotations

import torch

from models.den import DenHead, DenHyperParams
from tests.models.den.helpers import DIM, clusters, skip_head_on_two, snapshot, trained_head


def test_selective_retraining_changes_nothing_outside_the_subnetwork() -> None:
    head, train = trained_head()
    head.categories.append("c2")
    gen = torch.Generator().manual_seed(0)
    head._grow_outputs(1, gen)
    data = head._split({"c2": train["c2"]}, {"c0": train["c0"], "c1": train["c1"]}, gen)
    # Make the selection a strict subset: cut half of the top units off the new output and half
    # of the bottom units off every selected top unit.
    head.wo[2, 8:] = 0.0
    s1, s2 = head.select_subnetwork([2])
    assert int(s2.sum()) <= 8
    head.w2[s2.nonzero().flatten()[:, None], torch.arange(16, 32)[None, :]] = 0.0
    s1, s2 = head.select_subnetwork([2])
    assert 0 < int(s1.sum()) <= 16 and 0 < int(s2.sum()) <= 8
    before = snapshot(head)
    report = head.selective_retrain(data, s1, s2, gen)
    after = snapshot(head)
    assert report.epochs >= 1
    assert torch.equal(after["w1"][~s1], before["w1"][~s1])
    assert torch.equal(after["b1"][~s1], before["b1"][~s1])
    sub = s2[:, None] & s1[None, :]
    assert torch.equal(after["w2"][~sub], before["w2"][~sub])
    assert torch.equal(after["b2"][~s2], before["b2"][~s2])
    assert torch.equal(after["wo"][:, ~s2], before["wo"][:, ~s2])
    # ...and it did train the selected part.
    assert not torch.equal(after["w1"][s1], before["w1"][s1])
    assert not torch.equal(after["wo"][:, s2], before["wo"][:, s2])


def _one_path_head() -> DenHead:
    """Output 1 reads only h2 unit 3, which reads only h1 units 7 and 9."""
    head, _ = trained_head()
    head.wo.zero_()
    head.wo[1, 3] = 0.5
    head.w2[3].zero_()
    head.w2[3, 7] = 0.1
    head.w2[3, 9] = -0.1
    return head


def test_selection_walks_down_over_nonzero_weights() -> None:
    head = _one_path_head()
    s1, s2 = head.select_subnetwork([1])
    assert s2.nonzero().flatten().tolist() == [3]
    assert s1.nonzero().flatten().tolist() == [7, 9]


def test_selection_does_not_walk_over_structurally_absent_connections() -> None:
    head = _one_path_head()
    head.w2_mask[3, 9] = False  # as after an expansion: old h2 unit 3 never reads h1 unit 9
    s1, _ = head.select_subnetwork([1])
    assert s1.nonzero().flatten().tolist() == [7]


def test_selective_retraining_trains_only_the_task_skip_rows() -> None:
    train, _ = clusters()
    head, store = skip_head_on_two(train)
    head.learn({"c2": train["c2"]}, store)
    store.add("c2", train["c2"])
    gen = torch.Generator().manual_seed(0)
    replay = {c: train[c] for c in ("c0", "c2")}
    data = head._split({"c1": train["c1"]}, replay, gen)
    s1, s2 = head.select_subnetwork([1])
    before = head.wx.clone()
    head.selective_retrain(data, s1, s2, gen, [1])
    assert torch.equal(head.wx[[0, 2]], before[[0, 2]]), "other categories' skip rows are fixed"
    assert not torch.equal(head.wx[1], before[1]), "the task's own skip row trains"
    # Without targets (or in linear mode) every row trains, as in the output-layer phase.
    before = head.wx.clone()
    head.selective_retrain(data, s1, s2, gen)
    assert not torch.equal(head.wx[0], before[0])


def test_mass_selection_keeps_the_fewest_units_carrying_the_share() -> None:
    head, _ = trained_head()
    head.hparams = head.hparams.__class__(**{**head.hparams.__dict__, "select_mass": 0.5})
    head.wo.zero_()
    head.wo[1, :4] = torch.tensor([4.0, -3.0, 2.0, 1.0])  # total 10: units 0 and 1 carry 70 %
    head.w2[:4].zero_()
    head.w2[0, 5] = 1.0
    head.w2[1, 6] = -1.0
    head.w2[1, 7] = 0.5
    s1, s2 = head.select_subnetwork([1])
    assert s2.nonzero().flatten().tolist() == [0, 1]
    # h1 mass from units 0 and 1: 5 -> 1.0, 6 -> 1.0, 7 -> 0.5; half of 2.5 needs two units.
    assert s1.nonzero().flatten().tolist() == [5, 6]
    full = head.with_hparams(select_mass=1.0)
    f1, f2 = full.select_subnetwork([1])
    assert f2.nonzero().flatten().tolist() == [0, 1, 2, 3]
    assert f1.nonzero().flatten().tolist() == [5, 6, 7]


def test_without_selective_every_unit_is_retrained() -> None:
    """``selective=False`` (den-no-selection) selects every unit, even one no weight reaches."""
    train, _ = clusters(seed=2)
    head = DenHead(DIM, DenHyperParams.fast(hidden=(12, 6), steps_per_phase=5, selective=False))
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    head.wo[:, 2] = 0.0  # h2 unit 2 reaches no output: Algorithm 2 would leave it out
    s1, s2 = head.select_subnetwork([0])
    assert bool(s1.all()) and bool(s2.all()) and len(s1) == 12 and len(s2) == 6
    selective = head.with_hparams(selective=True)
    assert not bool(selective.select_subnetwork([0])[1][2])
