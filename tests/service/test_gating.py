"""The gate's pure functions (service/learning/gating.py) on heads whose answers are fixed, with a
real
novelty model over the same rows."""

from __future__ import annotations

from typing import Any

import numpy as np

from models.novelty import NoveltyModel, NoveltyParams
from service.learning.gating import GatePolicy, decide, evaluate, look_alikes, recognize_new

AUTO = GatePolicy("auto", max_old_drop=5.0, min_lost_rows=2)
RNG = np.random.default_rng(0)


class FixedHead:
    """Answers each row with the probabilities in its first len(categories) features."""

    def __init__(self, categories: list[str]) -> None:
        self.categories = categories
        self.calls = 0
        self.is_trained = True

    def predict(self, x: np.ndarray) -> np.ndarray:
        self.calls += 1
        p = np.asarray(x, dtype=np.float64)[:, : len(self.categories)]
        return p / p.sum(axis=1, keepdims=True)


def rows(*probs: list[float]) -> np.ndarray:
    out = np.zeros((len(probs), 8), dtype=np.float32)
    for i, p in enumerate(probs):
        out[i, : len(p)] = p
    return out


def gate(held: dict[str, np.ndarray]) -> tuple[dict[str, Any], str, FixedHead]:
    active, candidate = FixedHead(["duck", "car"]), FixedHead(["duck", "car", "toy"])
    ev = evaluate(candidate, active, held, active_version=1, policy=AUTO)  # type: ignore[arg-type]
    decision, _ = decide(ev, AUTO, first=False, admin_change=False)
    return ev, decision, candidate


def test_all_rows_are_scored_in_one_forward_pass_per_head() -> None:
    held = {c: rows([0.9, 0.1, 0.0], [0.8, 0.2, 0.0]) for c in ("duck", "car")}
    held["car"] = rows([0.1, 0.9, 0.0], [0.2, 0.8, 0.0])
    held["toy"] = rows([0.0, 0.1, 0.9], [0.1, 0.0, 0.9])
    ev, decision, candidate = gate(held)
    assert candidate.calls == 1 and ev["held_out_rows"] == 6
    assert ev["candidate"]["accuracy"] == 1.0 and ev["confusions"] == []
    assert decision == "promoted"


def test_a_new_category_that_beats_an_old_one_only_by_a_hair_is_held() -> None:
    # Toy's rows: one answered duck, one answered toy with duck a near-tie runner-up. Counted
    # by top-1 alone, 1 row of 2 is below the 2 rows a hold needs; the near-tie makes it 2.
    held = {
        "duck": rows([0.9, 0.1, 0.0], [0.9, 0.0, 0.1]),
        "car": rows([0.1, 0.9, 0.0], [0.1, 0.9, 0.0]),
        "toy": rows([0.52, 0.0, 0.48], [0.45, 0.0, 0.55]),
    }
    ev, decision, _ = gate(held)
    assert ev["confusions"] == [{"category": "toy", "answered_as": "duck", "rows": 2, "of": 2}]
    assert decision == "held"


def test_a_clear_winner_over_an_old_runner_up_is_not_a_confusion() -> None:
    held = {
        "duck": rows([0.9, 0.1, 0.0], [0.9, 0.0, 0.1]),
        "car": rows([0.1, 0.9, 0.0], [0.1, 0.9, 0.0]),
        "toy": rows([0.3, 0.0, 0.7], [0.2, 0.1, 0.7]),  # duck at under half of toy's score
    }
    ev, decision, _ = gate(held)
    assert ev["confusions"] == [] and decision == "promoted"


def views(top: int, n: int, noise: float = 0.02, width: int = 8) -> np.ndarray:
    """``n`` rows answered as category ``top`` with probability about 0.95, each a little off."""
    out = np.full((n, width), 0.01, dtype=np.float32)
    out[:, top] = 0.95
    return np.abs(out + RNG.normal(scale=noise, size=out.shape)).astype(np.float32)


def world() -> tuple[FixedHead, NoveltyModel]:
    """An active version that knows duck and car, its novelty model banking 16 views of each."""
    active = FixedHead(["duck", "car"])
    novelty = NoveltyModel.fit({"duck": views(0, 16), "car": views(1, 16)}, NoveltyParams())
    return active, novelty


def gate_teach(new: dict[str, np.ndarray], held: dict[str, np.ndarray]) -> tuple[Any, str, str]:
    """Gate a teach of ``new`` rows (before learning: the active version's answers) and the
    candidate's ``held`` held-out rows, as the worker does."""
    active, novelty = world()
    candidate = FixedHead(["duck", "car", *sorted(set(new) - {"duck", "car"})])
    recognized = recognize_new(active, novelty, new)  # type: ignore[arg-type]
    ev = evaluate(
        candidate,  # type: ignore[arg-type]
        active,  # type: ignore[arg-type]
        held,
        active_version=1,
        policy=AUTO,
        recognized=recognized,
    )
    decision, reason = decide(ev, AUTO, first=False, admin_change=False)
    return ev, decision, reason


def test_eight_views_of_an_old_category_under_a_new_name_are_held_with_what_to_do() -> None:
    # Eight duck views taught as "toy": no held-out row of toy says anything yet (a category
    # with fewer than holdout_every examples has one at most), but the active version already
    # answers all eight "duck", known and confident.
    held = {"duck": views(0, 2), "car": views(1, 2)}
    ev, decision, reason = gate_teach({"toy": views(0, 8)}, held)
    assert ev["look_alikes"] == [
        {
            "category": "toy",
            "looks_like": "duck",
            "rows": 8,
            "known": 8,
            "of": 8,
            "new": True,
            "held": True,
        }
    ]
    assert decision == "held"
    assert reason.startswith("held: these 8 views taught as the new category 'toy' look like")
    assert "'duck' to the active version (8/8, known)" in reason
    assert "Forget 'toy' and teach them under 'duck', or activate this version" in reason


def test_one_mislabelled_view_is_evidence_enough() -> None:
    _, decision, reason = gate_teach({"toy": views(0, 1)}, {"duck": views(0, 2)})
    assert decision == "held"
    assert "this view taught as the new category 'toy' looks like 'duck'" in reason
    assert "Forget 'toy' and teach it under 'duck'" in reason


def test_examples_moved_from_one_old_category_to_another_are_held() -> None:
    # Duck views taught as "car" (a correction or teach that moves them): car's own bank does
    # not know them, the active version answers duck.
    ev, decision, reason = gate_teach({"car": views(0, 3)}, {"duck": views(0, 2)})
    assert [c["new"] for c in ev["look_alikes"]] == [False]
    assert decision == "held"
    assert "these 3 views taught as 'car' look like 'duck'" in reason
    assert "Forget these examples of 'car' (or teach them under 'duck')" in reason
    assert reason.endswith("or activate this version to learn them as taught")


def test_a_correction_the_taught_category_also_knows_is_not_held() -> None:
    # A view between the two: answered duck, but as close to car's banked views as to duck's.
    between = np.zeros((1, 8), dtype=np.float32)
    between[0, :2] = [0.52, 0.48]
    active, novelty = world()
    recognized = recognize_new(active, novelty, {"car": between})  # type: ignore[arg-type]
    assert recognized[0].labels == ["duck"]
    assert look_alikes(recognized, AUTO) == []


def test_views_unlike_anything_taught_are_a_new_category() -> None:
    far = np.zeros((3, 8), dtype=np.float32)
    far[:, 5] = 1.0  # answered duck by the fixed head (first two columns are 0), but unknown
    far[:, 0] = 0.02
    ev, decision, _ = gate_teach({"toy": far}, {"duck": views(0, 2), "car": views(1, 2)})
    assert ev["look_alikes"] == [] and decision == "promoted"


def test_a_minority_of_look_alikes_is_promoted_and_said() -> None:
    # One of three views looks like duck, two are something else: no majority.
    far = np.zeros((2, 8), dtype=np.float32)
    far[:, 6] = 1.0
    far[:, 0] = 0.02
    new = {"toy": np.concatenate([views(0, 1), far])}
    ev, decision, reason = gate_teach(new, {"duck": views(0, 2), "car": views(1, 2)})
    assert ev["look_alikes"][0]["rows"] == 1 and not ev["look_alikes"][0]["held"]
    assert decision == "promoted"
    assert "1 of 3 new views of 'toy' look like 'duck' (a hold needs more than 50%)" in reason


def test_two_of_five_held_out_rows_confused_is_no_majority_and_promoted() -> None:
    # Enough rows for the confusion rule (2 >= min_lost_rows), but 2 of 5 is not most of them.
    toy = rows(
        [0.9, 0.0, 0.1], [0.8, 0.0, 0.2], [0.0, 0.1, 0.9], [0.1, 0.0, 0.9], [0.0, 0.05, 0.95]
    )
    held = {"duck": rows([0.9, 0.1, 0.0]), "car": rows([0.1, 0.9, 0.0]), "toy": toy}
    ev, decision, _ = gate(held)
    assert ev["confusions"] == [{"category": "toy", "answered_as": "duck", "rows": 2, "of": 5}]
    assert decision == "promoted"
    _, reason = decide(ev, AUTO, first=False, admin_change=False)
    assert "2 of the 5 held-out rows of 'toy' are answered as 'duck'" in reason
    # Three of five is most of them: held.
    held["toy"] = rows(*[[0.9, 0.0, 0.1]] * 3, *[[0.0, 0.1, 0.9]] * 2)
    assert gate(held)[1] == "held"


def test_a_drop_too_few_rows_to_hold_says_it_was_promoted_anyway() -> None:
    # One held-out row of five lost: 20 points, more than allowed, yet a single row is below
    # the 2-row evidence rule. The reason must say so, not that the drop was allowed.
    ev: dict[str, Any] = {
        "old_drop_points": 20.0,
        "lost_rows": 1,
        "active": {"old_accuracy": 1.0, "per_category": {}},
        "candidate": {"old_accuracy": 0.8, "per_category": {}},
        "confusions": [{"category": "toy", "answered_as": "duck", "rows": 1, "of": 1}],
        "look_alikes": [],
    }
    decision, reason = decide(ev, AUTO, first=False, admin_change=False)
    assert decision == "promoted"
    assert reason.startswith("promoted although the old categories' held-out accuracy fell 20.0")
    assert "only 1 row lost net, fewer than the 2 a hold needs" in reason
    assert "1 of the 1 held-out rows of 'toy' are answered as 'duck'" in reason
    ev["lost_rows"] = 2
    decision, reason = decide(ev, AUTO, first=False, admin_change=False)
    assert decision == "held" and reason.startswith("held: the old categories' held-out")


def test_every_promoted_reason_says_promoted_and_every_held_one_held() -> None:
    cases = [
        gate_teach({"toy": views(0, 8)}, {"duck": views(0, 2)}),
        gate_teach({"toy": views(0, 2)}, {}),
        gate_teach({"car": views(1, 4)}, {"duck": views(0, 2), "car": views(1, 2)}),
    ]
    for _, decision, reason in cases:
        assert reason.startswith(decision), (decision, reason)


def test_the_manual_policy_keeps_a_candidate_and_names_the_look_alike() -> None:
    manual = GatePolicy("manual", max_old_drop=5.0, min_lost_rows=2)
    active, novelty = world()
    recognized = recognize_new(active, novelty, {"toy": views(0, 3)})  # type: ignore[arg-type]
    ev = {"look_alikes": look_alikes(recognized, manual)}
    decision, reason = decide(ev, manual, first=False, admin_change=False)
    assert decision == "candidate" and "look like 'duck'" in reason
