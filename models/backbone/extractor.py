"""The frozen feature extractor: :class:`Backbone` (checked inputs, batched inference through
its runtime, view fusion) and :func:`build_backbone`, which loads one from a spec."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Final

import numpy as np
import torch
from torch import nn

from models.backbone.architectures import (
    ARCHITECTURES,
    DEFAULT_BACKBONE,
    _check_image_size,
    parse_backbone_spec,
)
from models.backbone.identity import _base_identity, _fusion, _runtime_identity
from models.backbone.runtimes import RUNTIMES, _unknown_runtime, resolve_runtime, runtime_forward
from models.backbone.weights import _load_classifier
from models.errors import BackboneUnavailableError, InvalidInputError
from models.fusion import DEFAULT_VIEW_FUSION, ViewFusion

if TYPE_CHECKING:
    from models.views import ViewTriplet

_INPUT_TOLERANCE: Final = 1e-3
"""Slack on the [-1, 1] input check, for rounding in the caller's scaling."""


class Backbone:
    """A frozen feature extractor: view triplets (B, 3, S, S) in [-1, 1] -> float32 (B, D).

    ``identity`` names the exact function computed (architecture, weights file hash,
    preprocessing, input scaling, and the runtime when it changes the features); features are
    comparable only between equal identities.
    """

    def __init__(
        self,
        network: nn.Module,
        *,
        name: str,
        feature_dim: int,
        image_size: int,
        identity: str,
        batch_size: int = 32,
        channels_last: bool = False,
        runtime: str | None = None,
        calibration: torch.Tensor | None = None,
        fusion: ViewFusion | None = None,
    ) -> None:
        """Wrap ``network`` (input in [-1, 1] -> (B, feature_dim)), freeze it and warm it up.

        ``fusion`` (default ``stacked``) is how :meth:`embed_fused` turns triplets into
        features; ``identity`` must already name it (:func:`build_backbone` sees to that).

        ``runtime`` (see :data:`RUNTIMES`) defaults to "channels-last" when ``channels_last``
        else "eager". A feature-changing runtime appends ``:runtime=NAME`` to ``identity``.
        ``calibration`` (B, 3, S, S) views calibrate static int8 (seeded random views if None).

        Raises :class:`BackboneUnavailableError` when the network's output is not
        (B, feature_dim) or the runtime cannot be built.
        """
        runtime = resolve_runtime(runtime) or ("channels-last" if channels_last else "eager")
        if runtime not in RUNTIMES:
            raise _unknown_runtime(runtime)
        self.name = name
        self.feature_dim = feature_dim
        self.image_size = image_size
        self.runtime = runtime
        self.identity = identity + _runtime_identity(runtime, calibration)
        self.batch_size = batch_size
        self.fusion = fusion or ViewFusion(DEFAULT_VIEW_FUSION)
        self.channels_last = runtime in ("channels-last", "torchscript", "compile")
        self.network = network.eval().requires_grad_(False)
        if self.channels_last:
            # Module.to's stubs omit memory_format, which it accepts.
            self.network = self.network.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self._forward = self._build_runtime(calibration)
        self._warm_up()

    def embed(self, batch: torch.Tensor) -> np.ndarray:
        """Features of a batch of view triplets, computed ``batch_size`` items at a time.

        ``batch`` is a float tensor (B, 3, S, S) with values in [-1, 1] and S = ``image_size``.
        Returns a float32 array (B, feature_dim); B = 0 gives (0, feature_dim).
        Raises :class:`InvalidInputError` (a ``ValueError``) on any other input.
        Safe to call from several threads at once (torch modules and ONNX Runtime sessions are).
        """
        self._check_batch(batch)
        x = batch.detach().to(device="cpu", dtype=torch.float32)
        out = np.empty((x.shape[0], self.feature_dim), dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, x.shape[0], self.batch_size):
                chunk = x[start : start + self.batch_size]
                out[start : start + chunk.shape[0]] = self._forward(chunk)
        return out

    def embed_fused(self, batch: torch.Tensor) -> np.ndarray:
        """Features (B, feature_dim) of a :meth:`ViewFusion.batch` of B triplets.

        ``batch`` is (B, V, 3, S, S) in [-1, 1] with V = ``fusion.views_per_triplet``; the B * V
        inputs go through :meth:`embed` together and are pooled per triplet. Raises
        :class:`InvalidInputError` on any other shape.
        """
        views = self.fusion.views_per_triplet
        side = self.image_size
        if (
            not isinstance(batch, torch.Tensor)
            or batch.ndim != 5
            or batch.shape[1:] != (views, 3, side, side)
        ):
            raise InvalidInputError(
                f"expected a {self.fusion.name} batch of shape (B, {views}, 3, {side}, {side}), "
                f"got {_describe(batch)}"
            )
        count = int(batch.shape[0])
        flat = self.embed(batch.reshape(count * views, 3, side, side))
        return self.fusion.pool(flat, count)

    def embed_triplets(self, triplets: Sequence[ViewTriplet]) -> np.ndarray:
        """Features (B, feature_dim) of view triplets, through this backbone's fusion."""
        return self.embed_fused(self.fusion.batch(triplets))

    def embed_one(self, views: torch.Tensor) -> np.ndarray:
        """Features (feature_dim,) of one view triplet (3, S, S) in [-1, 1]."""
        if not isinstance(views, torch.Tensor) or views.ndim != 3:
            raise InvalidInputError(
                f"expected one view triplet of shape (3, {self.image_size}, {self.image_size}), "
                f"got {_describe(views)}"
            )
        return self.embed(views.unsqueeze(0))[0]

    def __repr__(self) -> str:
        return (
            f"Backbone(identity={self.identity!r}, feature_dim={self.feature_dim}, "
            f"batch_size={self.batch_size}, runtime={self.runtime!r}, "
            f"fusion={self.fusion.name!r})"
        )

    def _check_batch(self, batch: torch.Tensor) -> None:
        side = self.image_size
        triplet = (3, side, side)
        if not isinstance(batch, torch.Tensor) or batch.ndim != 4 or batch.shape[1:] != triplet:
            raise InvalidInputError(
                f"expected a batch of shape (B, 3, {side}, {side}) (three grey views stacked as "
                f"channels, side {side} as the backbone was built), got {_describe(batch)}"
            )
        if not batch.is_floating_point():
            raise InvalidInputError(
                f"expected floating-point views scaled to [-1, 1], got dtype {batch.dtype}"
            )
        if batch.numel():
            low, high = (float(v) for v in torch.aminmax(batch.detach()))
            # Written so that NaN fails too.
            if not (low >= -1 - _INPUT_TOLERANCE and high <= 1 + _INPUT_TOLERANCE):
                raise InvalidInputError(
                    f"expected view values in [-1, 1], got min {low:.4g}, max {high:.4g}"
                )

    def _build_runtime(
        self, calibration: torch.Tensor | None
    ) -> Callable[[torch.Tensor], np.ndarray]:
        """The function (B, 3, S, S) NCHW float32 -> (B, feature_dim) array for this runtime."""
        return runtime_forward(
            self.network,
            self.runtime,
            name=self.name,
            image_size=self.image_size,
            calibration=calibration,
            fusion=self.fusion,
        )

    def _warm_up(self) -> None:
        # The first call is slow (allocator, kernel selection, compilation); pay it at build
        # time, and check that the network really gives feature_dim values.
        probe = torch.zeros(1, 3, self.image_size, self.image_size)
        with torch.inference_mode():
            shape = tuple(self._forward(probe).shape)
        if shape != (1, self.feature_dim):
            raise BackboneUnavailableError(
                f"backbone {self.name!r} gives features of shape {shape} for one "
                f"{self.image_size}x{self.image_size} input, expected (1, {self.feature_dim})"
            )


def build_backbone(
    spec: str = DEFAULT_BACKBONE,
    *,
    image_size: int = 128,
    num_threads: int | None = None,
    batch_size: int = 32,
    preprocessing: str | None = None,
    channels_last: bool = True,
    runtime: str | None = None,
    calibration: torch.Tensor | None = None,
    fusion: str = DEFAULT_VIEW_FUSION,
) -> Backbone:
    """Load the backbone ``spec`` names (see :data:`BACKBONE_SPECS`), frozen and warmed up.

    ``fusion`` (one of :data:`models.views.VIEW_FUSIONS`) is how triplets reach the network
    (:meth:`Backbone.embed_fused`); it goes into the default ``preprocessing`` and so into the
    identity. The default ``stacked`` keeps the identity every existing store was written with.

    ``image_size`` is the side S of the square views (a multiple of 32); ``batch_size`` bounds
    how many items one forward pass holds; ``num_threads``, when given, is passed to
    ``torch.set_num_threads`` (process-wide). ``preprocessing`` names how the views were made and
    goes into the identity; by default ``models.views.preprocessing_identity(image_size)``.
    ``channels_last`` runs the CNN in NHWC memory layout: the same features up to float rounding
    (~1e-5) and faster on CPU for all three architectures (numbers in the module docstring).
    ``runtime`` (see :data:`RUNTIMES`) overrides ``channels_last``; ``calibration`` views are
    used only by "onnxruntime-int8-static".

    Raises :class:`BackboneUnavailableError` for every reason the backbone cannot be built: bad
    spec, missing package or file, a file that is not the architecture's state dict, bad sizes.
    """
    _check_image_size(image_size)
    runtime = resolve_runtime(runtime)
    if batch_size < 1:
        raise BackboneUnavailableError(f"batch_size must be at least 1, got {batch_size}")
    if num_threads is not None and num_threads < 1:
        raise BackboneUnavailableError(f"num_threads must be at least 1, got {num_threads}")
    if runtime is not None and runtime not in RUNTIMES:
        raise _unknown_runtime(runtime)
    view_fusion = _fusion(fusion)
    name, path = parse_backbone_spec(spec)
    arch = ARCHITECTURES[name]
    net, digest = _load_classifier(name, path, image_size)
    if preprocessing is None:
        from models.views import preprocessing_identity  # lazy: views is the heavier module

        preprocessing = preprocessing_identity(image_size, view_fusion.name)
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    network = nn.Sequential(arch.input_scaling(), arch.feature_extractor(net))
    return Backbone(
        network,
        name=name,
        feature_dim=arch.feature_dim(image_size),
        image_size=image_size,
        identity=_base_identity(name, digest, preprocessing),
        batch_size=batch_size,
        channels_last=channels_last,
        runtime=runtime,
        calibration=calibration,
        fusion=view_fusion,
    )


def _describe(value: object) -> str:
    if isinstance(value, torch.Tensor):
        return f"a tensor of shape {tuple(value.shape)}"
    return f"a {type(value).__name__}"
