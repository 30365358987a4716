"""Client images become grey (or RGB) ``uint8`` views: the view sizes a backbone accepts
(:func:`check_image_size`), decoding PNG/JPEG bytes, arrays and Pillow images under byte and pixel
limits (:func:`decode_image`, :func:`decode_image_rgb`), and fitting a view into the model's
``S x S`` square (:func:`to_model_input`)."""

from __future__ import annotations

import io
from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageOps, UnidentifiedImageError

from models.errors import ImageDecodeError, ImageTooLargeError, InvalidInputError

DEFAULT_IMAGE_SIZE = 128
"""Side of each view in pixels: OrthographicNet's resolution, and cheap on CPU."""
DEFAULT_MAX_IMAGE_PIXELS = 25_000_000
"""Most pixels decoded per image (width * height), checked before any pixel is decoded: a PNG
over it is refused, a JPEG over it is decoded at 1/2, 1/4 or 1/8 scale to fit (see
:func:`jpeg_scale`). The service passes ``DEN3D_MAX_IMAGE_PIXELS``, far lower."""
DEFAULT_MAX_IMAGE_BYTES = 20 * 1024 * 1024
"""Largest encoded image accepted; a 25 MP photo as JPEG is well under this."""

# Backbones downsample by 32, so view sides are multiples of it; 1024 bounds memory per batch.
_IMAGE_SIZE_STEP = 32
_MAX_IMAGE_SIZE = 1024

# Formats accepted as *bytes*. Pillow reports multi-picture JPEGs (phone cameras) as MPO; their
# first frame is an ordinary JPEG.
_DECODE_FORMATS = ("PNG", "JPEG")
_ACCEPTED_FORMATS = frozenset({"PNG", "JPEG", "MPO"})

ImageSource: TypeAlias = bytes | bytearray | memoryview | np.ndarray | Image.Image
"""One view as a client may send it: encoded PNG/JPEG bytes, a pixel array, or a Pillow image."""

_BYTES_TYPES = (bytes, bytearray, memoryview)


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
