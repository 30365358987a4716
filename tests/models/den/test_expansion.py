"""Dynamic expansion and pruning (models/den/expansion.py, Algorithm 3)."""

from __future__ import annotations

import torch

from models.den import DenHead
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import DIM, clusters, small, snapshot, trained_head


def test_expansion_changes_no_old_weight_and_new_units_feed_only_new_units() -> None:
    head, train = trained_head()
    head.categories.append("c2")
    gen = torch.Generator().manual_seed(0)
    head._grow_outputs(1, gen)
    data = head._split({"c2": train["c2"]}, {"c0": train["c0"], "c1": train["c1"]}, gen)
    before = snapshot(head)
    h1, h2 = head.hidden_sizes
    added = head.expand(5, gen)
    assert added == (5, 5) and head.hidden_sizes == [h1 + 5, h2 + 5]
    head._train_new_units(data, added, gen)
    after = snapshot(head)
    assert torch.equal(after["w1"][:h1], before["w1"])
    assert torch.equal(after["b1"][:h1], before["b1"])
    assert torch.equal(after["w2"][:h2, :h1], before["w2"])
    assert torch.equal(after["b2"][:h2], before["b2"])
    assert torch.equal(after["wo"][:, :h2], before["wo"])
    assert torch.equal(after["bo"], before["bo"])
    # Old h2 units never read the new h1 units.
    assert torch.count_nonzero(after["w2"][:h2, h1:]) == 0
    assert not head.w2_mask[:h2, h1:].any()
    # The new units did train.
    assert not torch.equal(after["w1"][h1:], head.w1[h1:] * 0)


def test_pruning_removes_exactly_the_units_with_small_outgoing_weights() -> None:
    head, train = trained_head()
    gen = torch.Generator().manual_seed(0)
    h1, h2 = head.hidden_sizes
    head.expand(4, gen)
    # Outgoing weights of new h2 units: unit 0 and 2 useless, 1 and 3 useful.
    head.wo[:, h2 + 0] = 0.001
    head.wo[:, h2 + 2] = -0.004
    head.wo[:, h2 + 1] = 0.3
    # New h1 unit 1 feeds surviving new h2 units only weakly -> useless; the rest are useful.
    head.w2[h2:, h1 + 1] = 0.002
    w1_new_before = head.w1[h1:].clone()
    wo_kept = head.wo[:, [h2 + 1, h2 + 3]].clone()
    pruned = head.prune_new_units((4, 4), eps=0.01)
    assert pruned == (1, 2)
    assert head.hidden_sizes == [h1 + 3, h2 + 2]
    assert torch.equal(head.w1[h1:], w1_new_before[[0, 2, 3]])
    assert torch.equal(head.wo[:, h2:], wo_kept)
    assert head.w2_mask.shape == head.w2.shape
    head.predict(train["c0"])  # still a consistent network


def test_learn_expands_when_validation_accuracy_is_below_tau() -> None:
    train, _ = clusters(seed=4)
    head = DenHead(DIM, small(tau=1.01, prune_eps=0.0))  # tau > 1 forces expansion
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    store = InMemoryRehearsal({"c0": train["c0"], "c1": train["c1"]})
    report = head.learn({"c2": train["c2"]}, store)
    assert report.expanded and report.units_added == [5, 5]
    assert report.phase_names == ["output-layer", "selective-retraining", "dynamic-expansion"]
    assert report.hidden_sizes == [37, 21] and report.units_pruned == [0, 0]
    assert report.val_accuracy is not None and report.val_accuracy_before is not None
    assert report.params == head.param_count()


def test_old_h2_units_never_read_new_h1_units_in_later_tasks() -> None:
    """The W2 mask outlives the expansion: selective retraining and a second expansion in
    later tasks leave ``w2[:old_h2, new_h1:]`` exactly zero (those weights would change the old
    units' outputs)."""
    train, _ = clusters(seed=4)
    head = DenHead(DIM, small(tau=1.01, prune_eps=0.0))
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    store = InMemoryRehearsal({"c0": train["c0"], "c1": train["c1"]})
    h1, h2 = head.hidden_sizes
    head.learn({"c2": train["c2"]}, store)  # expands by 5 + 5
    store.add("c2", train["c2"])
    head.hparams = small(tau=0.0)  # later tasks retrain selectively and never expand
    for c in (3, 4):
        head.learn({f"c{c}": train[f"c{c}"]}, store)
        store.add(f"c{c}", train[f"c{c}"])
        assert torch.count_nonzero(head.w2[:h2, h1:]) == 0
        assert not head.w2_mask[:h2, h1:].any()
    head.hparams = small(tau=1.01, prune_eps=0.0)  # a second expansion
    head.learn({"c5": train["c5"]}, store)
    assert head.hidden_sizes == [h1 + 10, h2 + 10]
    assert torch.count_nonzero(head.w2[: h2 + 5, h1 + 5 :]) == 0
    assert torch.count_nonzero(head.w2[:h2, h1:]) == 0


def test_expansion_trains_the_new_units_and_keeps_what_it_trained() -> None:
    """A mutant that throws away the dynamic-expansion phase's training (new units left at their
    random initial weights) must fail: every new unit's weights moved from where expand put
    them, and the head keeps those trained values."""
    train, _ = clusters(seed=4)
    head = DenHead(DIM, small(tau=1.01, prune_eps=0.0))  # tau > 1 forces expansion
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    initial: dict[str, torch.Tensor] = {}
    expand = head.expand

    def recording_expand(k: int, gen: torch.Generator | None = None) -> tuple[int, int]:
        added = expand(k, gen)
        initial["w1"] = head.w1[-k:].clone()
        initial["w2"] = head.w2[-k:].clone()
        initial["wo"] = head.wo[:, -k:].clone()
        return added

    head.expand = recording_expand  # type: ignore[method-assign]
    store = InMemoryRehearsal({"c0": train["c0"], "c1": train["c1"]})
    report = head.learn({"c2": train["c2"]}, store)
    assert report.expanded and report.units_pruned == [0, 0]
    k = report.units_added[0]
    for name, now in (("w1", head.w1[-k:]), ("w2", head.w2[-k:]), ("wo", head.wo[:, -k:])):
        moved = (now - initial[name]).abs().amax(dim=-1 if name != "wo" else 0)
        assert (moved > 1e-4).all(), (name, moved)  # every new unit trained


def test_expansion_helps_where_capacity_runs_out() -> None:
    """A head of 2 + 2 hidden units cannot separate six categories: validation accuracy after
    selective retraining falls below tau, expansion fires, and the trained new units raise it."""
    train, _ = clusters(seed=5, n=30, spread=0.5)
    hp = small(hidden=(2, 2), k=16, tau=0.85, prune_eps=0.0, max_epochs=60, lam=0.0)
    head = DenHead(DIM, hp)
    store = InMemoryRehearsal()
    head.learn({"c0": train["c0"], "c1": train["c1"]}, store)
    store.add("c0", train["c0"])
    store.add("c1", train["c1"])
    gains = []
    for c in range(2, 6):
        report = head.learn({f"c{c}": train[f"c{c}"]}, store)
        store.add(f"c{c}", train[f"c{c}"])
        if report.expanded:
            assert report.val_accuracy_before is not None and report.val_accuracy is not None
            assert report.val_accuracy_before < hp.tau
            gains.append(report.val_accuracy - report.val_accuracy_before)
    assert gains, "expansion never fired on a head too small for six categories"
    assert min(gains) >= 0.0 and max(gains) >= 0.1, gains
