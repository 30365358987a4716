"""``DEN3D_TEST_REQUIRE_DATASETS``: a missing dataset skips a test, or fails it in CI."""

from __future__ import annotations

import pytest

from tests.conftest import REQUIRE_DATASETS_ENV, require_datasets


def test_a_missing_dataset_skips_loudly(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(REQUIRE_DATASETS_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match=r"DATASET MISSING: .*no-such-set"):
        require_datasets("coil-20", "no-such-set")


def test_a_missing_dataset_fails_when_required(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(REQUIRE_DATASETS_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match=r"DATASET MISSING: .*no-such-set"):
        require_datasets("no-such-set")
