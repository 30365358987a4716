"""Recognize request threads run torch's small ops on one thread when ONNX Runtime embeds."""

from __future__ import annotations

import threading
from types import SimpleNamespace
from typing import Any

import pytest
import torch

from service.core import Den3dService
from service.settings import Settings


def _threads_after_limit(runtime: str, wanted: int | None) -> tuple[int, int]:
    """(torch threads in a fresh thread before, after) ``_limit_request_threads``."""
    fake: Any = SimpleNamespace(
        settings=SimpleNamespace(request_torch_threads=wanted),
        backbone=SimpleNamespace(runtime=runtime),
    )
    seen: list[int] = []

    def request() -> None:
        before = torch.get_num_threads()
        try:
            Den3dService._limit_request_threads(fake)
            seen.extend([before, torch.get_num_threads()])
            Den3dService._limit_request_threads(fake)  # once per thread: a no-op now
        finally:
            torch.set_num_threads(before)

    t = threading.Thread(target=request)
    t.start()
    t.join(timeout=30)
    return seen[0], seen[1]


@pytest.mark.parametrize("runtime", ["onnxruntime", "onnxruntime-int8-static"])
def test_onnx_runtime_request_threads_use_the_setting(runtime: str) -> None:
    _, after = _threads_after_limit(runtime, 1)
    assert after == 1


@pytest.mark.parametrize(("runtime", "wanted"), [("eager", 1), ("onnxruntime", None)])
def test_a_torch_backbone_or_no_setting_keeps_torchs_threads(
    runtime: str, wanted: int | None
) -> None:
    before, after = _threads_after_limit(runtime, wanted)
    assert after == before


def test_the_setting_defaults_to_one_and_refuses_zero() -> None:
    assert Settings().request_torch_threads == 1
    assert Settings(request_torch_threads=None).request_torch_threads is None
    with pytest.raises(ValueError, match="request_torch_threads"):
        Settings(request_torch_threads=0)
