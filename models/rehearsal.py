"""Rehearsal: where the learner gets stored examples of old categories from (Algorithm 1).

The learner only needs two things from a store: how many examples each category has, and a
seeded sample of a given size per category. The service implements this protocol over the database
(``storage.rehearsal.DatabaseRehearsal``); evaluation and tests use :class:`InMemoryRehearsal`.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable, Mapping
from typing import Protocol

import numpy as np


class RehearsalSource(Protocol):
    """A store of already-learned examples, sampled per category."""

    def counts(self) -> dict[str, int]:
        """Number of stored examples per category name."""
        ...

    def sample(self, quota: Mapping[str, int], seed: int) -> dict[str, np.ndarray]:
        """Return up to ``quota[name]`` feature rows (float32, n x dim) for each category.

        Categories with no stored example are left out. The same seed gives the same sample.
        """
        ...


def rehearsal_quota(
    n_new: int,
    old_categories: Iterable[str],
    rho: int,
    cap: int | None = None,
) -> dict[str, int]:
    """Algorithm 1 of the paper: ``s = max(rho, n_new / (t - 1))`` examples per old category.

    ``n_new`` is the number of new examples in this task and ``old_categories`` the categories the
    head already knows (t - 1 of them). ``cap`` optionally bounds ``s`` so that the cost of a task
    does not grow with the size of a category's store (not in the paper; None keeps it faithful).
    """
    olds = list(old_categories)
    if not olds:
        return {}
    s = max(rho, math.ceil(n_new / len(olds)))
    if cap is not None:
        s = min(s, cap)
    return {name: s for name in olds}


class InMemoryRehearsal:
    """A :class:`RehearsalSource` over features held in memory (evaluation, tests)."""

    def __init__(self, features: Mapping[str, np.ndarray] | None = None) -> None:
        self._store: dict[str, np.ndarray] = {}
        for name, rows in (features or {}).items():
            self.add(name, rows)

    def add(self, category: str, rows: np.ndarray) -> None:
        """Append feature rows (n x dim) to ``category``'s store."""
        rows = np.asarray(rows, dtype=np.float32)
        if rows.ndim != 2:
            raise ValueError(f"features for {category!r} must be 2-D (n x dim), got {rows.shape}")
        if category in self._store:
            rows = np.concatenate([self._store[category], rows], axis=0)
        self._store[category] = rows

    def counts(self) -> dict[str, int]:
        return {name: len(rows) for name, rows in self._store.items()}

    def sample(self, quota: Mapping[str, int], seed: int) -> dict[str, np.ndarray]:
        rng = random.Random(seed)
        out: dict[str, np.ndarray] = {}
        for name in sorted(quota):
            rows = self._store.get(name)
            if rows is None or len(rows) == 0 or quota[name] <= 0:
                continue
            n = min(quota[name], len(rows))
            idx = sorted(rng.sample(range(len(rows)), n))
            out[name] = rows[idx]
        return out
