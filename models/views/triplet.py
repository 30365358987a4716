"""The view triplet: :class:`ViewTriplet`, three ``S x S`` views of one object made from
images or a point cloud, and the batch tensors built from triplets (:func:`stack_tensors`)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from PIL import Image

from models.errors import InvalidInputError, ViewCountError
from models.limits import DEFAULT_MAX_POINTS, DEFAULT_MIN_POINTS
from models.views.images import (
    _BYTES_TYPES,
    DEFAULT_IMAGE_SIZE,
    DEFAULT_MAX_IMAGE_BYTES,
    DEFAULT_MAX_IMAGE_PIXELS,
    ImageSource,
    _bt601_luma,
    _check_view_shape,
    check_image_size,
    decode_image,
    decode_image_rgb,
    to_model_input,
)
from models.views.point_cloud import orthographic_views
from models.views.preprocessing import preprocessing_identity


@dataclass(frozen=True, eq=False, repr=False)
class ViewTriplet:
    """The three grey views of one object that the backbone sees, ``view_0, view_1, view_2``.

    ``views`` is a read-only ``uint8`` array ``(3, S, S)`` with ``S == image_size``; construction
    copies it, so a triplet never changes after it is made. ``colour``, when the triplet was
    decoded with ``colour=True``, holds the same views in RGB, ``uint8`` ``(3, S, S, 3)``
    (read-only too); the colour fusions of :mod:`models.fusion` read it, and fall back to the
    grey views copied to three channels when it is None (point clouds, grey-only callers).
    """

    views: NDArray[np.uint8]
    image_size: int
    colour: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        size = check_image_size(self.image_size)
        views = self.views
        if not isinstance(views, np.ndarray) or views.dtype != np.uint8:
            raise ValueError(f"views must be a uint8 array, got {getattr(views, 'dtype', views)!r}")
        if views.shape != (3, size, size):
            raise ValueError(f"views must have shape (3, {size}, {size}), got {views.shape}")
        frozen = np.array(views, order="C", copy=True)
        frozen.setflags(write=False)
        object.__setattr__(self, "views", frozen)
        object.__setattr__(self, "image_size", size)
        if self.colour is not None:
            colour = self.colour
            if not isinstance(colour, np.ndarray) or colour.dtype != np.uint8:
                raise ValueError(
                    f"colour must be a uint8 array, got {getattr(colour, 'dtype', colour)!r}"
                )
            if colour.shape != (3, size, size, 3):
                raise ValueError(
                    f"colour must have shape (3, {size}, {size}, 3), got {colour.shape}"
                )
            frozen_colour = np.array(colour, order="C", copy=True)
            frozen_colour.setflags(write=False)
            object.__setattr__(self, "colour", frozen_colour)

    @classmethod
    def from_images(
        cls,
        images: Sequence[ImageSource] | np.ndarray,
        *,
        image_size: int = DEFAULT_IMAGE_SIZE,
        max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
        max_bytes: int = DEFAULT_MAX_IMAGE_BYTES,
        min_side: int = 1,
        max_aspect: float = float("inf"),
        colour: bool = False,
    ) -> ViewTriplet:
        """Decode and fit exactly three views, in the order ``view_0, view_1, view_2``.

        With ``colour`` each view is decoded once to RGB (:func:`decode_image_rgb`) and kept as
        :attr:`colour`; the grey views are then the BT.601 luma of the fitted colour (equal to
        the grey path's up to resampling and alpha rounding).

        A view whose width or height is under ``min_side`` pixels, or whose long side is more
        than ``max_aspect`` times its short side, raises :class:`ImageDecodeError` naming it
        (no limit by default; the service sets both, ``DEN3D_MIN_VIEW_SIDE`` and
        ``DEN3D_MAX_VIEW_ASPECT``: a 1x1 view carries nothing and would be scaled up 128x).

        Raises :class:`ViewCountError` unless there are exactly three, and otherwise the error of
        the first bad view with its name prefixed (``"view_1: unsupported image format GIF..."``).
        A ``(3, H, W[, C])`` array counts as three views along its first axis.
        """
        size = check_image_size(image_size)
        if isinstance(images, (*_BYTES_TYPES, str, Image.Image)):
            # bytes and str are Sequences too; iterating them would yield ints / characters.
            raise ViewCountError(
                "expected exactly 3 views (view_0, view_1, view_2), "
                f"got a single {type(images).__name__}"
            )
        try:
            count = len(images)
        except TypeError:
            raise ViewCountError(
                f"expected exactly 3 views (view_0, view_1, view_2), got {type(images).__name__}"
            ) from None
        if count != 3:
            raise ViewCountError(f"expected exactly 3 views (view_0, view_1, view_2), got {count}")
        views = np.empty((3, size, size), dtype=np.uint8)
        rgb_views = np.empty((3, size, size, 3), dtype=np.uint8) if colour else None
        for index, item in enumerate(images):
            try:
                if rgb_views is None:
                    grey = decode_image(item, max_pixels=max_pixels, max_bytes=max_bytes)
                    _check_view_shape(grey, min_side, max_aspect)
                    views[index] = to_model_input(grey, size)
                else:
                    rgb = decode_image_rgb(item, max_pixels=max_pixels, max_bytes=max_bytes)
                    _check_view_shape(rgb, min_side, max_aspect)
                    rgb_views[index] = fitted = to_model_input(rgb, size)
                    views[index] = _bt601_luma(fitted)
            except InvalidInputError as exc:
                raise type(exc)(f"view_{index}: {exc}") from exc
        return cls(views=views, image_size=size, colour=rgb_views)

    @classmethod
    def from_points(
        cls,
        points: ArrayLike,
        *,
        image_size: int = DEFAULT_IMAGE_SIZE,
        splat: int = 1,
        min_points: int = DEFAULT_MIN_POINTS,
        max_points: int = DEFAULT_MAX_POINTS,
        margin: float = 0.05,
    ) -> ViewTriplet:
        """Render a segmented object point cloud as three depth views (see orthographic_views)."""
        views = orthographic_views(
            points,
            image_size=image_size,
            splat=splat,
            min_points=min_points,
            max_points=max_points,
            margin=margin,
        )
        return cls(views=views, image_size=image_size)

    @property
    def preprocessing(self) -> str:
        """The :func:`preprocessing_identity` these views went through."""
        return preprocessing_identity(self.image_size)

    def to_tensor(self) -> torch.Tensor:
        """The views as ``float32`` ``(3, S, S)`` in [-1, 1]: ``x / 127.5 - 1``."""
        return torch.from_numpy(_to_unit_range(self.views))

    def to_png(self) -> bytes:
        """The three views side by side, ``view_0 | view_1 | view_2``, as an ``S x 3S`` grey PNG."""
        strip = np.concatenate(list(self.views), axis=1)
        buffer = io.BytesIO()
        # Level 1: 4x faster than the default 6 for ~15 % more bytes; recognize stores one per
        # request, so this is on the request path (lossless either way).
        Image.fromarray(strip).save(buffer, format="PNG", compress_level=1)
        return buffer.getvalue()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ViewTriplet):
            return NotImplemented
        if self.colour is None or other.colour is None:
            same_colour = self.colour is None and other.colour is None
        else:
            same_colour = np.array_equal(self.colour, other.colour)
        return (
            self.image_size == other.image_size
            and np.array_equal(self.views, other.views)
            and same_colour
        )

    def __hash__(self) -> int:
        # views (and colour) are read-only, so hashing their bytes is stable.
        colour = b"" if self.colour is None else self.colour.tobytes()
        return hash((self.image_size, self.views.tobytes(), colour))

    def __repr__(self) -> str:
        extra = "" if self.colour is None else f", colour=uint8{self.colour.shape}"
        return f"ViewTriplet(image_size={self.image_size}, views=uint8{self.views.shape}{extra})"


def check_batchable(triplets: Sequence[ViewTriplet]) -> None:
    """``ValueError`` unless ``triplets`` is non-empty and of one image size (one batch)."""
    if len(triplets) == 0:
        raise ValueError("cannot stack an empty batch of view triplets")
    sizes = {triplet.image_size for triplet in triplets}
    if len(sizes) != 1:
        raise ValueError(
            f"view triplets of different image sizes cannot be stacked: {sorted(sizes)}"
        )


def stack_tensors(triplets: Sequence[ViewTriplet]) -> torch.Tensor:
    """A batch ``float32`` ``(B, 3, S, S)`` in [-1, 1]; all triplets must share one image size."""
    check_batchable(triplets)
    return torch.from_numpy(_to_unit_range(np.stack([triplet.views for triplet in triplets])))


def _to_unit_range(views: NDArray[np.uint8]) -> NDArray[np.float32]:
    scaled = views.astype(np.float32)
    scaled /= np.float32(127.5)
    scaled -= np.float32(1.0)
    return scaled
