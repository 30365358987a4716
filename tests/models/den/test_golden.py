"""Golden heads: fixed seeds and data learn heads whose ``den3d-head-v1`` bytes have the sha256
in ``fixtures/golden.json``, and whose scores on four probe rows are the ones stored there.

Each configuration runs four tasks with rehearsal (a first task, two tasks of new categories,
one refining task), so selective retraining runs, and ``tau`` above 1 makes every later task
expand and prune. ``fast-subset`` adds ``replay_categories`` (a task on a sub-head) and a
removed category. A change to the learning arithmetic or the byte format shows up here as a
changed hash. ``fixtures/README.md`` says how the values were written.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from models.den import DenHead, DenHyperParams
from models.rehearsal import InMemoryRehearsal

GOLDEN = Path(__file__).parent / "fixtures" / "golden.json"
DIM = 20
NAMES = ["a", "b", "c", "d", "e"]


def golden_params(key: str) -> DenHyperParams:
    """The hyper-parameters of one golden configuration."""
    if key == "paper":
        return DenHyperParams.paper(hidden=(10, 6), batch_size=8, max_epochs=5, tau=1.01, seed=7)
    common = {"hidden": (10, 6), "steps_per_phase": 10, "tau": 1.01, "seed": 7}
    if key == "fast":
        return DenHyperParams.fast(**common)
    return DenHyperParams.fast(replay_categories=2, **common)


def golden_data() -> dict[str, np.ndarray]:
    """Twelve rows per category around five random centres."""
    rng = np.random.default_rng(2024)
    centres = rng.normal(0.0, 1.0, (len(NAMES), DIM))
    return {
        n: (centres[i] + rng.normal(0.0, 0.8, (12, DIM))).astype(np.float32)
        for i, n in enumerate(NAMES)
    }


def probe() -> np.ndarray:
    """Four rows the golden scores are taken on."""
    return np.random.default_rng(99).normal(0.0, 1.0, (4, DIM)).astype(np.float32)


def learn_golden(key: str) -> tuple[DenHead, list[bool]]:
    """The head of configuration ``key`` after its tasks, and whether each task expanded."""
    train = golden_data()
    head = DenHead(DIM, golden_params(key), backbone_identity="golden-backbone")
    store = InMemoryRehearsal()
    tasks = [["a", "b"], ["c"], ["d"], ["a"]]
    if key == "fast-subset":
        tasks = [["a", "b", "c"], ["d"], ["e"], ["a"]]
    expanded = []
    for i, task in enumerate(tasks):
        rows = {n: train[n][: 8 if i < len(tasks) - 1 else 12] for n in task}
        expanded.append(head.learn(rows, store).expanded)
        for n in task:
            store.add(n, rows[n])
        if key == "fast-subset" and i == 1:
            head.remove_categories(["b"])
    return head, expanded


@pytest.mark.parametrize("key", ["paper", "fast", "fast-subset"])
def test_a_fixed_seed_learns_the_golden_head_bytes(key: str) -> None:
    want = json.loads(GOLDEN.read_text(encoding="utf-8"))[key]
    head, expanded = learn_golden(key)
    assert expanded == [False, True, True, True]
    assert head.categories == want["categories"]
    assert head.hidden_sizes == want["hidden_sizes"]
    blob = head.to_bytes()
    assert hashlib.sha256(blob).hexdigest() == want["sha256"]
    np.testing.assert_array_equal(head.logits(probe()), np.array(want["logits"], np.float32))
    np.testing.assert_array_equal(head.predict(probe()), np.array(want["probs"], np.float32))
    assert DenHead.from_bytes(blob).to_bytes() == blob
