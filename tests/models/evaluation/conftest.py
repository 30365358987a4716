"""Shared helpers for the evaluation tests: tiny image trees and a fake backbone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

SHARED_DATASETS = Path(__file__).resolve().parents[3] / ".." / "shared" / "datasets"


def write_png(path: Path, value: int, size: int = 8) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((size, size), value % 256, dtype=np.uint8)
    img[: size // 2, : size // 2] = (value * 7) % 256
    Image.fromarray(img).save(path)


class FakeBackbone:
    """A cheap deterministic 'CNN': 8x8 average pooling of each channel, flattened."""

    def __init__(self, identity: str = "fake-v1", image_size: int = 32) -> None:
        self.identity = identity
        self.image_size = image_size
        self.feature_dim = 3 * (image_size // 8) ** 2
        self.calls = 0
        self.rows = 0

    def embed(self, batch: torch.Tensor) -> np.ndarray:
        assert batch.ndim == 4 and batch.shape[1:] == (3, self.image_size, self.image_size)
        assert float(batch.min()) >= -1.0 and float(batch.max()) <= 1.0
        self.calls += 1
        self.rows += batch.shape[0]
        pooled = torch.nn.functional.avg_pool2d(batch, 8).flatten(1) + 1.0
        return pooled.numpy().astype(np.float32)


@pytest.fixture
def fake_backbone() -> FakeBackbone:
    return FakeBackbone()
