"""Tests for :mod:`models.fusion`: triplets -> backbone inputs per fusion -> pooled features."""

from __future__ import annotations

import numpy as np
import pytest

from models.fusion import ViewFusion, parse_view_fusion
from models.views import VIEW_FUSIONS, ViewTriplet


def triplet(seed: int, colour: bool = True) -> ViewTriplet:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(3, 32, 32, 3), dtype=np.uint8)
    grey = rng.integers(0, 256, size=(3, 32, 32), dtype=np.uint8)
    return ViewTriplet(views=grey, image_size=32, colour=rgb if colour else None)


@pytest.mark.parametrize("name", VIEW_FUSIONS)
def test_batch_shapes_and_range(name: str) -> None:
    fusion = ViewFusion(name)
    batch = fusion.batch([triplet(0), triplet(1)])
    assert tuple(batch.shape) == (2, fusion.views_per_triplet, 3, 32, 32)
    assert float(batch.min()) >= -1.0 and float(batch.max()) <= 1.0


def test_stacked_is_the_grey_views_as_channels() -> None:
    t = triplet(0)
    batch = ViewFusion("stacked").batch([t])
    np.testing.assert_allclose(batch[0, 0].numpy(), t.views / 127.5 - 1.0, atol=1e-6)


def test_per_view_grey_copies_each_view_to_three_channels() -> None:
    t = triplet(0)
    batch = ViewFusion("per-view-max").batch([t]).numpy()
    for v in range(3):
        for c in range(3):
            np.testing.assert_allclose(batch[0, v, c], t.views[v] / 127.5 - 1.0, atol=1e-6)


def test_per_view_colour_reads_the_colour_and_falls_back_to_grey() -> None:
    t = triplet(0)
    assert t.colour is not None
    batch = ViewFusion("per-view-mean-colour").batch([t]).numpy()
    for v in range(3):
        for c in range(3):
            np.testing.assert_allclose(
                batch[0, v, c], t.colour[v, :, :, c] / 127.5 - 1.0, atol=1e-6
            )
    # Without colour (a point cloud's depth views), the grey views copied: as grey decoded RGB.
    plain = triplet(0, colour=False)
    fusion = ViewFusion("per-view-max-colour")
    np.testing.assert_array_equal(
        fusion.batch([plain]).numpy(), ViewFusion("per-view-max").batch([plain]).numpy()
    )
    mixed = fusion.batch([t, plain]).numpy()
    np.testing.assert_array_equal(mixed[0], batch[0])
    np.testing.assert_array_equal(mixed[1], fusion.batch([plain]).numpy()[0])


def test_pool_max_mean_and_stacked() -> None:
    feats = np.arange(2 * 3 * 4, dtype=np.float32).reshape(6, 4)
    feats[1] = -feats[1]
    np.testing.assert_array_equal(
        ViewFusion("per-view-max").pool(feats, 2), feats.reshape(2, 3, 4).max(axis=1)
    )
    np.testing.assert_allclose(
        ViewFusion("per-view-mean-colour").pool(feats, 2), feats.reshape(2, 3, 4).mean(axis=1)
    )
    np.testing.assert_array_equal(ViewFusion("stacked").pool(feats[:2], 2), feats[:2])
    with pytest.raises(ValueError, match="expected 6 feature rows"):
        ViewFusion("per-view-max").pool(feats[:5], 2)


def test_unknown_fusions_and_bad_batches_are_refused() -> None:
    with pytest.raises(ValueError, match="known: stacked"):
        ViewFusion("colour")
    assert parse_view_fusion(" Per-View-Max ").name == "per-view-max"
    with pytest.raises(ValueError, match="empty batch"):
        ViewFusion("stacked").batch([])
    small = ViewTriplet(views=np.zeros((3, 32, 32), np.uint8), image_size=32)
    large = ViewTriplet(views=np.zeros((3, 64, 64), np.uint8), image_size=64)
    with pytest.raises(ValueError, match="different image sizes"):
        ViewFusion("per-view-max").batch([small, large])
