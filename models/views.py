"""What a client sends becomes a tensor: three grey views of one object, ``(3, S, S)`` in [-1, 1].

A triplet may also keep the views' colour (``ViewTriplet.colour``, ``(3, S, S, 3)`` RGB), for the
per-view colour fusions of :mod:`models.fusion`; the grey views are always there.

Two sources produce a :class:`ViewTriplet`:

* **Images** (:meth:`ViewTriplet.from_images`): three PNG/JPEG files, arrays or Pillow images,
  ``view_0, view_1, view_2`` in that order. Each is decoded to 8-bit grey (:func:`decode_image`)
  and fitted into an ``S x S`` square (:func:`to_model_input`).
* **Point clouds** (:meth:`ViewTriplet.from_points`): a segmented object as N x 3 points, rendered
  as three orthographic depth images along its principal axes (:func:`orthographic_views`), the
  way OrthographicNet (Kasaei, 2019) does.

Every detail of that pipeline that changes the numbers a backbone sees is named by
:func:`preprocessing_identity`; cached features are stored next to it, so bump
:data:`PREPROCESSING_VERSION` whenever any such detail changes.

Client data is untrusted: every failure that is the caller's fault raises a subclass of
:class:`~models.errors.InvalidInputError` with a message the caller can act on. Wrong *arguments*
from our own code (an image size that is not a multiple of 32, a negative splat) raise a plain
``ValueError``.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from PIL import Image, ImageOps, UnidentifiedImageError

from models.errors import (
    ImageDecodeError,
    ImageTooLargeError,
    InvalidInputError,
    PointCloudError,
    ViewCountError,
)
from models.limits import DEFAULT_MAX_POINTS, DEFAULT_MIN_POINTS

__all__ = [
    "DEFAULT_IMAGE_SIZE",
    "DEFAULT_MAX_IMAGE_BYTES",
    "DEFAULT_MAX_IMAGE_PIXELS",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MIN_POINTS",
    "PREPROCESSING_VERSION",
    "VIEW_FUSIONS",
    "ImageSource",
    "ViewTriplet",
    "check_batchable",
    "check_image_size",
    "check_view_fusion",
    "decode_image",
    "decode_image_rgb",
    "decoded_pixels",
    "orthographic_views",
    "preprocessing_identity",
    "stack_tensors",
    "to_model_input",
]

DEFAULT_IMAGE_SIZE = 128
"""Side of each view in pixels: OrthographicNet's resolution, and cheap on CPU."""
DEFAULT_MAX_IMAGE_PIXELS = 25_000_000
"""Most pixels decoded per image (width * height), checked before any pixel is decoded: a PNG
over it is refused, a JPEG over it is decoded at 1/2, 1/4 or 1/8 scale to fit (see
:func:`jpeg_scale`). The service passes ``DEN3D_MAX_IMAGE_PIXELS``, far lower."""
DEFAULT_MAX_IMAGE_BYTES = 20 * 1024 * 1024
"""Largest encoded image accepted; a 25 MP photo as JPEG is well under this."""
PREPROCESSING_VERSION = "v1"
"""Bump whenever any preprocessing detail changes: cached features keyed by the old one go stale."""

VIEW_FUSIONS = (
    "stacked",
    "per-view-mean",
    "per-view-max",
    "per-view-mean-colour",
    "per-view-max-colour",
)
"""How the three views reach the backbone (:class:`models.fusion.ViewFusion`): ``stacked`` is the
paper's (three grey views as the channels of one image, one pass); ``per-view-POOL[-colour]``
embeds each view on its own (grey copied to three channels, or its colour) and pools the three
features element-wise (mean or max)."""

MIN_VIEW_PIXELS = 9
"""Fewest distinct pixels (a 3x3 patch) each depth view of a cloud must cover, before splatting:
a cloud that projects to a dot in some view (a line seen end-on, two clusters) shows no shape."""

# Backbones downsample by 32, so view sides are multiples of it; 1024 bounds memory per batch.
_IMAGE_SIZE_STEP = 32
_MAX_IMAGE_SIZE = 1024

# Formats accepted as *bytes*. Pillow reports multi-picture JPEGs (phone cameras) as MPO; their
# first frame is an ordinary JPEG.
_DECODE_FORMATS = ("PNG", "JPEG")
_ACCEPTED_FORMATS = frozenset({"PNG", "JPEG", "MPO"})

# Relative extent below which a cloud counts as a single point: float64 noise after centring is
# ~1e-16 of the coordinate magnitude, so 1e-10 still leaves ~4000 ulps per pixel at size 128.
_DEGENERATE_RELATIVE_EXTENT = 1e-10
# Standardised skewness (or tail asymmetry) below this is treated as "no preferred direction";
# a rotated copy of a cloud reproduces these statistics to ~1e-15, far inside the tolerance.
_SIGN_TOLERANCE = 1e-6
# Points per block when rotating into the principal frame: 3 x 16384 float64 = 384 KiB, in L2.
_PROJECTION_BLOCK = 16_384

ImageSource: TypeAlias = bytes | bytearray | memoryview | np.ndarray | Image.Image
"""One view as a client may send it: encoded PNG/JPEG bytes, a pixel array, or a Pillow image."""

_BYTES_TYPES = (bytes, bytearray, memoryview)


def preprocessing_identity(image_size: int = DEFAULT_IMAGE_SIZE, fusion: str = "stacked") -> str:
    """Name every preprocessing detail that changes the tensor, for storage next to cached features.

    Two triplets whose identities are equal went through the same pipeline; any change to it must
    change :data:`PREPROCESSING_VERSION` (and so this string). ``fusion`` (one of
    :data:`VIEW_FUSIONS`) is part of it: ``stacked`` gives the string every store written before
    fusions existed holds (``order=v0,v1,v2``: the views are the channels in that order); a
    per-view fusion says ``fuse=view-max`` / ``fuse=view-mean`` instead of the order, which its
    symmetric pooling ignores, and a colour one ``rgb=as-is`` instead of ``grey=bt601``
    (point-cloud depth views stay grey, copied to the three channels). The tokens are as long as
    the ones they replace, so a backbone identity with an int8 runtime suffix stays under the
    256 characters storage keeps.
    """
    size = check_image_size(image_size)
    mode = check_view_fusion(fusion)
    pixels = "rgb=as-is" if mode.endswith("-colour") else "grey=bt601"
    pooling = "max" if mode.startswith("per-view-max") else "mean"
    views = "order=v0,v1,v2" if mode == "stacked" else f"fuse=view-{pooling}"
    return (
        f"views-{PREPROCESSING_VERSION}:{pixels};alpha=black;exif=transpose;"
        f"fit=pad-square-center0;resize=bilinear-aa;size={size};range=[-1,1];{views};"
        "points=pca-skew-rh-zbuf-near255"
    )


def check_view_fusion(fusion: str) -> str:
    """Return ``fusion`` if it is one of :data:`VIEW_FUSIONS`, else raise ``ValueError``."""
    if fusion not in VIEW_FUSIONS:
        raise ValueError(f"unknown view fusion {fusion!r}; known: {', '.join(VIEW_FUSIONS)}")
    return fusion


def check_image_size(image_size: int) -> int:
    """Return ``image_size`` if it is a multiple of 32 in [32, 1024], else raise ``ValueError``."""
    # bool is an int subclass, and True as a size is always a bug.
    if isinstance(image_size, bool) or not isinstance(image_size, int | np.integer):
        raise ValueError(f"image_size must be an integer, got {image_size!r}")
    size = int(image_size)
    if not _IMAGE_SIZE_STEP <= size <= _MAX_IMAGE_SIZE or size % _IMAGE_SIZE_STEP:
        raise ValueError(
            f"image_size must be a multiple of {_IMAGE_SIZE_STEP} between {_IMAGE_SIZE_STEP} "
            f"and {_MAX_IMAGE_SIZE}, got {size}"
        )
    return size


# --------------------------------------------------------------------------------------------
# Images -> grey uint8
# --------------------------------------------------------------------------------------------


def decode_image(
    data: ImageSource,
    *,
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
    max_bytes: int = DEFAULT_MAX_IMAGE_BYTES,
) -> NDArray[np.uint8]:
    """Decode one view to a grey ``uint8`` array of shape ``(H, W)`` (a fresh copy).

    * ``bytes`` (or ``bytearray``/``memoryview``): PNG or JPEG only; any other format raises
      :class:`ImageDecodeError` naming it. More than ``max_bytes`` bytes raises
      :class:`ImageTooLargeError`, and so does a header announcing more than ``max_pixels``
      pixels that no reduced decode brings within it (a PNG; a JPEG even at 1/8), before any
      pixel is decoded. A JPEG over ``max_pixels`` is decoded at the least reduction (1/2,
      1/4, 1/8: libjpeg's DCT scaling, :func:`jpeg_scale`) that fits: the views become
      ``image_size`` pixels, so the full size buys only time and memory. An image within
      ``max_pixels`` is decoded in full. Empty, zero-size, truncated or corrupt data raises
      :class:`ImageDecodeError`. The EXIF orientation is applied, so a phone photo comes out
      upright; of a multi-frame file (APNG, MPO) only the first frame is used.
    * ``np.ndarray``: ``HxW``, ``HxWx1`` (grey), ``HxWx2`` (grey + alpha), ``HxWx3`` (RGB) or
      ``HxWx4`` (RGBA); ``uint8``, ``bool`` (True = 255), ``uint16`` (16-bit, rounded to 8 bits),
      other integers within [0, 255], or floats within [0, 1] (NaN or outside -> error).
    * ``PIL.Image.Image``: any mode Pillow can convert (palette, 16-bit, CMYK...); the pixel
      limit applies, the format restriction does not (the caller already chose to trust it).

    Colour becomes grey with ITU-R BT.601 luma, bit-exact with Pillow's ``convert("L")``. Alpha is
    composited onto black (``grey * alpha / 255``): views are objects on a 0 background, the same
    background padding and point-cloud depth images use. Palette images are expanded through their
    palette (and transparency); 16-bit samples are rounded to the nearest 8-bit level.

    Pillow refuses images over ``2 * PIL.Image.MAX_IMAGE_PIXELS`` on its own; that too is reported
    as :class:`ImageTooLargeError`.
    """
    if isinstance(data, _BYTES_TYPES):
        return _decode_bytes(data, max_pixels=max_pixels, max_bytes=max_bytes)
    if isinstance(data, Image.Image):
        return _pil_to_grey(data, max_pixels=max_pixels, owned=False)
    if isinstance(data, np.ndarray):
        return _array_to_grey(data, max_pixels=max_pixels)
    raise ImageDecodeError(
        f"unsupported image type {type(data).__name__}; send PNG/JPEG bytes, an array or a "
        "Pillow image"
    )


def decode_image_rgb(
    data: ImageSource,
    *,
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
    max_bytes: int = DEFAULT_MAX_IMAGE_BYTES,
) -> NDArray[np.uint8]:
    """Decode one view to ``uint8`` RGB ``(H, W, 3)`` (a fresh copy), for the colour fusions.

    Accepts and refuses exactly what :func:`decode_image` does, with the same limits and errors.
    Grey sources come out with R = G = B; alpha is composited onto black per channel; 16-bit,
    integer and float samples are scaled as there. The luma of the result is the grey
    :func:`decode_image` gives, up to one level of rounding where alpha is composited.
    """
    if isinstance(data, _BYTES_TYPES):
        return _decode_bytes(data, max_pixels=max_pixels, max_bytes=max_bytes, colour=True)
    if isinstance(data, Image.Image):
        return _pil_to_pixels(data, max_pixels=max_pixels, owned=False, colour=True)
    if isinstance(data, np.ndarray):
        return _array_to_rgb(data, max_pixels=max_pixels)
    raise ImageDecodeError(
        f"unsupported image type {type(data).__name__}; send PNG/JPEG bytes, an array or a "
        "Pillow image"
    )


def _check_view_shape(grey: NDArray[np.uint8], min_side: int, max_aspect: float) -> None:
    height, width = grey.shape[:2]
    if min(height, width) < min_side:
        raise ImageDecodeError(
            f"the image is {width}x{height} px; a view must be at least {min_side} px on each "
            "side to show an object"
        )
    if max(height, width) > max_aspect * min(height, width):
        raise ImageDecodeError(
            f"the image is {width}x{height} px; its sides may differ at most {max_aspect:g}x "
            "(crop the view around the object)"
        )


def _decode_bytes(
    data: bytes | bytearray | memoryview, *, max_pixels: int, max_bytes: int, colour: bool = False
) -> NDArray[np.uint8]:
    size = memoryview(data).nbytes
    if size == 0:
        raise ImageDecodeError("empty image data")
    if size > max_bytes:
        raise ImageTooLargeError(f"image data is {size} bytes, the limit is {max_bytes}")
    try:
        # Only the PNG and JPEG plugins ever parse client bytes on the decode path.
        image = Image.open(io.BytesIO(data), formats=_DECODE_FORMATS)
    except Image.DecompressionBombError as exc:
        # Pillow's own guard (2 * MAX_IMAGE_PIXELS), hit before ours when the header is absurd.
        raise ImageTooLargeError(f"image header announces too many pixels: {exc}") from exc
    except UnidentifiedImageError:
        raise ImageDecodeError(_unsupported_format_message(data)) from None
    except Exception as exc:
        # Header parsers raise a zoo of types (SyntaxError, struct.error, ValueError, OSError...)
        # on hostile input; all of them mean "not a readable image".
        raise ImageDecodeError(f"cannot read image header: {exc}") from exc
    with image:
        if image.format not in _ACCEPTED_FORMATS:  # defensive: formats= already restricts this
            raise ImageDecodeError(f"unsupported image format {image.format}; send PNG or JPEG")
        scale = jpeg_scale(image, max_pixels)
        if scale > 1:
            # Before any pixel is read: libjpeg then decodes the reduced image directly.
            # draft() picks the largest scale whose result is at least the size it is given;
            # the floor of width / scale asks for exactly ``scale``.
            image.draft(None, (max(1, image.width // scale), max(1, image.height // scale)))
        return _pil_to_pixels(image, max_pixels=max_pixels, owned=True, colour=colour)


#: The reductions libjpeg decodes directly (DCT scaling), least first.
_JPEG_SCALES = (1, 2, 4, 8)


def jpeg_scale(image: Image.Image, max_pixels: int) -> int:
    """The reduction an opened (not yet loaded) image is decoded at under ``max_pixels``.

    1 when it fits or is not a JPEG (a PNG over the bound is then refused by the pixel check);
    for a JPEG over it, the least of 2, 4 and 8 that fits, or 8 when none does (refused then).
    """
    width, height = image.size
    if width * height <= max_pixels or image.format != "JPEG":
        return 1
    for scale in _JPEG_SCALES[1:]:
        if -(-width // scale) * -(-height // scale) <= max_pixels:
            return scale
    return _JPEG_SCALES[-1]


def decoded_pixels(data: bytes | bytearray | memoryview, max_pixels: int) -> int:
    """Pixels :func:`decode_image` would decode from ``data`` under ``max_pixels``, from its
    header alone; 0 for data it refuses before decoding (unreadable, not PNG/JPEG)."""
    try:
        with Image.open(io.BytesIO(data), formats=_DECODE_FORMATS) as image:
            scale = jpeg_scale(image, max_pixels)
            return -(-image.width // scale) * -(-image.height // scale)
    except Exception:
        return 0


def _unsupported_format_message(data: bytes | bytearray | memoryview) -> str:
    """Say which format the client sent, when Pillow knows it, so the client can fix it."""
    try:
        # Identification only: the header is parsed, no pixel data is decoded.
        with Image.open(io.BytesIO(data)) as other:
            name = other.format
    except Exception:
        name = None
    if name:
        return f"unsupported image format {name}; send PNG or JPEG"
    return "not a PNG or JPEG image (unrecognised or corrupt data)"


def _pil_to_grey(image: Image.Image, *, max_pixels: int, owned: bool) -> NDArray[np.uint8]:
    return _pil_to_pixels(image, max_pixels=max_pixels, owned=owned, colour=False)


def _pil_to_pixels(
    image: Image.Image, *, max_pixels: int, owned: bool, colour: bool
) -> NDArray[np.uint8]:
    """Check the (lazily known) size, then decode and convert; ``owned`` images may be mutated.

    Grey ``(H, W)``, or RGB ``(H, W, 3)`` when ``colour``.
    """
    width, height = image.size
    _check_pixel_count(width, height, max_pixels)
    try:
        if owned:
            ImageOps.exif_transpose(image, in_place=True)
            upright = image
        else:
            upright = ImageOps.exif_transpose(image)
        if colour:
            rgb, alpha = _pil_rgb_and_alpha(upright)
        else:
            grey, alpha = _pil_grey_and_alpha(upright)
    except InvalidInputError:
        raise
    except Exception as exc:
        # Truncated or corrupt pixel data surfaces here, when Pillow actually decodes.
        raise ImageDecodeError(f"cannot decode image: {exc}") from exc
    if colour:
        if alpha is not None:
            rgb = _composite_on_black(rgb, alpha[..., None])
        return np.array(rgb, dtype=np.uint8, order="C", copy=True)
    if alpha is not None:
        grey = _composite_on_black(grey, alpha)
    return np.array(grey, dtype=np.uint8, order="C", copy=True)


def _pil_rgb_and_alpha(image: Image.Image) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """Decode ``image`` to 8-bit RGB, plus its alpha channel when it has one."""
    mode = image.mode
    if mode.startswith("I;16") or mode in ("I", "F"):
        grey, _ = _pil_grey_and_alpha(image)
        return np.repeat(grey[..., None], 3, axis=2), None
    has_alpha = mode in ("LA", "La", "PA", "RGBA", "RGBa")
    if image.info.get("transparency") is not None:
        has_alpha = True
    if not has_alpha:
        return np.asarray(image if mode == "RGB" else image.convert("RGB")), None
    if mode == "La":
        image = image.convert("LA")
    rgba = np.asarray(image.convert("RGBA"))
    return rgba[..., :3], rgba[..., 3]


def _pil_grey_and_alpha(image: Image.Image) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """Decode ``image`` to 8-bit grey, plus its alpha channel when it has one.

    Colour is converted by Pillow's ``convert("L")`` (BT.601, in C): converting a 25 MP photo
    through numpy RGB arrays would cost ten times the time and memory.
    """
    mode = image.mode
    if mode.startswith("I;16") or mode in ("I", "F"):
        # 16-bit grey PNGs (byte order normalised), and 32-bit int / float images from callers:
        # scaled or range-checked exactly like arrays of those dtypes.
        values = np.asarray(image)
        if mode.startswith("I;16"):
            values = values.astype(np.uint16)
        return _to_uint8(values), None
    has_alpha = mode in ("LA", "La", "PA", "RGBA", "RGBa")
    if image.info.get("transparency") is not None:
        has_alpha = True  # a tRNS colour key or palette transparency becomes alpha
    if not has_alpha:
        if mode not in ("1", "L", "P", "RGB"):
            image = image.convert("RGB")  # CMYK, YCbCr, LAB, HSV...
        grey = image if image.mode == "L" else image.convert("L")
        return np.asarray(grey), None
    if mode == "La":
        image = image.convert("LA")  # Pillow converts premultiplied grey only to LA
    elif mode != "LA":
        image = image.convert("RGBA")  # palettes and colour keys are expanded first
    alpha = np.asarray(image.getchannel("A"))
    grey = image.getchannel("L") if image.mode == "LA" else image.convert("L")
    return np.asarray(grey), alpha


def _check_pixel_count(width: int, height: int, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise ImageDecodeError(f"image has zero size ({width}x{height})")
    if width * height > max_pixels:
        raise ImageTooLargeError(
            f"image is {width}x{height} = {width * height} pixels, the limit is {max_pixels}"
        )


def _array_to_grey(array: np.ndarray, *, max_pixels: int) -> NDArray[np.uint8]:
    """An ``HxW[xC]`` array of any supported dtype -> a fresh grey ``uint8`` ``(H, W)``."""
    if array.ndim == 2:
        channels = 0
    elif array.ndim == 3 and array.shape[2] in (1, 2, 3, 4):
        channels = array.shape[2]
    else:
        raise ImageDecodeError(
            "expected an HxW, HxWx1, HxWx2, HxWx3 or HxWx4 image array, "
            f"got shape {tuple(array.shape)}"
        )
    height, width = array.shape[:2]
    _check_pixel_count(width, height, max_pixels)
    pixels = _to_uint8(array)
    if channels == 0:
        grey = pixels
    elif channels == 1:
        grey = pixels[..., 0]
    elif channels == 2:
        grey = _composite_on_black(pixels[..., 0], pixels[..., 1])
    elif channels == 3:
        grey = _bt601_luma(pixels)
    else:
        grey = _composite_on_black(_bt601_luma(pixels), pixels[..., 3])
    # A contiguous copy: the caller's buffer must not alias a view we later keep.
    return np.array(grey, dtype=np.uint8, order="C", copy=True)


def _array_to_rgb(array: np.ndarray, *, max_pixels: int) -> NDArray[np.uint8]:
    """:func:`_array_to_grey`'s shapes and dtypes -> a fresh RGB ``uint8`` ``(H, W, 3)``."""
    if array.ndim == 3 and array.shape[2] in (3, 4):
        height, width = array.shape[:2]
        _check_pixel_count(width, height, max_pixels)
        pixels = _to_uint8(array)
        rgb = pixels[..., :3]
        if array.shape[2] == 4:
            rgb = _composite_on_black(rgb, pixels[..., 3:4])
        return np.array(rgb, dtype=np.uint8, order="C", copy=True)
    grey = _array_to_grey(array, max_pixels=max_pixels)  # validates every other shape
    return np.repeat(grey[..., None], 3, axis=2)


def _to_uint8(array: np.ndarray) -> NDArray[np.uint8]:
    kind = array.dtype.kind
    if array.dtype == np.uint8:
        return array
    if kind == "b":
        return array.astype(np.uint8) * np.uint8(255)
    if kind == "u" and array.dtype.itemsize == 2:
        # Nearest 8-bit level of a 16-bit sample: round(v * 255 / 65535), exact for v = 257 * k.
        wide = array.astype(np.uint32)
        return ((wide * 255 + 32767) // 65535).astype(np.uint8)
    if kind in "iu":
        int_low, int_high = int(array.min()), int(array.max())
        if int_low < 0 or int_high > 255:
            raise ImageDecodeError(
                f"integer pixel values must lie in [0, 255], got [{int_low}, {int_high}] "
                f"(dtype {array.dtype}); send uint16 for 16-bit data"
            )
        return array.astype(np.uint8)
    if kind == "f":
        # One pass finds NaN too: comparisons with NaN are False, min/max propagate it.
        low, high = float(array.min()), float(array.max())
        if not (low >= 0.0 and high <= 1.0):
            raise ImageDecodeError(
                f"float pixel values must be finite and lie in [0, 1], got [{low}, {high}]"
            )
        return np.rint(array.astype(np.float32) * np.float32(255)).astype(np.uint8)
    raise ImageDecodeError(f"unsupported pixel dtype {array.dtype}; send uint8 or float in [0, 1]")


def _bt601_luma(pixels: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """ITU-R BT.601 luma of ``HxWx3`` or ``HxWx4`` pixels (alpha ignored), by Pillow.

    The same code as for decoded files, so an array and its PNG give identical grey.
    """
    return np.asarray(Image.fromarray(np.ascontiguousarray(pixels)).convert("L"))


def _composite_on_black(grey: NDArray[np.uint8], alpha: NDArray[np.uint8]) -> NDArray[np.uint8]:
    # Compositing is linear, so luma-then-composite equals composite-then-luma with one rounding.
    wide = grey.astype(np.uint16) * alpha.astype(np.uint16)
    return ((wide + 127) // 255).astype(np.uint8)


def to_model_input(grey: np.ndarray, image_size: int) -> NDArray[np.uint8]:
    """Fit a grey ``uint8`` ``(H, W)`` image into ``image_size x image_size``; returns ``uint8``.

    Non-square images are padded to a square with background 0, centred, then resized with
    Pillow's antialiased BILINEAR filter, so the object keeps its aspect ratio (squashing would
    distort the shape the backbone learns). It is computed as an aspect-preserving resize to
    ``round(W * S / max(H, W)) x round(H * S / max(H, W))`` (at least 1 pixel) pasted centred on
    a black canvas: the same picture as pad-then-resize up to the half-pixel blend at the border,
    without allocating a ``max(H, W)``-squared canvas (a 25 MP one-pixel-high image would need
    petabytes). When the padding is odd, its extra pixel goes to the bottom/right.

    An RGB ``uint8`` ``(H, W, 3)`` image is fitted the same way (each channel as a grey image
    would be) and comes back ``(S, S, 3)``.
    """
    size = check_image_size(image_size)
    rgb = isinstance(grey, np.ndarray) and grey.ndim == 3 and grey.shape[2] == 3
    if not isinstance(grey, np.ndarray) or grey.dtype != np.uint8 or not (grey.ndim == 2 or rgb):
        raise ImageDecodeError(
            "to_model_input expects a grey uint8 (H, W) array (or RGB (H, W, 3)), got "
            f"{type(grey).__name__} {getattr(grey, 'dtype', '')} {getattr(grey, 'shape', '')}"
        )
    height, width = grey.shape[:2]
    if height == 0 or width == 0:
        raise ImageDecodeError(f"image has zero size ({width}x{height})")
    if height == width == size:
        return np.array(grey, order="C", copy=True)
    side = max(height, width)
    # Integer round-half-up, so the fitted size does not depend on float rounding.
    fit_width = max(1, (2 * width * size + side) // (2 * side))
    fit_height = max(1, (2 * height * size + side) // (2 * side))
    source = Image.fromarray(np.ascontiguousarray(grey))
    if (fit_width, fit_height) != (width, height):
        # Pillow's BILINEAR widens its support when downscaling, i.e. it is antialiased.
        source = source.resize((fit_width, fit_height), Image.Resampling.BILINEAR)
    canvas = np.zeros((size, size, 3) if rgb else (size, size), dtype=np.uint8)
    top = (size - fit_height) // 2
    left = (size - fit_width) // 2
    canvas[top : top + fit_height, left : left + fit_width] = np.asarray(source)
    return canvas


# --------------------------------------------------------------------------------------------
# The triplet
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Point clouds -> orthographic depth views
# --------------------------------------------------------------------------------------------


def orthographic_views(
    points: ArrayLike,
    *,
    image_size: int = DEFAULT_IMAGE_SIZE,
    splat: int = 1,
    min_points: int = DEFAULT_MIN_POINTS,
    max_points: int = DEFAULT_MAX_POINTS,
    margin: float = 0.05,
) -> NDArray[np.uint8]:
    """A segmented object point cloud (N x 3) -> ``uint8`` ``(3, S, S)`` depth images.

    As in OrthographicNet (Kasaei, 2019), the views are taken along the object's own principal
    axes, so they do not depend on where the object is, how it is turned, how large it is or in
    which order its points come:

    1. **Validate**: an ``(N, 3)`` numeric array, ``min_points <= N <= max_points``, all finite,
       not all (nearly) the same point; otherwise :class:`PointCloudError`.
    2. **Frame**: centre on the centroid; axes = eigenvectors of the covariance by descending
       variance. Axes 1 and 2 point towards the positive third moment of the projections (their
       long tail); when that is ~0, towards the farther extreme point; axis 3 = axis 1 x axis 2,
       so the frame is right-handed. Every rule is intrinsic to the cloud, so a proper rotation
       of the cloud rotates the frame with it; a mirror image yields mirrored views.
    3. **Scale** isotropically so the largest extent spans ``S * (1 - 2 * margin)`` pixels, with
       the bounding box centred in each view.
    4. **Project** with a z-buffer. Each view is what a camera looking at the object would see
       (not mirrored), columns left to right and rows bottom to top:

       ========  =================  ===============  ==========================
       view      columns            rows (up)        camera on the side of
       ========  =================  ===============  ==========================
       view_0    axis 1             axis 2           +axis 3 (looks along -3)
       view_1    axis 1             axis 3           -axis 2 (looks along +2)
       view_2    axis 2             axis 3           +axis 1 (looks along -1)
       ========  =================  ===============  ==========================

       Depth is the nearest point per pixel: 255 for the nearest point of the object in that
       view, decreasing linearly with distance at 254 levels per largest extent (so depth and
       width share one scale; the farthest possible point gets 1). Background is 0.
    5. **Splat** (``splat > 0``): a square maximum filter of side ``2 * splat + 1`` pixels closes
       the gaps between sparse points, keeping the nearest depth where splats overlap.

    ``splat``, ``margin``, ``min_points``, ``max_points`` and ``image_size`` are checked as
    arguments (``ValueError``); only the points are client data.
    """
    size = check_image_size(image_size)
    _check_projection_arguments(size, splat, min_points, max_points, margin)
    cloud, magnitude = _validated_cloud(points, min_points=min_points, max_points=max_points)
    frame = _principal_coordinates(cloud, magnitude)
    return _render_depth_views(frame, size=size, splat=splat, margin=margin)


def _check_projection_arguments(
    size: int, splat: int, min_points: int, max_points: int, margin: float
) -> None:
    if isinstance(splat, bool) or not isinstance(splat, int) or not 0 <= splat <= size // 8:
        raise ValueError(f"splat must be an integer in [0, {size // 8}], got {splat!r}")
    if not 1 <= min_points <= max_points:
        raise ValueError(f"need 1 <= min_points <= max_points, got {min_points}, {max_points}")
    if not 0.0 <= margin < 0.5:
        raise ValueError(f"margin must lie in [0, 0.5), got {margin!r}")


def _validated_cloud(
    points: ArrayLike, *, min_points: int, max_points: int
) -> tuple[np.ndarray, float]:
    """The points as a numeric ``(N, 3)`` array (dtype unchanged) and their largest absolute
    coordinate, or :class:`PointCloudError`."""
    try:
        array = np.asarray(points)
    except Exception as exc:
        # Ragged lists, overflowing Python ints, objects numpy cannot coerce...
        raise PointCloudError(f"points are not a numeric array: {exc}") from exc
    if array.dtype.kind not in "iuf":
        raise PointCloudError(f"points must be integers or floats, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] != 3:
        raise PointCloudError(f"expected an (N, 3) array of points, got shape {array.shape}")
    count = array.shape[0]
    if count < min_points:
        raise PointCloudError(f"too few points: got {count}, need at least {min_points}")
    if count > max_points:
        raise PointCloudError(f"too many points: got {count}, the limit is {max_points}")
    # max/min propagate NaN and see inf, so a clean cloud costs no boolean N x 3 mask.
    high, low = array.max(), array.min()
    if array.dtype.kind == "f" and not (np.isfinite(high) and np.isfinite(low)):
        bad = count - int(np.count_nonzero(np.isfinite(array).all(axis=1)))
        raise PointCloudError(f"{bad} of {count} points have NaN or infinite coordinates")
    return array, max(float(high), -float(low))


def _principal_coordinates(cloud: np.ndarray, magnitude: float) -> NDArray[np.float64]:
    """The cloud in its canonical right-handed principal frame, as ``(3, N)`` float64.

    Rows are the coordinates along axes 1, 2, 3. The result carries an arbitrary positive scale
    factor, which rendering removes again.
    """
    if magnitude == 0.0:
        raise PointCloudError("degenerate point cloud: all points are identical")
    # One copy does three jobs: float64, units of the largest coordinate (squares and cubes stay
    # far from overflow when clients send 1e300, and the degeneracy test becomes relative), and
    # a (3, N) layout whose rows are contiguous. Thin products below use einsum rather than BLAS:
    # an N x 3 @ 3 x 3 matmul through threaded OpenBLAS ran 100x slower on a busy machine.
    centred = np.empty((3, cloud.shape[0]), dtype=np.float64)
    np.divide(cloud.T, magnitude, out=centred, dtype=np.float64)
    centred -= centred.mean(axis=1, keepdims=True)
    covariance = np.einsum("in,jn->ij", centred, centred) / centred.shape[1]
    _, eigenvectors = np.linalg.eigh(covariance)  # ascending eigenvalues, unit columns
    axes = np.ascontiguousarray(eigenvectors[:, ::-1])
    coords = centred  # projected in place, block by block, so the temporaries stay in cache
    for start in range(0, coords.shape[1], _PROJECTION_BLOCK):
        block = coords[:, start : start + _PROJECTION_BLOCK]
        block[...] = np.einsum("ji,jn->in", axes, block)
    extent = float(np.ptp(coords[0]))
    if not extent > _DEGENERATE_RELATIVE_EXTENT:
        raise PointCloudError(
            "degenerate point cloud: all points are (nearly) identical "
            f"(extent {extent * magnitude:.3g} at coordinates of magnitude {magnitude:.3g})"
        )
    for axis in (0, 1):
        if _preferred_sign(coords[axis]) < 0:
            axes[:, axis] *= -1.0
            coords[axis] *= -1.0
    # eigh's third vector is +-(axis 1 x axis 2); take the sign that makes the frame right-handed
    # rather than giving axis 3 a sign rule of its own. A rule of its own could leave the frame
    # left-handed, and the views would then identify an object with its mirror image; the cross
    # product commutes with proper rotations, so this choice stays rotation invariant.
    if float(np.dot(np.cross(axes[:, 0], axes[:, 1]), axes[:, 2])) < 0:
        coords[2] *= -1.0
    return coords


def _preferred_sign(projection: NDArray[np.float64]) -> float:
    """+1 or -1, intrinsic to the values: towards the long tail, else towards the farther end."""
    # einsum, not np.dot: a long ddot goes through threaded OpenBLAS, which spins on a busy box.
    count = projection.shape[0]
    second = float(np.einsum("n,n->", projection, projection)) / count
    third = float(np.einsum("n,n,n->", projection, projection, projection)) / count
    if abs(third) > _SIGN_TOLERANCE * second**1.5:
        return 1.0 if third > 0 else -1.0
    low, high = float(projection.min()), float(projection.max())
    if abs(high + low) > _SIGN_TOLERANCE * (high - low):
        return 1.0 if high > -low else -1.0
    # Symmetric along this axis, so the cloud itself offers no choice; eigh's is deterministic.
    return 1.0


# Per view: (column axis, up axis, depth axis, +1 if the camera sits on the depth axis's positive
# side). Each camera's right x up points at it, so no view is a mirror image.
_VIEW_LAYOUT: tuple[tuple[int, int, int, float], ...] = (
    (0, 1, 2, 1.0),
    (0, 2, 1, -1.0),
    (1, 2, 0, 1.0),
)


def _render_depth_views(
    coords: NDArray[np.float64], *, size: int, splat: int, margin: float
) -> NDArray[np.uint8]:
    """Z-buffer ``(3, N)`` principal coordinates into three ``size x size`` depth images.

    Every pass over the points goes through one reused scratch row: at 500k points each fresh
    temporary costs megabytes of page faults and memory traffic.
    """
    count = coords.shape[1]
    low = coords.min(axis=1)
    high = coords.max(axis=1)
    largest = float((high - low).max())
    scale = size * (1.0 - 2.0 * margin) / largest
    offset = size / 2.0 - (low + high) / 2.0 * scale  # centres the bounding box
    scratch = np.empty(count, dtype=np.float64)
    cells = np.empty((3, count), dtype=np.int32)
    for axis in range(3):
        np.multiply(coords[axis], scale, out=scratch)
        scratch += offset[axis]
        # Pixel positions lie in [S * margin, S * (1 - margin)] up to rounding, so the truncating
        # cast is floor (a rounding-negative -1e-13 becomes 0, as clipping would make it) and
        # only the far edge, exactly S when margin is 0, needs clipping.
        cells[axis] = scratch
    np.minimum(cells, size - 1, out=cells)
    depth_step = 254.0 / largest
    depth = np.empty(count, dtype=np.uint8)
    pixel = np.empty(count, dtype=np.int32)
    views = np.zeros((3, size * size), dtype=np.uint8)
    for view, (column_axis, up_axis, depth_axis, camera_side) in enumerate(_VIEW_LAYOUT):
        nearest = float(high[depth_axis] if camera_side > 0 else -low[depth_axis])
        # Nearest point -> 255, 254 levels per largest extent, so the farthest is still >= 1.
        # The values lie in [1.5, 255.5] up to rounding: +0.5 and truncation round half up.
        np.multiply(coords[depth_axis], camera_side * depth_step, out=scratch)
        scratch += 255.5 - nearest * depth_step
        depth[:] = scratch
        np.subtract(size - 1, cells[up_axis], out=pixel)  # rows run bottom to top
        pixel *= size
        pixel += cells[column_axis]
        np.maximum.at(views[view], pixel, depth)  # z-buffer: the nearest (brightest) point wins
    images = views.reshape(3, size, size)
    lit = np.count_nonzero(views, axis=1)
    for view, pixels in enumerate(lit):
        if pixels < MIN_VIEW_PIXELS:
            raise PointCloudError(
                f"view_{view} of the cloud covers {int(pixels)} pixel(s) (at least "
                f"{MIN_VIEW_PIXELS} needed): the points are (nearly) collinear or clustered at "
                "a few spots; send the segmented object's surface points"
            )
    if splat:
        images = _max_filter(images, splat)
    return images


def _max_filter(images: NDArray[np.uint8], radius: int) -> NDArray[np.uint8]:
    """Square maximum filter of side ``2 * radius + 1`` over the last two axes (separable)."""
    out = images.copy()
    for axis in (1, 2):
        source = out.copy()
        length = source.shape[axis]
        for shift in range(1, min(radius, length - 1) + 1):
            head = [slice(None)] * 3
            tail = [slice(None)] * 3
            head[axis] = slice(shift, None)
            tail[axis] = slice(None, -shift)
            np.maximum(out[tuple(head)], source[tuple(tail)], out=out[tuple(head)])
            np.maximum(out[tuple(tail)], source[tuple(head)], out=out[tuple(tail)])
    return out
