"""Shared data and heads for the tests of models/den/."""

from __future__ import annotations

import numpy as np
import torch

from models.den import DenHead, DenHyperParams
from models.rehearsal import InMemoryRehearsal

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


def trained_head() -> tuple[DenHead, dict]:
    train, _ = clusters(seed=3)
    head = DenHead(DIM, small())
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    return head, train


def skip_params(**kw: object) -> DenHyperParams:
    return DenHyperParams.fast(
        hidden=(32, 16),
        steps_per_phase=40,
        input_skip=True,
        seed=3,
        **{"analytic": "none", **kw},  # type: ignore[arg-type]
    )


def skip_head_on_two(train: dict[str, np.ndarray]) -> tuple[DenHead, InMemoryRehearsal]:
    """An ``input_skip`` head after its first task (c0, c1), and a store holding both."""
    head = DenHead(DIM, skip_params())
    store = InMemoryRehearsal()
    head.learn({"c0": train["c0"], "c1": train["c1"]}, store)
    for c in ("c0", "c1"):
        store.add(c, train[c])
    return head, store
