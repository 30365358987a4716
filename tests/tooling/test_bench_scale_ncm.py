"""``den3d bench scale``'s class-mean figure: the rows it reads from the benchmark's database
and the rule it scores them with."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from storage import category_repository, example_repository, recognition_repository
from storage.db import make_session_factory
from storage.features import encode_features
from tests.storage.builders import IDENTITY, OTHER_IDENTITY, add_one_version, new_example
from tests.support.db import migrated_engine, sqlite_url
from tooling.bench.scale import TripletAnswer, _ncm_top1, _ratios, ncm_right


def test_ncm_scores_cosine_to_the_means_of_unit_length_rows() -> None:
    # a's rows point along x and along y: the mean of the unit rows is the diagonal, the raw
    # mean nearly x (the long row outweighs the short one); b points just above x.
    train = {
        "a": np.array([[10.0, 0.0], [0.0, 0.1]], np.float32),
        "b": np.array([[1.0, 0.3]], np.float32),
    }
    x = np.array([[0.6, 0.8], [3.0, 0.9], [-1.0, 0.0]], np.float32)
    assert ncm_right(train, x, ["a", "b", "b"]) == [True, True, False]

    def cosine(u: np.ndarray, v: np.ndarray) -> float:
        return float(u @ v / np.linalg.norm(u) / np.linalg.norm(v))

    # with the raw mean of a's rows the first row would have gone to b
    assert cosine(x[0], train["a"].mean(0)) < cosine(x[0], train["b"][0])


@pytest.fixture
def bench_db(tmp_path: Path) -> Iterator[tuple[Path, dict[str, str]]]:
    """A benchmark-like database: learned training rows, a held-out and a pending row that
    would change the answer were they read, and stored recognitions (their ids by name)."""
    url = sqlite_url(tmp_path, "bench.db")
    with migrated_engine(url) as engine, make_session_factory(engine).begin() as session:
        version = add_one_version(session)

        def teach(
            name: str, *rows: list[float], split: str = "train", learned: bool = True
        ) -> None:
            category = category_repository.get_or_create(session, name)
            examples = example_repository.add_examples(
                session,
                category,
                [new_example(np.array(r, np.float32), split=split) for r in rows],
            )
            if learned:
                example_repository.mark_learned(session, [e.id for e in examples], version)

        teach("obj1", [1.0, 0.0], [2.0, 0.0])
        teach("obj2", [0.0, 1.0])
        teach("obj1-v1", [-1.0, 0.0])
        # Were these read, obj2's mean would lean to x and take the first test row from obj1.
        teach("obj2", [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], split="val")
        teach("obj2", [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], learned=False)

        def recognized(vector: list[float], identity: str = IDENTITY) -> str:
            return recognition_repository.add(
                session,
                features=encode_features(np.array(vector, np.float32)),
                feature_dim=2,
                feature_identity=identity,
                label="whatever den answered",
                confidence=0.5,
                model_version=version,
            ).id

        ids = {
            "obj1": recognized([1.0, 0.2]),
            "obj1-v1": recognized([-1.0, 0.1]),
            "obj2": recognized([0.1, 1.0]),
            "obj2 looks like obj1": recognized([1.0, 0.1]),
            "other pipeline": recognized([0.0, 1.0], OTHER_IDENTITY),
        }
    yield tmp_path / "bench.db", ids


def test_ncm_reads_the_learned_training_rows_and_the_recognitions_features(
    bench_db: tuple[Path, dict[str, str]],
) -> None:
    db_path, ids = bench_db
    tested = [
        TripletAnswer("obj1", real=True, den_right=True, recognition_id=ids["obj1"]),
        TripletAnswer("obj1-v1", real=False, den_right=True, recognition_id=ids["obj1-v1"]),
        TripletAnswer("obj2", real=True, den_right=False, recognition_id=ids["obj2"]),
        TripletAnswer("obj2", True, True, ids["obj2 looks like obj1"]),
        TripletAnswer("obj1", real=True, den_right=True, recognition_id=None),  # not kept
        TripletAnswer("obj2", real=True, den_right=True, recognition_id="pruned-or-dropped"),
    ]
    figures = _ncm_top1(db_path, tested, wait_s=0.0)
    assert figures == {
        "ncm_top1_percent": 75.0,  # 3 of the 4 stored: the last looks like obj1
        "ncm_top1_real_percent": 66.7,  # obj1 and obj2 right, obj2-like-obj1 wrong
        "ncm_test_triplets": 4,
        "ncm_train_rows": 4,  # obj1's two, obj2's one learned, obj1-v1's: no val, no pending
    }


def test_ncm_refuses_recognitions_of_two_feature_pipelines(
    bench_db: tuple[Path, dict[str, str]],
) -> None:
    db_path, ids = bench_db
    tested = [
        TripletAnswer("obj1", True, True, ids["obj1"]),
        TripletAnswer("obj2", True, True, ids["other pipeline"]),
    ]
    with pytest.raises(SystemExit, match="mix feature pipelines"):
        _ncm_top1(db_path, tested, wait_s=0.0)


def test_scale_ratios_put_den_beside_the_class_mean_at_every_milestone() -> None:
    def row(n: int, den: float, ncm: float) -> dict[str, float]:
        return {
            "categories": n,
            "top1_percent": den,
            "top1_real_percent": den,
            "ncm_top1_percent": ncm,
            "ncm_top1_real_percent": ncm - 1,
        }

    ratios = _ratios([row(10, 100.0, 100.0), row(50, 97.5, 99.0)])
    assert ratios["top1_minus_ncm_points_10"] == 0.0
    assert ratios["top1_minus_ncm_points_50"] == -1.5
    assert ratios["top1_real_minus_ncm_points_50"] == -0.5
