"""Probe: what the worker's per-job queries cost on a SQLite database at 1,000 categories.

SQLite stores a row's columns in order and a large blob in a chain of overflow pages; a query
that reads a column *after* the blob (``examples.split`` after ``views`` and ``features``,
``model_versions.decision`` after ``head`` and ``novelty``) walks that chain for every row it
looks at, unless an index covers every column the query needs. This builds such a database
(through the repositories, no hand-written SQL), then times the queries a learn job runs.

    .venv/bin/python docs/bench/sqlite_scan_cost.py [--categories 1000] [--versions 30]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from storage import category_repository, example_repository, model_repository
from storage.db import make_engine, make_session_factory, run_migrations
from storage.example_repository import NewExample
from storage.features import encode_features

IDENTITY = "probe"
DIM = 1280


def build(path: Path, categories: int, per_category: int, versions: int, blob_mb: float) -> None:
    engine = make_engine(f"sqlite:///{path}")
    run_migrations(engine)
    sessions = make_session_factory(engine)
    rng = np.random.default_rng(0)
    views = os.urandom(60_000)  # a PNG triplet is tens of KB
    with sessions.begin() as session:
        for c in range(categories):
            category = category_repository.get_or_create(session, f"cat-{c:04d}")
            rows = [
                NewExample(
                    source="teach",
                    views=views,
                    views_media_type="image/png",
                    features=encode_features(rng.standard_normal(DIM).astype(np.float32)),
                    feature_dim=DIM,
                    feature_identity=IDENTITY,
                    split="val" if i < 2 else "train",
                )
                for i in range(per_category)
            ]
            example_repository.add_examples(session, category, rows)
    head = os.urandom(int(blob_mb * 2**20))
    with sessions.begin() as session:
        for _ in range(versions):
            v = model_repository.add_version(
                session, head, backbone_identity=IDENTITY, categories=["a", "b"],
                hidden_sizes=[1], params=1, novelty=head,
            )  # fmt: skip
        model_repository.set_active(session, v.version, "probe")
    with sessions.begin() as session:
        ids = example_repository.example_ids_by_category(session, IDENTITY, split="train")
        example_repository.mark_learned(session, [i for v in ids.values() for i in v], v.version)
    engine.dispose()


def timed(name: str, fn: Callable[[], object], repeat: int = 5) -> None:
    fn()  # warm the page cache: the benchmark measures CPU, not the disk
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    print(f"{name:<48} median {1000 * statistics.median(times):8.1f} ms")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--categories", type=int, default=1000)
    p.add_argument("--per-category", type=int, default=7, help="5 train + 2 held-out")
    p.add_argument("--versions", type=int, default=30, help="versions that keep their blobs")
    p.add_argument("--blob-mb", type=float, default=10.0, help="head and novelty blob size")
    p.add_argument("--db", help="reuse (or build and keep) this SQLite file")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.db) if args.db else Path(tmp) / "probe.db"
        if not path.exists():
            t0 = time.perf_counter()
            build(path, args.categories, args.per_category, args.versions, args.blob_mb)
            print(f"built {path.stat().st_size / 2**20:.0f} MB in {time.perf_counter() - t0:.1f} s")
        engine = make_engine(f"sqlite:///{path}")
        run_migrations(engine)  # the code's own revision: its indexes
        sessions = make_session_factory(engine)
        names = [f"cat-{c:04d}" for c in range(args.categories)]

        def ids_train() -> object:
            with sessions() as s:
                return example_repository.example_ids_by_category(
                    s, IDENTITY, names, learned_only=True, split="train"
                )

        def held_out() -> object:
            with sessions() as s:
                return example_repository.held_out_features(s, IDENTITY, per_category=2)

        def counts() -> object:
            with sessions() as s:
                return example_repository.counts_by_category(
                    s, IDENTITY, learned_only=True, split="train"
                )

        def prune() -> object:
            with sessions() as s:
                out = model_repository.prune_weights(s, keep_newest=args.versions + 5)
                s.rollback()
                return out

        def unpromoted() -> object:
            with sessions() as s:
                return model_repository.newest_unpromoted(s)

        def listing() -> object:
            with sessions() as s:
                return model_repository.list_versions(s, limit=50)

        timed("example_ids_by_category (all, train, learned)", ids_train)
        timed("held_out_features (2 per category)", held_out)
        timed("counts_by_category (train, learned)", counts)
        timed("prune_weights (nothing to prune)", prune)
        timed("newest_unpromoted", unpromoted)
        timed("list_versions (50)", listing)
        engine.dispose()


if __name__ == "__main__":
    main()
