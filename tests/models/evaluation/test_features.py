"""Features are computed once per (dataset, backbone identity) and served from the cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.evaluation.features import cache_key, dataset_features, default_cache_dir
from models.evaluation.synthetic import synthetic_dataset

from .conftest import FakeBackbone


def test_cache_hit_embeds_nothing(tmp_path: Path, fake_backbone: FakeBackbone) -> None:
    ds = synthetic_dataset(3, 3)
    first = dataset_features(ds, fake_backbone, "stacked", cache_dir=tmp_path, progress=False)
    assert not first.cache_hit and fake_backbone.rows == len(ds.samples)
    calls = fake_backbone.calls
    for _ in range(3):  # a multi-trial run asks again and again
        again = dataset_features(ds, fake_backbone, "stacked", cache_dir=tmp_path, progress=False)
        assert again.cache_hit
        assert np.array_equal(again.features, first.features)
    assert fake_backbone.calls == calls
    tr = again.by_category("train")
    assert sorted(tr) == ds.categories and all(len(v) == 2 for v in tr.values())


def test_per_view_kind_embeds_each_view_and_max_pools(
    tmp_path: Path, fake_backbone: FakeBackbone
) -> None:
    ds = synthetic_dataset(2, 2)
    fs = dataset_features(ds, fake_backbone, "per-view-max", cache_dir=tmp_path, progress=False)
    assert fake_backbone.rows == 3 * len(ds.samples)
    views = ds.samples[0].render(32).astype(np.float32) / 127.5 - 1
    singles = np.stack([np.repeat(v[None], 3, 0) for v in views])
    import torch

    expected = FakeBackbone().embed(torch.from_numpy(singles)).max(0)
    assert np.allclose(fs.features[0], expected)


def test_key_depends_on_backbone_dataset_and_kind(tmp_path: Path) -> None:
    ds = synthetic_dataset(3, 3)
    k = cache_key(ds, "a", 32, "stacked")
    assert k != cache_key(ds, "b", 32, "stacked")
    assert k != cache_key(ds, "a", 64, "stacked")
    assert k != cache_key(ds, "a", 32, "per-view-max")
    assert k != cache_key(synthetic_dataset(3, 4), "a", 32, "stacked")
    other = FakeBackbone(identity="other-weights")
    dataset_features(ds, FakeBackbone(), "stacked", cache_dir=tmp_path, progress=False)
    dataset_features(ds, other, "stacked", cache_dir=tmp_path, progress=False)
    assert other.calls > 0  # another identity is a miss


def test_cache_dir_from_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("DEN3D_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("DEN3D_CACHE_DIR")
    assert default_cache_dir() == Path.home() / ".cache" / "den3d" / "features"


def test_max_and_mean_pooling_share_one_embedding(
    tmp_path: Path, fake_backbone: FakeBackbone
) -> None:
    ds = synthetic_dataset(2, 2)
    maxed = dataset_features(ds, fake_backbone, "per-view-max", cache_dir=tmp_path, progress=False)
    calls = fake_backbone.calls
    mean = dataset_features(ds, fake_backbone, "per-view-mean", cache_dir=tmp_path, progress=False)
    assert mean.cache_hit and fake_backbone.calls == calls
    assert not np.array_equal(mean.features, maxed.features)
    assert (maxed.features >= mean.features - 1e-6).all()
