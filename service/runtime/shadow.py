"""Shadow scoring: the newest held or candidate version also answers a sample of live
recognitions, off the request path, so an admin sees how often it agrees with the active
version before promoting it (``DEN3D_SHADOW_FRACTION``; 0, the default, turns it off).

It runs on the recognition writer thread (service/runtime/recognition_log.py) after a batch is
stored:
recognize never waits for it. Counts are per API process and in memory (a restart clears
them); ``GET /v1/models/{v}`` shows this process's.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from service.runtime.recognition_log import PendingRecognition
from storage import model_repository

log = logging.getLogger("den3d.shadow")

#: How often the newest candidate is looked up again.
LOOKUP_EVERY_S = 5.0


@dataclass
class _Tally:
    compared: int = 0
    agreed: int = 0
    active_version: int = 0


class ShadowScorer:
    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        fraction: float,
        feature_identity: str,
        feature_dim: int,
        seed: int = 0,
    ) -> None:
        self.sessions = sessions
        self.fraction = fraction
        self.identity = feature_identity
        self.dim = feature_dim
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._tallies: dict[int, _Tally] = {}
        self._head: Any = None
        self._version: int | None = None
        self._looked_at = -LOOKUP_EVERY_S

    def _candidate(self) -> tuple[int, Any] | None:
        now = time.monotonic()
        if now - self._looked_at >= LOOKUP_EVERY_S:
            self._looked_at = now
            from service.runtime.registry import load_head  # models.den: torch, only once enabled

            with self.sessions() as session:
                found = model_repository.newest_unpromoted(session)
                if found is None:
                    self._head, self._version = None, None
                elif found[0] != self._version:
                    row = model_repository.get_version(session, found[0])
                    try:
                        self._head = load_head(
                            bytes(row.head),
                            feature_identity=self.identity,
                            feature_dim=self.dim,
                            sha256=row.head_sha256,
                        )
                        self._version = found[0]
                    except Exception as exc:  # a foreign head is simply not shadowed
                        log.info("version %s not shadow-scored: %s", found[0], exc)
                        self._head, self._version = None, None
        if self._head is None or self._version is None:
            return None
        return self._version, self._head

    def observe(self, batch: Sequence[PendingRecognition]) -> None:
        """Score a sampled share of a stored batch with the candidate (writer thread)."""
        picked = [
            r
            for r in batch
            if r.feature_identity == self.identity and self._rng.random() < self.fraction
        ]
        if not picked:
            return
        found = self._candidate()
        if found is None:
            return
        version, head = found
        labels = head.predict_labels(np.stack([r.features for r in picked]))
        with self._lock:
            for r, label in zip(picked, labels, strict=True):
                tally = self._tallies.setdefault(version, _Tally())
                if tally.active_version != r.model_version:  # a new baseline: count afresh
                    tally.compared = tally.agreed = 0
                    tally.active_version = r.model_version
                tally.compared += 1
                tally.agreed += int(label == r.label)

    def score(self, version: int) -> dict[str, Any] | None:
        with self._lock:
            tally = self._tallies.get(version)
            if tally is None or not tally.compared:
                return None
            return {
                "compared": tally.compared,
                "agreement": tally.agreed / tally.compared,
                "active_version": tally.active_version,
            }
