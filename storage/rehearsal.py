"""Rehearsal memory backed by the examples table.

The learner replays old examples while it grows the head so it does not forget earlier
categories. It only needs per-category counts and a bounded random sample of stored features,
so nothing is re-embedded and memory stays proportional to the quota, not to the collection.
"""

from __future__ import annotations

import random
from collections.abc import Collection, Mapping, Sequence

import numpy as np
import numpy.typing as npt
from sqlalchemy.orm import Session, sessionmaker

from storage import example_repository
from storage.db import DEFERRED_BEGIN
from storage.example_repository import FeatureRows


class DatabaseRehearsal:
    """``counts()`` / ``sample()`` over stored examples of one feature identity.

    By default only examples some model version has already learned are replayed
    (``exclude_pending=True``): pending examples are the learner's *new* data and are fed to it
    separately. ``split`` restricts to ``"train"`` or ``"val"`` examples; ``None`` (default)
    uses both. Each call opens its own short session from ``session_factory``; on SQLite it
    begins DEFERRED so a rehearsal read never waits for (or blocks) the single writer.
    """

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        feature_identity: str,
        exclude_pending: bool = True,
        *,
        split: str | None = None,
    ) -> None:
        """Remember where to read from; no query runs until :meth:`counts` or :meth:`sample`."""
        self._session_factory = session_factory
        self.feature_identity = feature_identity
        self.exclude_pending = exclude_pending
        self.split = split

    def counts(self) -> dict[str, int]:
        """Examples available for rehearsal per category name (categories with none are absent)."""
        with self._session_factory() as session:
            session.connection(execution_options=DEFERRED_BEGIN)
            return example_repository.counts_by_category(
                session,
                self.feature_identity,
                learned_only=self.exclude_pending,
                split=self.split,
            )

    def sample(self, quota: Mapping[str, int], seed: int) -> dict[str, npt.NDArray[np.float32]]:
        """Up to ``quota[c]`` examples of each category ``c`` as a ``(n, dim)`` float32 array.

        Picks ``min(quota[c], available)`` ids per category with ``random.Random(seed)``,
        visiting categories in sorted name order over ids sorted by id, so the same seed and the
        same stored data give the same sample on every engine. Only the picked blobs are loaded.
        Categories with nothing to give (zero quota, unknown or empty) are absent from the result.
        """
        return {name: rows.features for name, rows in self.sample_rows(quota, seed).items()}

    def sample_rows(
        self,
        quota: Mapping[str, int],
        seed: int,
        *,
        ids: Mapping[str, Sequence[str]] | None = None,
    ) -> dict[str, FeatureRows]:
        """As :meth:`sample`, with each row's example id. ``ids`` (from :meth:`ids`) saves
        listing them again when the caller already has them."""
        wanted = sorted(name for name, n in quota.items() if n > 0)
        if not wanted:
            return {}
        rng = random.Random(seed)
        with self._session_factory() as session:
            session.connection(execution_options=DEFERRED_BEGIN)
            if ids is None:
                ids = self._ids(session, wanted)
            picked: list[str] = []
            for name in wanted:
                available = list(ids.get(name, []))
                take = min(quota[name], len(available))
                if take:
                    picked.extend(rng.sample(available, take))
            return example_repository.load_rows(session, picked)

    def ids(self, categories: Collection[str]) -> dict[str, list[str]]:
        """The ids available per category (sorted; categories with none are absent)."""
        with self._session_factory() as session:
            session.connection(execution_options=DEFERRED_BEGIN)
            return self._ids(session, categories)

    def _ids(self, session: Session, categories: Collection[str]) -> dict[str, list[str]]:
        return example_repository.example_ids_by_category(
            session,
            self.feature_identity,
            categories,
            learned_only=self.exclude_pending,
            split=self.split,
        )
