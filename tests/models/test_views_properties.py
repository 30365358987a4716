"""Properties of the view pipeline on hostile input: garbage only ever raises the domain error.

``tests/models/test_views.py`` fuzzes raw and mutated bytes, arrays and random clouds. These
properties go where random bytes rarely reach: PNG files that are *well-formed* (right
signature, chunk lengths and CRCs) around random headers and payloads, so Pillow's decoders,
not its signature check, meet the garbage; JPEG headers announcing any size; Pillow images of
every mode; files of formats we refuse; arbitrary Python objects as views and as point clouds;
and point clouds that are nearly degenerate at every scale a float allows.

The contract checked everywhere: the call either returns the documented shape and dtype, or
raises a subclass of :class:`models.errors.InvalidInputError` (what the service turns into a
4xx). Anything else (``OSError``, ``ValueError``, ``SyntaxError``, ``struct.error``,
``ZeroDivisionError``, a NumPy warning turned error...) is a bug.
"""

from __future__ import annotations

import contextlib
import io
import struct
import zlib
from typing import Any

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from PIL import Image

from models.errors import ImageDecodeError, InvalidInputError, PointCloudError
from models.views import ViewTriplet, decode_image, orthographic_views

PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SMALL_LIMIT = 64 * 64  # keeps generated images cheap; larger ones must be refused by size


def decoded_or_refused(call: Any, *args: Any, **kwargs: Any) -> Any:
    """Run ``call``; return its result, or None when it raised the domain error."""
    try:
        result = call(*args, **kwargs)
    except InvalidInputError as exc:
        event(f"refused: {type(exc).__name__}")
        return None
    event("accepted")
    return result


def check_grey(result: Any) -> None:
    if result is None:
        return
    assert isinstance(result, np.ndarray) and result.dtype == np.uint8
    assert result.ndim == 2 and result.size > 0


# --------------------------------------------------------------------------------------------
# Well-formed PNG containers around garbage
# --------------------------------------------------------------------------------------------


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


#: (bit depth, colour type, samples per pixel) that the PNG specification allows.
PNG_KINDS = [
    (1, 0, 1),
    (8, 0, 1),
    (16, 0, 1),
    (8, 2, 3),
    (16, 2, 3),
    (2, 3, 1),
    (8, 3, 1),
    (8, 4, 2),
    (8, 6, 4),
    (16, 6, 4),
]


@st.composite
def structured_pngs(draw: st.DrawFn) -> bytes:
    """A PNG whose chunks are all valid containers (lengths, CRCs) with random contents.

    Half of them are geometrically valid (allowed depth/colour pair, small size, scanlines of
    the right length with random filter bytes) so that many decode and the decoders' inner
    paths run; the other half have any header at all.
    """
    if draw(st.booleans()):
        depth, colour, samples = draw(st.sampled_from(PNG_KINDS))
        width, height = draw(st.integers(1, 32)), draw(st.integers(1, 32))
    else:
        width = draw(st.one_of(st.integers(0, 70), st.integers(0, 2**31 - 1)))
        height = draw(st.one_of(st.integers(0, 70), st.integers(0, 2**31 - 1)))
        depth = draw(st.sampled_from([1, 2, 4, 8, 16, 0, 3, 7, 32]))
        colour = draw(st.sampled_from([0, 2, 3, 4, 6, 1, 5, 7]))
        samples = 4
    interlace = draw(st.sampled_from([0, 0, 1, 2]))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace)
    chunks = [png_chunk(b"IHDR", ihdr)]
    if colour == 3 or draw(st.booleans()):
        entries = draw(st.integers(0, 300))
        chunks.append(png_chunk(b"PLTE", draw(st.binary(min_size=entries, max_size=entries))))
    if draw(st.booleans()):
        chunks.append(png_chunk(b"tRNS", draw(st.binary(max_size=40))))
    # Scanlines as a decoder expects them: a filter byte (0-4 valid) and the row's bytes.
    row = (min(width, 70) * max(depth, 1) * samples + 7) // 8
    lines = min(height, 70)
    filters = draw(st.lists(st.integers(0, 4), min_size=lines, max_size=lines))
    if lines and draw(st.integers(0, 9)) == 0:
        filters[draw(st.integers(0, lines - 1))] = draw(st.integers(5, 255))
    body = draw(st.binary(min_size=row * lines, max_size=row * lines))
    raw = b"".join(bytes([f]) + body[i * row : (i + 1) * row] for i, f in enumerate(filters))
    if draw(st.integers(0, 3)) == 0:
        raw = raw[: draw(st.integers(0, len(raw)))]
    payload = zlib.compress(raw) if draw(st.integers(0, 9)) else raw
    cut = len(payload)
    if draw(st.booleans()):
        cut = draw(st.integers(0, len(payload)))
    chunks.append(png_chunk(b"IDAT", payload[:cut]))
    if cut < len(payload) and draw(st.integers(0, 3)):
        chunks.append(png_chunk(b"IDAT", payload[cut:]))
    if draw(st.integers(0, 3)):
        chunks.append(png_chunk(b"IEND", b""))
    return b"\x89PNG\r\n\x1a\n" + b"".join(chunks)


@PROPERTY
@given(data=structured_pngs())
def test_well_formed_pngs_with_random_headers_and_payloads(data: bytes) -> None:
    check_grey(decoded_or_refused(decode_image, data, max_pixels=SMALL_LIMIT))


@st.composite
def jpeg_headers(draw: st.DrawFn) -> bytes:
    """SOI, a SOF0 announcing any size and component count, then garbage entropy data."""
    height, width = draw(st.integers(0, 65535)), draw(st.integers(0, 65535))
    components = draw(st.integers(0, 5))
    sof = struct.pack(">BHHB", 8, height, width, components) + b"".join(
        struct.pack(">BBB", i + 1, 0x11, 0) for i in range(components)
    )
    segment = b"\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof
    return b"\xff\xd8" + segment + draw(st.binary(max_size=200)) + b"\xff\xd9"


@PROPERTY
@given(data=jpeg_headers())
def test_jpeg_headers_announcing_any_size(data: bytes) -> None:
    result = decoded_or_refused(decode_image, data, max_pixels=SMALL_LIMIT)
    check_grey(result)
    if result is not None:
        assert result.size <= SMALL_LIMIT


# --------------------------------------------------------------------------------------------
# Formats we refuse, Pillow images of every mode
# --------------------------------------------------------------------------------------------

REFUSED_FORMATS = ("GIF", "BMP", "TIFF", "WEBP", "PPM", "ICO", "TGA")


@PROPERTY
@given(
    fmt=st.sampled_from(REFUSED_FORMATS),
    side=st.integers(1, 24),
    seed=st.integers(0, 2**16),
    edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4),
)
def test_other_formats_are_always_refused_as_decode_errors(
    fmt: str, side: int, seed: int, edits: list[tuple[int, int]]
) -> None:
    pixels = np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format=fmt)
    data = bytearray(buf.getvalue())
    for position, value in edits:
        data[position % len(data)] = value
    try:
        decode_image(bytes(data))
    except ImageDecodeError:
        return
    raise AssertionError(f"{fmt} bytes were decoded; only PNG and JPEG are accepted")


PIL_MODES = (
    "1",
    "L",
    "P",
    "RGB",
    "RGBA",
    "CMYK",
    "YCbCr",
    "LAB",
    "HSV",
    "I",
    "F",
    "LA",
    "PA",
    "RGBX",
    "RGBa",
    "La",
    "I;16",
    "I;16B",
)


@PROPERTY
@given(
    mode=st.sampled_from(PIL_MODES),
    width=st.integers(0, 40),
    height=st.integers(0, 40),
    seed=st.integers(0, 2**16),
)
def test_pillow_images_of_every_mode(mode: str, width: int, height: int, seed: int) -> None:
    try:
        image = Image.new(mode, (width, height))
    except (ValueError, OSError):
        event("mode not constructible")
        return
    noise = np.random.default_rng(seed).integers(0, 256, width * height * 8, dtype=np.uint8)
    with contextlib.suppress(ValueError, OSError):  # else keep the blank image
        image.frombytes(noise.tobytes()[: len(image.tobytes())])
    result = decoded_or_refused(decode_image, image)
    check_grey(result)
    if result is not None:
        assert result.shape == (height, width)


# --------------------------------------------------------------------------------------------
# Arbitrary Python objects where views or points belong
# --------------------------------------------------------------------------------------------

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(),
    st.text(max_size=5),
    st.binary(max_size=8),
    st.complex_numbers(),
)
junk = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.tuples(inner, inner),
        st.dictionaries(st.text(max_size=3), inner, max_size=3),
    ),
    max_leaves=12,
)


@PROPERTY
@given(views=st.one_of(junk, st.lists(junk, min_size=3, max_size=3)))
def test_arbitrary_objects_as_views(views: Any) -> None:
    result = decoded_or_refused(ViewTriplet.from_images, views, image_size=32)
    if result is not None:
        assert result.views.shape == (3, 32, 32)


@PROPERTY
@given(points=st.one_of(junk, st.lists(st.lists(scalars, min_size=3, max_size=3), max_size=40)))
def test_arbitrary_objects_as_point_clouds(points: Any) -> None:
    try:
        views = orthographic_views(points, image_size=32, min_points=4)
    except PointCloudError:
        event("refused")
        return
    assert views.shape == (3, 32, 32) and views.dtype == np.uint8


# --------------------------------------------------------------------------------------------
# Nearly degenerate clouds at every float scale
# --------------------------------------------------------------------------------------------


@st.composite
def awkward_clouds(draw: st.DrawFn) -> np.ndarray:
    """A line, plane or blob at magnitudes from subnormal to 1e300, with tiny jitter."""
    n = draw(st.integers(4, 60))
    rank = draw(st.sampled_from([0, 1, 2, 3]))
    scale = 10.0 ** draw(st.integers(-310, 300))
    offset = 10.0 ** draw(st.integers(-300, 300)) * draw(st.sampled_from([-1.0, 0.0, 1.0]))
    jitter = 10.0 ** draw(st.integers(-20, 0))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    basis = rng.standard_normal((3, 3))
    coefficients = rng.standard_normal((n, 3))
    coefficients[:, rank:] *= jitter if draw(st.booleans()) else 0.0
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        cloud = (coefficients @ basis) * scale + offset
    dtype = draw(st.sampled_from([np.float64, np.float32, np.float16]))
    with np.errstate(over="ignore"):
        return cloud.astype(dtype)


@PROPERTY
@given(cloud=awkward_clouds())
def test_nearly_degenerate_clouds_at_any_scale(cloud: np.ndarray) -> None:
    with np.errstate(all="raise"):  # a silent overflow/NaN inside would be a bug too
        try:
            views = orthographic_views(cloud, image_size=32, min_points=4)
        except PointCloudError as exc:
            event("refused: " + " ".join(str(exc).split()[2:5]))
            return
    event("rendered")
    assert views.shape == (3, 32, 32) and views.dtype == np.uint8
    assert all(view.max() == 255 for view in views)  # the nearest point is always drawn


# --------------------------------------------------------------------------------------------
# View shape limits (issue 16: a 1x1 view was accepted and scaled up 128x)
# --------------------------------------------------------------------------------------------


@PROPERTY
@given(
    width=st.integers(1, 300),
    height=st.integers(1, 300),
    min_side=st.integers(1, 64),
    max_aspect=st.floats(1.0, 20.0),
)
def test_views_outside_the_shape_limits_are_refused_naming_the_view(
    width: int, height: int, min_side: int, max_aspect: float
) -> None:
    buf = io.BytesIO()
    Image.new("L", (width, height), 128).save(buf, format="PNG")
    ok = io.BytesIO()
    Image.new("L", (64, 64), 128).save(ok, format="PNG")
    views = [ok.getvalue(), buf.getvalue(), ok.getvalue()]
    allowed = min(width, height) >= min_side and max(width, height) <= max_aspect * min(
        width, height
    )
    allowed_ok = min_side <= 64  # the two 64x64 views
    try:
        ViewTriplet.from_images(views, image_size=32, min_side=min_side, max_aspect=max_aspect)
    except ImageDecodeError as exc:
        assert not (allowed and allowed_ok)
        assert str(exc).startswith("view_0" if not allowed_ok else "view_1")
        assert "px" in str(exc)
    else:
        assert allowed and allowed_ok
