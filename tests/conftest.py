"""Shared fixtures: the real backbone (loaded once per session) and dataset paths."""

from __future__ import annotations

from pathlib import Path

import pytest

from models.backbone import Backbone, build_backbone

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
COIL20 = SHARED / "coil-20"


@pytest.fixture(scope="session")
def backbone() -> Backbone:
    """EfficientNet-Lite0 with the packaged ImageNet weights (the service's default)."""
    return build_backbone("efficientnet-lite0", image_size=128, num_threads=2)


@pytest.fixture(scope="session")
def coil20() -> Path:
    if not (COIL20 / "obj1__0.png").exists():
        pytest.skip(f"COIL-20 not found at {COIL20}")
    return COIL20


def coil20_triplet(root: Path, obj: int, start: int) -> list[bytes]:
    """View triplet of COIL-20 object ``obj`` starting at view index ``start`` (0..23)."""
    return [(root / f"obj{obj}__{start + k}.png").read_bytes() for k in (0, 24, 48)]
