"""Timing: CPU per stored recognition, ORM rows flushed one by one
(``recognition_repository.add``) vs one INSERT per transaction (``add_many``), on a fresh
SQLite database, 200 transactions of 1 and of 4 rows each (40 kB of views, 1280-d features).

    .venv/bin/python docs/bench/recognition_insert_cost.py
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable

import numpy as np

from service.bootstrap import open_database
from service.settings import Settings
from storage import recognition_repository as rr
from storage.features import encode_features
from storage.tables import new_id

TRANSACTIONS = 200


def main() -> None:
    folder = tempfile.mkdtemp(prefix="den3d-insert-")
    db = open_database(Settings(database_url=f"sqlite:///{folder}/bench.db"))
    features = encode_features(np.random.default_rng(0).random(1280, dtype=np.float32))
    views = os.urandom(40_000)
    fields = {
        "features": features,
        "feature_dim": 1280,
        "feature_identity": "x" * 150,
        "views_png": views,
        "label": "obj1",
        "confidence": 0.9,
        "model_version": None,
        "known": True,
    }

    def one_by_one(n: int) -> None:
        with db.sessions.begin() as session:
            for _ in range(n):
                rr.add(session, recognition_id=new_id(), **fields)

    def one_insert(n: int) -> None:
        rows = [rr.NewRecognition(recognition_id=new_id(), **fields) for _ in range(n)]
        with db.sessions.begin() as session:
            rr.add_many(session, rows)

    ways: list[Callable[[int], None]] = [one_by_one, one_insert]
    for n in (1, 4):
        for way in ways * 2:
            cpu, wall = time.process_time(), time.perf_counter()
            for _ in range(TRANSACTIONS):
                way(n)
            rows = TRANSACTIONS * n
            print(
                f"{way.__name__:<10} {n} row(s) per transaction: "
                f"{(time.process_time() - cpu) / rows * 1000:.3f} ms CPU / row, "
                f"{(time.perf_counter() - wall) / rows * 1000:.3f} ms wall / row"
            )
    db.dispose()


if __name__ == "__main__":
    main()
