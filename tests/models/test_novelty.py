"""models/novelty.py: calibrated "I don't know" on synthetic feature clusters."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest

from models import novelty
from models.errors import HeadFormatError, LearningError
from models.novelty import (
    MIN_CALIBRATION_ROWS,
    NoveltyModel,
    NoveltyParams,
    _class_sums,
    _two_means,
)

DIM = 64


def clusters(n_classes: int, per_class: int, seed: int, spread: float = 0.35) -> dict:
    """Unit-norm-ish class centres in DIM-d plus isotropic noise: one dict per call."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_classes, DIM))
    return {
        f"c{i}": centres[i]
        + spread * rng.normal(size=(per_class, DIM)) * np.linalg.norm(centres[i]) / np.sqrt(DIM)
        for i in range(n_classes)
    }


def split(data: dict, held: int) -> tuple[dict, dict]:
    return {k: v[held:] for k, v in data.items()}, {k: v[:held] for k, v in data.items()}


@pytest.mark.parametrize("kind", ["knn", "ncm"])
def test_calibration_holds_on_examples_it_never_saw(kind: str) -> None:
    data = clusters(10, 60, seed=1)
    taught, held = split(data, 30)
    params = NoveltyParams(kind=kind, target_rate=0.1, bank_per_category=32)  # type: ignore[arg-type]
    model = NoveltyModel.fit(taught, params)
    assert model.calibration.calibrated and model.calibration.rows == 300
    unseen_known = np.concatenate(list(held.values()))
    false_unknown = 1.0 - model.is_known(unseen_known).mean()
    # Split-half calibration holds out a whole region of each category, so on exchangeable
    # data it is conservative: never more false unknowns than the target (plus noise).
    assert false_unknown <= 0.1 + 0.03, false_unknown
    assert abs((model.calibration.achieved_rate or 0) - 0.1) < 0.02


@pytest.mark.parametrize("kind", ["knn", "ncm"])
def test_never_taught_categories_are_flagged_from_two_categories(kind: str) -> None:
    data = clusters(6, 40, seed=2)
    taught = {k: data[k] for k in ("c0", "c1")}
    model = NoveltyModel.fit(taught, NoveltyParams(kind=kind))  # type: ignore[arg-type]
    novel = np.concatenate([data[k] for k in ("c2", "c3", "c4", "c5")])
    assert (~model.is_known(novel)).mean() > 0.95
    scores_known = model.score(np.concatenate(list(clusters(6, 40, seed=2).values())[:2]))
    assert scores_known.max() < 2.0 and scores_known.min() >= -1e-6


@pytest.mark.parametrize("kind", ["knn", "ncm"])
def test_held_out_scores_are_the_brute_force_ones(kind: str) -> None:
    """Each half of a category is scored against the bank without that half."""
    data = clusters(3, 7, seed=3)
    model = NoveltyModel.fit(data, NoveltyParams(kind=kind, target_rate=0.2))  # type: ignore[arg-type]
    bank, labels = model.bank, model.bank_labels
    brute = []
    for c in range(3):
        members = np.flatnonzero(labels == c)
        halves = _two_means(bank[members])
        for h in (0, 1):
            out = members[halves == h]
            keep = np.setdiff1d(np.arange(len(bank)), out)
            for i in out:
                if kind == "knn":
                    brute.append(1.0 - float((bank[keep] @ bank[i]).max()))
                else:
                    cos = []
                    for k in range(3):
                        rows = bank[keep][labels[keep] == k]
                        mean = rows.mean(axis=0)
                        cos.append(float(bank[i] @ (mean / np.linalg.norm(mean))))
                    brute.append(1.0 - max(cos))
    rank = int(np.ceil((len(brute) + 1) * 0.8))
    assert model.calibration.rows == len(brute) == 21
    assert model.threshold == pytest.approx(sorted(brute)[rank - 1], abs=1e-5)


def test_calibration_is_not_fooled_by_near_duplicate_views() -> None:
    """Views taught a few degrees apart: leave-one-out would keep each one's twin and set the
    threshold far below what a new viewpoint scores; the split-half one does not."""
    rng = np.random.default_rng(7)
    centres = rng.normal(size=(3, DIM))
    taught, new_views = {}, []
    for i, centre in enumerate(centres):
        path = centre + np.cumsum(rng.normal(size=(12, DIM)) * 0.15, axis=0)  # a viewing arc
        taught[f"c{i}"] = np.repeat(path[:8], 2, axis=0) + rng.normal(size=(16, DIM)) * 0.01
        new_views.append(path[8:])  # further along the arc: never taught
    model = NoveltyModel.fit(taught, NoveltyParams(target_rate=0.05))
    assert model.is_known(np.concatenate(new_views)).mean() >= 0.5


def test_singletons_only_are_uncalibrated_and_use_the_fallback() -> None:
    data = {f"c{i}": np.random.default_rng(i).normal(size=(1, DIM)) for i in range(8)}
    model = NoveltyModel.fit(data, NoveltyParams(fallback_threshold=0.4))
    assert not model.calibration.calibrated and model.calibration.rows == 0
    assert 0.0 < model.threshold <= 0.4 and model.calibration.achieved_rate is None
    assert model.is_known(data["c0"]).all()  # a taught example is known
    far = np.random.default_rng(99).normal(size=(20, DIM))
    assert (~model.is_known(far)).mean() > 0.8
    assert MIN_CALIBRATION_ROWS > 0


def test_the_bank_is_bounded_per_category() -> None:
    data = clusters(4, 100, seed=5)
    model = NoveltyModel.fit(data, NoveltyParams(bank_per_category=16))
    assert len(model.bank) == 64 and np.bincount(model.bank_labels).tolist() == [16] * 4


def test_round_trip_and_refusals() -> None:
    model = NoveltyModel.fit(clusters(3, 10, seed=6))
    again = NoveltyModel.from_bytes(model.to_bytes())
    x = np.random.default_rng(0).normal(size=(5, DIM))
    np.testing.assert_array_equal(again.score(x), model.score(x))
    assert again.describe() == model.describe() and again.categories == model.categories
    for bad in (b"", b"garbage", model.to_bytes()[:-10]):
        with pytest.raises(HeadFormatError):
            NoveltyModel.from_bytes(bad)
    with pytest.raises(LearningError, match="dimensions"):
        model.score(np.zeros((1, DIM + 1)))
    with pytest.raises(LearningError):
        NoveltyModel.fit({})
    with pytest.raises(ValueError):
        NoveltyParams(target_rate=0.0)


@pytest.mark.parametrize("kind", ["knn", "ncm"])
def test_leave_one_out_calibration_meets_the_target_on_instance_like_data(kind: str) -> None:
    """Exchangeable examples (new instances like the taught ones): leave-one-out holds the
    target, while split-half is conservative (fewer false unknowns, fewer flagged objects)."""
    data = clusters(10, 60, seed=7)
    taught, held = split(data, 30)
    unseen_known = np.concatenate(list(held.values()))
    rates = {}
    for rule in ("split", "leave-one-out"):
        params = NoveltyParams(
            kind=kind,  # type: ignore[arg-type]
            target_rate=0.1,
            bank_per_category=30,
            calibration=rule,
        )
        model = NoveltyModel.fit(taught, params)
        assert model.describe()["calibration_rule"] == rule
        rates[rule] = 1.0 - model.is_known(unseen_known).mean()
    assert abs(rates["leave-one-out"] - 0.1) < 0.05, rates
    assert rates["split"] < rates["leave-one-out"], rates


def test_the_calibration_rule_round_trips_and_old_blobs_read_as_split() -> None:
    import json as _json

    model = NoveltyModel.fit(clusters(3, 10, seed=8), NoveltyParams(calibration="leave-one-out"))
    assert NoveltyModel.from_bytes(model.to_bytes()).calibration.rule == "leave-one-out"
    # A blob written before the rule existed has no calibration_rule: it was split-half.
    blob = model.to_bytes()
    n = int.from_bytes(blob[:8], "little")
    header = _json.loads(blob[8 : 8 + n])
    meta = _json.loads(header["__metadata__"]["den3d"])
    del meta["calibration_rule"]
    from safetensors.numpy import save

    old = save(
        {"bank": model.bank, "bank_labels": model.bank_labels},
        metadata={"den3d": _json.dumps(meta, sort_keys=True)},
    )
    assert NoveltyModel.from_bytes(old).calibration.rule == "split"
    with pytest.raises(ValueError, match="calibration"):
        NoveltyParams(calibration="bogus")  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["knn", "ncm"])
def test_a_large_bank_calibrates_on_a_bounded_draw_of_its_rows(kind: str) -> None:
    # Scoring every banked row against every other is quadratic in the bank; past
    # max_calibration_rows a seeded draw of rows is scored (each against the whole bank).
    data = clusters(40, 16, seed=5)
    full = NoveltyModel.fit(data, NoveltyParams(kind=kind, max_calibration_rows=10**9))  # type: ignore[arg-type]
    capped = NoveltyModel.fit(data, NoveltyParams(kind=kind, max_calibration_rows=256))  # type: ignore[arg-type]
    again = NoveltyModel.fit(data, NoveltyParams(kind=kind, max_calibration_rows=256))  # type: ignore[arg-type]
    assert full.calibration.rows == 640 and capped.calibration.rows == 256
    assert capped.threshold == again.threshold  # seeded: the same draw every time
    assert abs(capped.threshold - full.threshold) < 0.02
    assert np.array_equal(capped.bank, full.bank)  # the bank itself is not cut
    default = NoveltyModel.fit(data, NoveltyParams(kind=kind))  # type: ignore[arg-type]
    assert default.threshold == full.threshold  # a bank under the default cap: every row
    with pytest.raises(ValueError, match="max_calibration_rows"):
        NoveltyParams(max_calibration_rows=0)


def test_class_sums_match_a_plain_accumulation() -> None:
    rng = np.random.default_rng(7)
    bank = rng.normal(size=(50, 8)).astype(np.float32)
    labels = rng.integers(0, 6, size=50).astype(np.int32)
    labels[labels == 3] = 4  # category 3 has no rows
    sums, counts = _class_sums(bank, labels, 7)
    expected = np.zeros((7, 8), dtype=np.float64)
    for row, label in zip(bank, labels, strict=True):
        expected[label] += row
    assert np.allclose(sums, expected, atol=1e-5)
    assert counts.tolist() == np.bincount(labels, minlength=7).tolist()
    assert not sums[3].any() and not sums[6].any()
    empty_sums, empty_counts = _class_sums(bank[:0], labels[:0], 3)
    assert empty_sums.shape == (3, 8) and not empty_counts.any()


def _ids(data: dict) -> dict:
    return {name: [f"{name}-{i}" for i in range(len(rows))] for name, rows in data.items()}


def test_blocks_survive_the_blob_with_their_halves_and_ids() -> None:
    data = clusters(4, 9, seed=11)
    model = NoveltyModel.fit(data, NoveltyParams(bank_per_category=6), ids=_ids(data))
    back = NoveltyModel.from_bytes(model.to_bytes())
    assert back.bank_ids == model.bank_ids and back.halves is not None
    for name, block in back.blocks().items():
        assert len(block.rows) == len(block.halves) == len(block.ids or ()) == 6
        assert set(block.halves.tolist()) == {0, 1}  # both halves of a split category
        own = back.bank[back.bank_labels == back.categories.index(name)]
        assert (block.rows == own).all()
        assert set(block.ids or ()) <= set(_ids(data)[name])  # the drawn 6 of 9, with their ids


def test_a_fit_from_kept_blocks_equals_a_fit_from_scratch_on_that_bank() -> None:
    # Keeping a category's block is the same model as banking its rows again; only the new
    # category is drawn and split.
    data = clusters(5, 7, seed=12)
    old = {k: data[k] for k in ("c0", "c1", "c2", "c3")}
    before = NoveltyModel.fit(old, NoveltyParams(), ids=_ids(old))
    kept = NoveltyModel.fit({**before.blocks(), "c4": data["c4"]}, NoveltyParams())
    scratch = NoveltyModel.fit(data, NoveltyParams())
    assert (kept.bank == scratch.bank).all() and (kept.halves == scratch.halves).all()
    # The same scores, up to float32 rounding: the kept rows' cosines came from other matrix
    # shapes, which BLAS may sum in another order (1-ulp differences on some CPUs).
    np.testing.assert_allclose(kept.held, scratch.held, rtol=0, atol=1e-6)
    assert kept.threshold == pytest.approx(scratch.threshold, abs=1e-6)
    assert kept.bank_ids is None  # c4 came without ids: the bank cannot vouch for them


def test_a_model_without_halves_offers_no_blocks_but_still_scores() -> None:
    model = NoveltyModel.fit(clusters(3, 5, seed=13), NoveltyParams())
    older = NoveltyModel(
        model.kind, model.categories, model.bank, model.bank_labels, model.calibration
    )
    back = NoveltyModel.from_bytes(older.to_bytes())  # a blob of the format before halves
    assert back.halves is None and back.blocks() == {}
    assert (back.score(model.bank) == model.score(model.bank)).all()


def test_a_blob_whose_halves_or_ids_do_not_match_is_refused() -> None:
    data = clusters(3, 5, seed=14)
    model = NoveltyModel.fit(data, NoveltyParams(), ids=_ids(data))
    model.halves = model.halves[:-1] if model.halves is not None else None
    with pytest.raises(HeadFormatError, match="halves"):
        NoveltyModel.from_bytes(model.to_bytes())
    model = NoveltyModel.fit(data, NoveltyParams(), ids=_ids(data))
    model.bank_ids = (model.bank_ids or [])[:-1]
    with pytest.raises(HeadFormatError, match="ids"):
        NoveltyModel.from_bytes(model.to_bytes())


def test_ids_must_match_the_rows() -> None:
    with pytest.raises(LearningError, match="rows"):
        NoveltyModel.fit({"a": np.ones((3, DIM)), "b": np.ones((2, DIM))}, ids={"a": ["x"]})


@pytest.mark.parametrize("rule", ["split", "leave-one-out"])
def test_knn_held_out_scores_are_the_brute_force_ones_past_the_row_cap(rule: str) -> None:
    # More rows than max_calibration_rows: the drawn rows, each against the bank without its
    # group, looked up per group.
    data = clusters(30, 6, seed=15)
    params = NoveltyParams(calibration=rule, max_calibration_rows=50)  # type: ignore[arg-type]
    model = NoveltyModel.fit(data, params)
    bank, labels, halves = model.bank, model.bank_labels, model.halves
    assert halves is not None
    group = labels * 2 + halves if rule == "split" else np.arange(len(bank)) + 10**6
    brute = sorted(1.0 - float((bank[group != group[i]] @ bank[i]).max()) for i in range(len(bank)))
    assert model.calibration.rows == 50  # the cap applied
    # Scored against every row (cap above the bank), the threshold is the brute-force quantile.
    full = NoveltyModel.fit(data, NoveltyParams(calibration=rule))  # type: ignore[arg-type]
    rank = int(np.ceil((len(brute) + 1) * 0.95))
    assert full.threshold == pytest.approx(brute[rank - 1], abs=1e-5)


def _brute_held_out(model: NoveltyModel, rule: str) -> np.ndarray:
    """Every scored row's held-out score from scratch, on the model's own bank."""
    bank, labels, halves = model.bank, model.bank_labels, model.halves
    assert halves is not None and model.held is not None
    n = len(model.categories)
    group = labels * 2 + halves if rule == "split" else np.arange(len(bank)) + 10**6
    out = np.full(len(bank), np.nan)
    for i in np.flatnonzero(~np.isnan(model.held)):
        others = group != group[i]
        if model.kind == "knn":
            out[i] = 1.0 - float((bank[others] @ bank[i]).max())
        else:
            means = []
            for c in range(n):
                rows = bank[others & (labels == c)]
                mean = rows.mean(axis=0)
                means.append(mean / np.linalg.norm(mean))
            out[i] = 1.0 - float((np.stack(means) @ bank[i]).max())
    return out


@pytest.mark.parametrize("kind", ["knn", "ncm"])
@pytest.mark.parametrize("rule", ["split", "leave-one-out"])
def test_a_fit_from_kept_blocks_scores_only_what_changed_and_equals_scratch(
    kind: str, rule: str
) -> None:
    # The next version keeps 5 categories' blocks, redraws a refined one (c0: its old rows
    # are gone, so rows whose score came from them are scored again) and adds two: every held
    # -out score equals the from-scratch one on the new bank, past the row cap.
    data = clusters(8, 9, seed=16)
    params = NoveltyParams(
        kind=kind, calibration=rule, bank_per_category=6, max_calibration_rows=25
    )  # type: ignore[arg-type]
    first = NoveltyModel.fit({k: data[k] for k in [f"c{i}" for i in range(6)]}, params, seed=1)
    assert first.held is not None and (~np.isnan(first.held)).sum() == 25
    blocks = first.blocks()
    refined = clusters(8, 9, seed=17)["c0"]
    scored_from_scratch: list[int] = []
    real = novelty._held_out_scores

    def counting(*args: object) -> object:
        scored_from_scratch.append(len(args[-1]))  # type: ignore[arg-type]
        return real(*args)  # type: ignore[arg-type]

    with mock.patch.object(novelty, "_held_out_scores", counting):
        second = NoveltyModel.fit(
            {**blocks, "c0": refined, "c6": data["c6"], "c7": data["c7"]}, params, seed=2
        )
    assert 0 < scored_from_scratch[0] < 25  # the rest were carried and only compared to new rows
    assert second.held is not None and (~np.isnan(second.held)).sum() == 25
    brute = _brute_held_out(second, rule)
    scored = ~np.isnan(second.held)
    assert np.allclose(second.held[scored], brute[scored], atol=1e-5)
    assert second.calibration.rows == 25
    # the blob keeps what the next fit needs, and a third fit from it is exact too
    back = NoveltyModel.from_bytes(second.to_bytes())
    third = NoveltyModel.fit({**back.blocks(), "c8": clusters(9, 9, seed=18)["c8"]}, params)
    assert np.allclose(
        third.held[~np.isnan(third.held)],
        _brute_held_out(third, rule)[~np.isnan(third.held)],
        atol=1e-5,
    )  # type: ignore[index]


def test_a_float32_bank_of_an_older_version_is_rounded_when_its_blocks_are_kept() -> None:
    data = clusters(3, 5, seed=19)
    exact = NoveltyModel.fit(data, NoveltyParams())
    with mock.patch.object(novelty, "_half", lambda rows: rows.astype(np.float32)):
        old_blob = exact.to_bytes()  # as versions stored banks before float16
    back = NoveltyModel.from_bytes(old_blob)
    assert not back.stored_exact and NoveltyModel.from_bytes(exact.to_bytes()).stored_exact
    for name, block in back.blocks().items():
        assert (block.rows == block.rows.astype(np.float16).astype(np.float32)).all(), name
    # and a fitted bank round-trips through its blob bit for bit
    assert (NoveltyModel.from_bytes(exact.to_bytes()).bank == exact.bank).all()
