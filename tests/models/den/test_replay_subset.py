"""``replay_categories``: a task on a sub-head once the head knows many categories (issue 13)."""

from __future__ import annotations

import numpy as np
import torch

from models.den import DenHead, DenHyperParams
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import DIM, N_CAT, accuracy, clusters


class CountingRehearsal(InMemoryRehearsal):
    """Records which categories each task asked to replay."""

    def __init__(self) -> None:
        super().__init__()
        self.asked: list[set[str]] = []

    def sample(self, quota, seed):  # type: ignore[no-untyped-def]
        self.asked.append({k for k, v in quota.items() if v > 0})
        return super().sample(quota, seed)


def fast(**kw: object) -> DenHyperParams:
    return DenHyperParams.fast(hidden=(32, 16), steps_per_phase=60, **kw)


def nine_then_one(replay: int | None, tau: float = 0.85) -> tuple[DenHead, DenHead, dict, dict]:
    """A head taught c0-c8 (whole head), then c9 with ``replay_categories=replay``: (before,
    after, train, test)."""
    train, test = clusters(seed=5)
    head = DenHead(DIM, fast(tau=tau))
    store = CountingRehearsal()
    first = {f"c{c}": train[f"c{c}"] for c in range(N_CAT - 1)}
    head.learn(first)
    for name, rows in first.items():
        store.add(name, rows)
    before = head.clone()
    head.hparams = fast(tau=tau, replay_categories=replay)
    store.asked.clear()
    head.report = head.learn({"c9": train["c9"]}, store)  # type: ignore[attr-defined]
    head.store = store  # type: ignore[attr-defined]
    return before, head, train, test


def test_a_task_replays_and_trains_only_its_subset_and_learns_the_new_category() -> None:
    before, after, _, test = nine_then_one(replay=4)
    asked = after.store.asked  # type: ignore[attr-defined]
    assert len(asked) == 1 and len(asked[0]) == 4  # 4 of the 9 old categories replayed
    assert after.categories == [*before.categories, "c9"]
    h2 = before.wo.shape[1]
    untouched = [i for i, c in enumerate(before.categories) if c not in asked[0]]
    touched = [i for i, c in enumerate(before.categories) if c in asked[0]]
    assert len(untouched) == 5
    # Every category outside the subset keeps its output and skip rows bitwise; units added by
    # an expansion reach it with zero weights.
    assert torch.equal(after.wo[untouched, :h2], before.wo[untouched])
    assert not after.wo[untouched, h2:].any()
    assert torch.equal(after.bo[untouched], before.bo[untouched])
    assert torch.equal(after.wx[untouched], before.wx[untouched])
    # ...while the subset's rows and the shared hidden layers did train.
    assert not torch.equal(after.wo[touched, :h2], before.wo[touched])
    assert not torch.equal(after.w1[: before.w1.shape[0]], before.w1)
    names = [f"c{c}" for c in range(N_CAT)]
    assert accuracy(after, test, ["c9"]) >= 0.9
    assert accuracy(after, test, names) >= 0.9
    report = after.report  # type: ignore[attr-defined]
    assert report.replayed_categories == 4 and report.params == after.param_count()


def test_the_subset_holds_the_nearest_old_categories() -> None:
    # c9 is planted next to c3: the nearest half of the subset must hold c3.
    train, _ = clusters(seed=5)
    rng = np.random.default_rng(0)
    head = DenHead(DIM, fast())
    first = {f"c{c}": train[f"c{c}"] for c in range(N_CAT - 1)}
    head.learn(first)
    store = CountingRehearsal()
    for name, rows in first.items():
        store.add(name, rows)
    head.hparams = fast(replay_categories=2)
    near_c3 = (train["c3"] + rng.normal(0, 0.3, train["c3"].shape)).astype(np.float32)
    head.learn({"c9": near_c3}, store)
    assert "c3" in store.asked[0] and len(store.asked[0]) == 2


def test_no_subset_while_the_old_categories_fit_and_when_off() -> None:
    for replay in (None, 9, 50):
        _, after, _, _ = nine_then_one(replay=replay)
        asked = after.store.asked  # type: ignore[attr-defined]
        assert asked and len(asked[0]) == 9  # every old category replayed
        assert after.report.replayed_categories is None  # type: ignore[attr-defined]


def test_expansion_on_a_subset_keeps_the_head_consistent_and_it_round_trips() -> None:
    _, after, _, test = nine_then_one(replay=4, tau=1.01)  # tau > 1: always expand
    report = after.report  # type: ignore[attr-defined]
    assert report.expanded and report.replayed_categories == 4
    h1, h2 = after.hidden_sizes
    assert after.w1.shape == (h1, DIM) and after.w2.shape == (h2, h1)
    assert after.wo.shape == (N_CAT, h2) and after.wx.shape[0] == N_CAT
    assert h2 >= 16  # expansion may have added units that pruning kept
    again = DenHead.from_bytes(after.to_bytes())
    x = np.concatenate([test[f"c{c}"] for c in range(N_CAT)])
    assert np.allclose(again.predict(x), after.predict(x), atol=1e-6)
