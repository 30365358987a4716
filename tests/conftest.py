"""Shared fixtures: the real backbone (loaded once per session) and dataset paths.

Tests that read ``../shared/datasets`` are marked ``dataset`` (``@pytest.mark.dataset`` with the
folders they need, default ``coil-20``; using the ``coil20`` fixture marks a test too). Where a
folder is missing they skip, loudly; with ``DEN3D_TEST_REQUIRE_DATASETS=1`` (set by ``.ci/run``)
they fail instead, so a CI machine without the datasets cannot pass by skipping.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from models.backbone import Backbone, build_backbone

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
COIL20 = SHARED / "coil-20"

#: Set to 1 (e.g. in CI) to fail instead of skipping when a dataset a test needs is missing.
REQUIRE_DATASETS_ENV = "DEN3D_TEST_REQUIRE_DATASETS"

#: A file each dataset folder must hold to count as present.
_PROBES = {"coil-20": "obj1__0.png", "coil-100": "obj1__0.png"}


def datasets_required() -> bool:
    return os.environ.get(REQUIRE_DATASETS_ENV, "").strip().lower() in ("1", "true", "yes")


def require_datasets(*names: str) -> None:
    """Skip the running test (fail under ``DEN3D_TEST_REQUIRE_DATASETS=1``) unless every named
    folder of ``../shared/datasets`` is there."""
    missing = [n for n in names if not (SHARED / n / _PROBES.get(n, "")).exists()]
    if not missing:
        return
    reason = (
        f"DATASET MISSING: {', '.join(missing)} not found under {SHARED}; "
        f"set {REQUIRE_DATASETS_ENV}=1 to make this a failure"
    )
    if datasets_required():
        pytest.fail(reason)
    pytest.skip(reason)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "coil20" in getattr(item, "fixturenames", ()) and not item.get_closest_marker("dataset"):
            item.add_marker(pytest.mark.dataset("coil-20"))


def pytest_runtest_setup(item: pytest.Item) -> None:
    marker = item.get_closest_marker("dataset")
    if marker is not None:
        require_datasets(*(marker.args or ("coil-20",)))


@pytest.fixture(scope="session")
def backbone() -> Backbone:
    """EfficientNet-Lite0 with the packaged ImageNet weights and the service's default view
    fusion, so in-process services, workers and subprocesses started with default settings
    all compute the same feature identity."""
    from service.settings import Settings

    fusion = str(Settings.model_fields["view_fusion"].default)
    return build_backbone("efficientnet-lite0", image_size=128, num_threads=2, fusion=fusion)


@pytest.fixture(scope="session")
def coil20() -> Path:
    require_datasets("coil-20")
    return COIL20


def coil20_triplet(root: Path, obj: int, start: int) -> list[bytes]:
    """View triplet of COIL-20 object ``obj`` starting at view index ``start`` (0..23)."""
    return [(root / f"obj{obj}__{start + k}.png").read_bytes() for k in (0, 24, 48)]
