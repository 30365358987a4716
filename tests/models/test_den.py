"""Behaviour of the dynamically expandable head (models/den.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.den import DenHead, DenHyperParams, validate_category_name
from models.errors import HeadFormatError, LearningError
from models.rehearsal import InMemoryRehearsal, rehearsal_quota

DIM = 48
N_CAT = 10


def clusters(seed: int = 0, n: int = 30, spread: float = 0.8) -> tuple[dict, dict]:
    """Gaussian clusters in feature space: (train, test) dicts name -> rows."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 1.0, (N_CAT, DIM))
    def draw(c: int) -> np.ndarray:
        return (centres[c] + rng.normal(0.0, spread, (n, DIM))).astype(np.float32)
    train = {f"c{c}": draw(c) for c in range(N_CAT)}
    test = {f"c{c}": draw(c) for c in range(N_CAT)}
    return train, test


def small(**kw: object) -> DenHyperParams:
    base: dict = {"hidden": (32, 16), "batch_size": 16, "max_epochs": 30}
    base.update(kw)
    return DenHyperParams(**base)


def accuracy(head: DenHead, test: dict, names: list[str]) -> float:
    x = np.concatenate([test[n] for n in names])
    y = [n for n in names for _ in range(len(test[n]))]
    return float(np.mean([p == t for p, t in zip(head.predict_labels(x), y, strict=True)]))


def learn_sequence(head: DenHead, train: dict, rehearse: bool) -> None:
    store = InMemoryRehearsal()
    head.learn({"c0": train["c0"], "c1": train["c1"]}, store)
    store.add("c0", train["c0"])
    store.add("c1", train["c1"])
    for c in range(2, N_CAT):
        head.learn({f"c{c}": train[f"c{c}"]}, store if rehearse else None)
        store.add(f"c{c}", train[f"c{c}"])


def snapshot(head: DenHead) -> dict[str, torch.Tensor]:
    return {n: getattr(head, n).clone() for n in ("w1", "b1", "w2", "b2", "wo", "bo")}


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


def test_bad_examples_are_rejected() -> None:
    head = DenHead(DIM, small())
    ok = np.zeros((3, DIM), np.float32)
    with pytest.raises(LearningError, match="shape"):
        head.learn({"a": np.zeros((3, DIM + 1)), "b": ok})
    with pytest.raises(LearningError, match="NaN"):
        head.learn({"a": np.full((3, DIM), np.nan), "b": ok})
    with pytest.raises(LearningError):
        head.learn({})
    for bad in ["", " x", "x" * 65, "a\nb"]:
        with pytest.raises(LearningError):
            validate_category_name(bad)


def test_rehearsal_quota_is_algorithm_1() -> None:
    assert rehearsal_quota(10, ["a", "b"], rho=20) == {"a": 20, "b": 20}
    assert rehearsal_quota(100, ["a", "b"], rho=20) == {"a": 50, "b": 50}
    assert rehearsal_quota(100, ["a", "b"], rho=20, cap=30) == {"a": 30, "b": 30}
    assert rehearsal_quota(5, [], rho=20) == {}
    store = InMemoryRehearsal({"a": np.arange(40, dtype=np.float32).reshape(20, 2)})
    s1 = store.sample({"a": 5, "missing": 3}, seed=1)
    assert list(s1) == ["a"] and s1["a"].shape == (5, 2)
    assert np.array_equal(s1["a"], store.sample({"a": 5}, seed=1)["a"])
    assert not np.array_equal(s1["a"], store.sample({"a": 5}, seed=2)["a"])


def _trained_head() -> tuple[DenHead, dict]:
    train, _ = clusters(seed=3)
    head = DenHead(DIM, small())
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    return head, train


def test_selective_retraining_changes_nothing_outside_the_subnetwork() -> None:
    head, train = _trained_head()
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


def test_selection_walks_down_over_nonzero_weights() -> None:
    head, _ = _trained_head()
    head.wo.zero_()
    head.wo[1, 3] = 0.5
    head.w2[3].zero_()
    head.w2[3, 7] = 0.1
    head.w2[3, 9] = -0.1
    s1, s2 = head.select_subnetwork([1])
    assert s2.nonzero().flatten().tolist() == [3]
    assert s1.nonzero().flatten().tolist() == [7, 9]


def test_expansion_changes_no_old_weight_and_new_units_feed_only_new_units() -> None:
    head, train = _trained_head()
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
    head, train = _trained_head()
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


def test_serialisation_round_trip_gives_identical_logits() -> None:
    head, train = _trained_head()
    head.expand(3)
    blob = head.to_bytes()
    again = DenHead.from_bytes(blob)
    x = train["c0"]
    assert np.array_equal(head.logits(x), again.logits(x))
    assert again.categories == head.categories
    assert again.hparams == head.hparams
    assert torch.equal(again.w2_mask, head.w2_mask)
    assert again.to_bytes() == blob


@pytest.mark.parametrize(
    "mangle",
    [
        lambda b: b[:20],
        lambda b: b"",
        lambda b: b"\x00" * 100,
        lambda b: b[:8] + b"{not json" + b[17:],
        lambda b: b[: len(b) - 7],
    ],
)
def test_corrupt_heads_are_rejected(mangle: object) -> None:
    head, _ = _trained_head()
    with pytest.raises(HeadFormatError):
        DenHead.from_bytes(mangle(head.to_bytes()))  # type: ignore[operator]


def test_inconsistent_head_is_rejected() -> None:
    head, _ = _trained_head()
    head.categories.append("ghost")  # one more category than output units
    with pytest.raises(HeadFormatError, match="shapes"):
        DenHead.from_bytes(head.to_bytes())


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


def test_proximal_l1_produces_exact_zeros() -> None:
    train, _ = clusters(seed=6)
    dense = DenHead(DIM, small())
    sparse = DenHead(DIM, small(l1_mode="proximal", mu=5.0))
    for head in (dense, sparse):
        head.learn({"c0": train["c0"], "c1": train["c1"]})
    assert sparse.nonzero_param_count() < 0.8 * dense.nonzero_param_count()


def _skip_params(**kw: object) -> DenHyperParams:
    return DenHyperParams.fast(
        hidden=(32, 16), steps_per_phase=40, input_skip=True, seed=3, **kw  # type: ignore[arg-type]
    )


def _skip_head_on_two(train: dict[str, np.ndarray]) -> tuple[DenHead, InMemoryRehearsal]:
    """An ``input_skip`` head after its first task (c0, c1), and a store holding both."""
    head = DenHead(DIM, _skip_params())
    store = InMemoryRehearsal()
    head.learn({"c0": train["c0"], "c1": train["c1"]}, store)
    for c in ("c0", "c1"):
        store.add(c, train[c])
    return head, store


def test_input_skip_imprints_class_means_and_round_trips() -> None:
    train, test = clusters()
    head, store = _skip_head_on_two(train)
    assert head.wx.shape == (2, DIM)
    before = head.wx.clone()
    # A new category's skip row starts as its class mean direction (nearest class mean) and
    # the old rows keep their trained values until the output phases train them.
    data_mean = torch.nn.functional.normalize(torch.as_tensor(train["c2"]), dim=1).mean(0)
    head.hparams = DenHyperParams.fast(
        hidden=(32, 16), steps_per_phase=1, input_skip=True, seed=3, lr=1e-12
    )
    head.learn({"c2": train["c2"]}, store)
    cos = torch.nn.functional.cosine_similarity(head.wx[2], data_mean, dim=0)
    assert float(cos) > 0.99, float(cos)
    assert torch.allclose(head.wx[:2], before, atol=1e-6)
    assert head.param_count() == DenHead(DIM, _skip_params()).param_count() + 3 * (DIM + 16 + 1)
    blob = head.to_bytes()
    again = DenHead.from_bytes(blob)
    assert torch.equal(again.wx, head.wx) and again.to_bytes() == blob
    assert np.array_equal(again.logits(test["c0"]), head.logits(test["c0"]))
    with pytest.raises(ValueError, match="input_skip"):
        head.with_hparams(input_skip=False)


def test_input_skip_head_learns_ten_categories() -> None:
    train, test = clusters()
    head = DenHead(DIM, _skip_params())
    learn_sequence(head, train, rehearse=True)
    assert accuracy(head, test, list(train)) > 0.9
    assert accuracy(head, test, ["c0", "c1", "c2"]) > 0.85


def test_a_head_without_skip_tensor_is_rejected_when_its_hparams_say_skip() -> None:
    train, _ = clusters()
    head = DenHead(DIM, _skip_params())
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    plain = DenHead(DIM, small())
    plain.learn({"c0": train["c0"], "c1": train["c1"]})
    # Swap metadata: a skip head's hparams over a plain head's tensors must not load.
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    from models.den import _safetensors_metadata

    meta = _safetensors_metadata(head.to_bytes())
    tensors = st_load(plain.to_bytes())
    forged = st_save(tensors, metadata=meta)
    with pytest.raises(HeadFormatError):
        DenHead.from_bytes(forged)


def test_selective_retraining_trains_only_the_task_skip_rows() -> None:
    train, _ = clusters()
    head, store = _skip_head_on_two(train)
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
