"""The gate's pure functions (service/gating.py) on heads whose answers are fixed."""

from __future__ import annotations

from typing import Any

import numpy as np

from service.gating import GatePolicy, decide, evaluate

AUTO = GatePolicy("auto", max_old_drop=5.0, min_lost_rows=2)


class FixedHead:
    """Answers each row with the probabilities in its first len(categories) features."""

    def __init__(self, categories: list[str]) -> None:
        self.categories = categories
        self.calls = 0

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
