"""Feature identities: the string naming the exact function a backbone computes (architecture,
weights hash, preprocessing, input scaling, and the runtime when it changes the features), and
:func:`backbone_identity`, which gives it without building the network."""

from __future__ import annotations

import hashlib

import torch

from models.backbone import runtimes
from models.backbone.architectures import (
    ARCHITECTURES,
    DEFAULT_BACKBONE,
    _check_image_size,
    parse_backbone_spec,
)
from models.backbone.runtimes import (
    _CALIBRATION_NAME,
    RUNTIMES,
    _unknown_runtime,
    resolve_runtime,
)
from models.backbone.weights import _read_checked_weights
from models.errors import BackboneUnavailableError
from models.fusion import DEFAULT_VIEW_FUSION, ViewFusion


def backbone_identity(
    spec: str = DEFAULT_BACKBONE,
    *,
    image_size: int = 128,
    runtime: str | None = None,
    preprocessing: str | None = None,
    fusion: str = DEFAULT_VIEW_FUSION,
) -> tuple[str, int]:
    """``(identity, feature_dim)`` that :func:`build_backbone` would give, without building it.

    For processes that label features but never embed (the learning worker): it reads and
    hashes the weights file (checking the bundled file's SHA-256) but builds no network, which
    saves seconds of start-up and ~50 MB RSS while it is held (the worker's peak fell by ~10 MB:
    learning reuses freed memory). A file that is not a loadable state dict is only noticed by
    :func:`build_backbone`.
    """
    _check_image_size(image_size)
    runtime = resolve_runtime(runtime)
    if runtime is not None and runtime not in RUNTIMES:
        raise _unknown_runtime(runtime)
    view_fusion = _fusion(fusion)
    name, path = parse_backbone_spec(spec)
    _, digest, _ = _read_checked_weights(name, path)
    if preprocessing is None:
        from models.views import preprocessing_identity

        preprocessing = preprocessing_identity(image_size, view_fusion.name)
    arch = ARCHITECTURES[name]
    identity = _base_identity(name, digest, preprocessing) + _runtime_identity(runtime)
    return identity, arch.feature_dim(image_size)


def _runtime_identity(runtime: str | None, calibration: torch.Tensor | None = None) -> str:
    """The identity suffix of a runtime that changes the features ("" for one that does not).

    Static int8 computes another function for other calibration views and on another kind of
    integer kernel, so its suffix names both: the default views (``calibration=shapes-v1``;
    a store of features calibrated on random views under the bare runtime name must not meet
    these) or a digest of the caller's own, and ``kernels=``
    :func:`cpu_int8_kernels`, with ``weights=int7`` where :func:`int8_reduce_range` (an
    "avx2" store of 8-bit weights' features carries the bare kernel name).
    """
    if runtime is None or not RUNTIMES[runtime].changes_features:
        return ""
    if runtime != "onnxruntime-int8-static":
        return f":runtime={runtime}"
    if calibration is None:
        views = _CALIBRATION_NAME
    else:
        values = calibration.detach().float().contiguous().numpy().tobytes()
        views = f"sha256-{hashlib.sha256(values).hexdigest()[:16]}"
    # Through the module, so that the CPU probes are looked up where quantisation looks them up.
    kernels = runtimes.cpu_int8_kernels()
    weights = ":weights=int7" if runtimes.int8_reduce_range(kernels) else ""
    return f":runtime={runtime}:calibration={views}:kernels={kernels}{weights}"


def _base_identity(name: str, digest: str, preprocessing: str) -> str:
    return f"{name}:sha256={digest[:16]}:{preprocessing}:input={ARCHITECTURES[name].input_note}"


def _fusion(name: str) -> ViewFusion:
    try:
        return ViewFusion(name)
    except ValueError as exc:
        raise BackboneUnavailableError(str(exc)) from exc
