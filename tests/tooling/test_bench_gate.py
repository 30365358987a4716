"""``den3d bench gate``: worlds, teaches, the dev sweep and the rates, on small clustered
features (no backbone, no dataset): the bench's own logic, not its measured figures."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from service.settings import Settings
from tooling.bench import build_parser
from tooling.bench import gate as bench_gate

DIM = 24


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """As the bench runs (``--threads 1``): a small head's steps are fastest on one thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def clustered_part(categories: int = 7, seed: int = 0) -> bench_gate.Part:
    """Well-separated categories: each row its category's centre plus a little noise."""
    rng = np.random.default_rng(seed)
    centres = np.linalg.qr(rng.normal(size=(DIM, DIM)))[0][:categories]

    def rows(c: int, n: int) -> np.ndarray:
        return (centres[c] + rng.normal(scale=0.03, size=(n, DIM))).astype(np.float32)

    names = [f"c{i}" for i in range(categories)]
    return bench_gate.Part(
        "clusters",
        "report",
        taught={n: rows(i, 10) for i, n in enumerate(names)},
        again={n: rows(i, 12) for i, n in enumerate(names)},
        fresh={n: rows(i, 12) for i, n in enumerate(names)},
    )


def test_gate_is_a_bench_target_with_the_issue_sizes() -> None:
    args = build_parser().parse_args(["gate"])
    assert callable(args.func) and args.sizes == "1,3,8" and args.out == "docs/bench/gate.json"


def test_rows_are_held_out_as_the_service_holds_them_out() -> None:
    train, held = bench_gate._split(np.arange(10)[:, None], 5)
    assert held[:, 0].tolist() == [4, 9] and len(train) == 8
    train, held = bench_gate._split(np.arange(3)[:, None], 5)
    assert len(train) == 3 and len(held) == 0


def test_mislabelled_teaches_are_held_and_new_categories_promoted_on_clear_data() -> None:
    settings = Settings(database_url="sqlite://")
    config = bench_gate.WorldConfig(
        base=3, base_triplets=10, teaches=2, sizes=(1, 3), worlds=1, seed=0
    )
    teaches = list(bench_gate.gate_part(clustered_part(), settings, config, learn=True))
    kinds = {t.kind for t in teaches}
    assert kinds == {*bench_gate.MISLABELLED, *bench_gate.GENUINE}
    assert len(teaches) == 2 * 4 * 2 and all(t.evaluation is not None for t in teaches)
    policy = bench_gate.default_policy(settings)
    for learned in (False, True):
        cells = bench_gate.rates(teaches, policy, learned=learned)
        assert [(c["triplets"], c["mislabelled_held"], c["new_held"]) for c in cells] == [
            (1, 1.0, 0.0),
            (3, 1.0, 0.0),
        ]
    held = next(t for t in teaches if t.kind == bench_gate.MISLABELLED[0])
    decision, reason = bench_gate.decision(held, policy)
    assert decision == "held" and "taught as the new category 'new-name'" in reason


def test_the_sweep_chooses_the_largest_smallest_margin() -> None:
    settings = Settings(database_url="sqlite://")
    config = bench_gate.WorldConfig(
        base=3, base_triplets=10, teaches=1, sizes=(1,), worlds=1, seed=0
    )
    teaches = list(bench_gate.gate_part(clustered_part(), settings, config, learn=False))
    grid = bench_gate.sweep(teaches, settings)
    assert len(grid) == len(bench_gate.NOVELTY_GRID) * len(bench_gate.CONFIDENCE_GRID)
    chosen = bench_gate.choose(grid)
    assert chosen["margin"] == max(g["margin"] for g in grid) == pytest.approx(0.05)
    assert bench_gate.choose(grid, dataset="clusters")["margin"] == chosen["margin"]
    policy = bench_gate.chosen_policy(settings, chosen)
    assert policy.lookalike_max_novelty == chosen["max_novelty"]
