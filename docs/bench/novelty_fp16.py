"""What storing a version's novelty bank in float16 changes (in float32 the bank was 20.7 of a
version's 27.8 MB at 1,000 categories).

Takes a den3d SQLite database (e.g. one ``den3d bench scale`` built), fits the active
version's novelty model on its stored examples twice, with the bank kept in float32 and
rounded to float16 as versions now store it, and scores every held-out row with both: the
largest score difference, and how many known / unknown answers flip at each model's threshold.

    .venv/bin/python docs/bench/novelty_fp16.py --db PATH
"""

from __future__ import annotations

import argparse
from unittest import mock

import numpy as np

from models import novelty
from models.novelty import NoveltyModel, NoveltyParams
from storage import example_repository, model_repository
from storage.db import make_engine, make_session_factory


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--db", required=True, help="a den3d SQLite file")
    args = p.parse_args()
    sessions = make_session_factory(make_engine(f"sqlite:///{args.db}"))
    with sessions() as session:
        active = model_repository.get_active(session)
        assert active is not None, "no active version"
        version = model_repository.get_version(session, active.version)
        categories = list(version.categories)
        identity = version.backbone_identity
        train = example_repository.example_ids_by_category(session, identity, split="train")
        picked = [i for c in categories for i in train.get(c, [])[:16]]
        rows = example_repository.load_features(session, picked)
        held = example_repository.held_out_features(session, identity, per_category=2)
    features = {c: rows[c] for c in categories if c in rows}
    queries = np.concatenate([held[c] for c in sorted(held)])
    rounded = NoveltyModel.fit(features, NoveltyParams())
    with mock.patch.object(novelty, "_as_stored", lambda bank: bank):
        exact = NoveltyModel.fit(features, NoveltyParams())
    a, b = exact.score(queries), rounded.score(queries)
    flips = int(((a <= exact.threshold) != (b <= rounded.threshold)).sum())
    print(f"categories {len(features)}, banked rows {len(exact.bank)}, held-out rows {len(a)}")
    print(f"bank bytes float32 {exact.bank.nbytes / 2**20:.1f} MB, float16 "
          f"{exact.bank.astype(np.float16).nbytes / 2**20:.1f} MB")  # fmt: skip
    print(f"threshold float32 {exact.threshold:.6f}, float16 {rounded.threshold:.6f}")
    print(
        f"largest score difference {np.abs(a - b).max():.2e}, median {np.median(np.abs(a - b)):.2e}"
    )
    print(f"known/unknown answers that flip: {flips} of {len(a)}")


if __name__ == "__main__":
    main()
