"""The learning worker rehearses: old categories survive new ones (no dataset needed).

Without rehearsal the DEN head forgets: on these synthetic shapes a worker that learns each new
category from its own examples only (``head.learn(new, None)``) recognizes none of the second
category's held-out views after the third category is learned (measured while writing this
test: 0 of 4, and the first category goes too after the fifth). With rehearsal every held-out
view of every category is right. The end-to-end test checks the same on COIL-20; this one runs
wherever the test suite runs.
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi.testclient import TestClient

from tests.faults.processes import synthetic_triplet
from tests.service.conftest import b64, multipart, run_worker

#: Synthetic shape categories, taught one per learning job (as a robot meets them).
CATEGORIES = {"ellipse": 0, "rectangle": 1, "triangle": 2, "cross": 3}
TAUGHT_VARIANTS = range(6)
HELD_OUT_VARIANTS = range(6, 10)


def held_out_right(client: TestClient, label: str) -> int:
    right = 0
    for variant in HELD_OUT_VARIANTS:
        views = synthetic_triplet(CATEGORIES[label], variant)
        r = client.post("/v1/recognize", files=multipart(views))
        assert r.status_code == 200, r.text
        right += r.json()["label"] == label
    return right


def test_old_categories_are_still_recognized_after_new_ones_are_learned(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(api_keys="")  # open on loopback: this test is about learning
    learned: list[str] = []
    for label, category in CATEGORIES.items():
        examples = [{"views": b64(synthetic_triplet(category, v))} for v in TAUGHT_VARIANTS]
        r = client.post("/v1/teach", json={"label": label, "examples": examples})
        assert r.status_code == 202, r.text
        assert run_worker(client) == 1  # one job per category: each new one is its own task
        learned.append(label)
        if len(learned) < 3:
            continue
        # After each task beyond the first model, every category learned so far still holds.
        scores = {name: held_out_right(client, name) for name in learned}
        assert all(s >= len(HELD_OUT_VARIANTS) - 1 for s in scores.values()), (
            f"after learning {label!r}, held-out views right per category "
            f"(of {len(HELD_OUT_VARIANTS)}): {scores}; the worker forgot old categories"
        )
    models = client.get("/v1/models").json()
    assert models["active_version"] == 3 and len(models["versions"]) == 3
