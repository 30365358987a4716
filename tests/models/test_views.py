"""Tests for :mod:`models.views`: client images and point clouds -> view triplets -> tensors."""

from __future__ import annotations

import io
import struct
import time
import zlib
from typing import Any, Literal

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

from models import views as views_module
from models.errors import (
    ImageDecodeError,
    ImageTooLargeError,
    InvalidInputError,
    PointCloudError,
    ViewCountError,
)
from models.views import (
    DEFAULT_IMAGE_SIZE,
    PREPROCESSING_VERSION,
    ViewTriplet,
    check_image_size,
    decode_image,
    decode_image_rgb,
    decoded_pixels,
    orthographic_views,
    preprocessing_identity,
    stack_tensors,
    to_model_input,
)

# Bounded so the whole file runs in seconds; deadline off because CI machines are shared.
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def encode(image: Image.Image, fmt: str, **options: Any) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, **options)
    return buffer.getvalue()


def grey_png(value: int, size: tuple[int, int] = (32, 32)) -> bytes:
    """A uniform grey PNG of ``size`` = (width, height)."""
    return encode(Image.new("L", size, value), "PNG")


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR announces ``width x height`` grey pixels but which holds no pixel data.

    Costs a few bytes to build; if the decoder ever read pixels it would fail with "truncated",
    so getting ImageTooLargeError proves the size was checked before decoding.
    """
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", header)
        + png_chunk(b"IDAT", b"")
        + png_chunk(b"IEND", b"")
    )


def bt601(r: int, g: int, b: int) -> int:
    """Pillow's fixed-point BT.601 luma, written out independently of the code under test."""
    return (r * 19595 + g * 38470 + b * 7471 + 0x8000) >> 16


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation (det = +1)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def object_cloud(seed: int = 0, count: int = 3000) -> np.ndarray:
    """An anisotropic blob with an asymmetric handle: distinct variances, clear skewness."""
    rng = np.random.default_rng(seed)
    body = rng.normal(size=(count, 3)) * [3.0, 1.5, 0.5]
    handle = rng.normal(size=(count // 5, 3)) * 0.3 + [4.0, 1.5, 0.4]
    return np.vstack([body, handle])


def occupancy_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels that are object in one set of views and background in the other."""
    return float(np.mean((a > 0) != (b > 0)))


def depth_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute depth difference over pixels that are object in both."""
    both = (a > 0) & (b > 0)
    return float(np.abs(a.astype(int) - b.astype(int))[both].mean())


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    return object_cloud()


@pytest.fixture(scope="module")
def cloud_views(cloud: np.ndarray) -> np.ndarray:
    return orthographic_views(cloud)


# --------------------------------------------------------------------------------------------
# Image size and preprocessing identity
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [32, 64, 128, 224, 1024])
def test_check_image_size_accepts_multiples_of_32(size: int) -> None:
    assert check_image_size(size) == size


@pytest.mark.parametrize("size", [0, -32, 16, 31, 100, 129, 1056, 2048, True, 128.0, "128"])
def test_check_image_size_rejects_others(size: Any) -> None:
    with pytest.raises(ValueError):
        check_image_size(size)


def test_preprocessing_identity_names_version_and_size() -> None:
    identity = preprocessing_identity(128)
    assert identity.startswith(f"views-{PREPROCESSING_VERSION}:")
    assert "size=128" in identity
    for detail in ("grey=bt601", "resize=bilinear-aa", "range=[-1,1]", "order=v0,v1,v2"):
        assert detail in identity
    assert preprocessing_identity() == preprocessing_identity(DEFAULT_IMAGE_SIZE)
    assert preprocessing_identity(64) != identity
    assert "size=64" in preprocessing_identity(64)


def test_preprocessing_identity_rejects_bad_size() -> None:
    with pytest.raises(ValueError):
        preprocessing_identity(100)


# --------------------------------------------------------------------------------------------
# decode_image: bytes
# --------------------------------------------------------------------------------------------


def test_grey_png_roundtrips_exactly() -> None:
    pixels = np.random.default_rng(1).integers(0, 256, (17, 23), dtype=np.uint8)
    decoded = decode_image(encode(Image.fromarray(pixels), "PNG"))
    assert decoded.dtype == np.uint8
    np.testing.assert_array_equal(decoded, pixels)


@pytest.mark.parametrize(
    ("colour", "expected"),
    [((255, 0, 0), 76), ((0, 255, 0), 150), ((0, 0, 255), 29), ((200, 100, 50), None)],
)
def test_rgb_png_uses_bt601_luma(colour: tuple[int, int, int], expected: int | None) -> None:
    decoded = decode_image(encode(Image.new("RGB", (5, 4), colour), "PNG"))
    assert decoded.shape == (4, 5)
    assert np.all(decoded == (expected if expected is not None else bt601(*colour)))


def test_rgb_png_matches_pillow_grey_conversion() -> None:
    rgb = np.random.default_rng(2).integers(0, 256, (31, 29, 3), dtype=np.uint8)
    image = Image.fromarray(rgb)
    np.testing.assert_array_equal(
        decode_image(encode(image, "PNG")), np.asarray(image.convert("L"))
    )


def test_rgba_png_is_composited_on_black() -> None:
    rgba = np.zeros((1, 4, 4), dtype=np.uint8)
    rgba[0, :, :3] = 200
    rgba[0, :, 3] = [0, 128, 255, 64]
    decoded = decode_image(encode(Image.fromarray(rgba), "PNG"))
    # 200 * alpha / 255, rounded: 0, 100.4, 200, 50.2
    np.testing.assert_array_equal(decoded, [[0, 100, 200, 50]])


def test_grey_alpha_png_is_composited_on_black() -> None:
    la = np.dstack([np.full((2, 2), 200, np.uint8), np.array([[0, 128], [255, 64]], np.uint8)])
    image = Image.fromarray(la)
    assert image.mode == "LA"
    np.testing.assert_array_equal(decode_image(encode(image, "PNG")), [[0, 100], [200, 50]])


def test_palette_png_goes_through_palette() -> None:
    image = Image.new("P", (3, 2), 0)
    image.putpalette([255, 0, 0, 0, 255, 0, 10, 20, 30])
    image.putpixel((1, 0), 1)
    image.putpixel((2, 1), 2)
    decoded = decode_image(encode(image, "PNG"))
    red, green, dark = bt601(255, 0, 0), bt601(0, 255, 0), bt601(10, 20, 30)
    np.testing.assert_array_equal(decoded, [[red, green, red], [red, red, dark]])


def test_palette_png_transparency_becomes_black() -> None:
    image = Image.new("P", (2, 1), 0)
    image.putpalette([255, 0, 0, 0, 255, 0])
    image.putpixel((1, 0), 1)
    decoded = decode_image(encode(image, "PNG", transparency=1))
    np.testing.assert_array_equal(decoded, [[bt601(255, 0, 0), 0]])


def test_grey_png_colour_key_transparency_becomes_black() -> None:
    image = Image.fromarray(np.array([[10, 20], [30, 40]], np.uint8))
    np.testing.assert_array_equal(
        decode_image(encode(image, "PNG", transparency=20)), [[10, 0], [30, 40]]
    )


def test_16_bit_png_is_rounded_to_8_bits() -> None:
    samples = np.array([[0, 257 * 100, 65535], [257 * 3, 128, 129]], dtype=np.uint16)
    image = Image.fromarray(samples)
    assert image.mode.startswith("I;16")
    decoded = decode_image(encode(image, "PNG"))
    # round(v * 255 / 65535): 128 -> 0.498 -> 0, 129 -> 0.502 -> 1
    np.testing.assert_array_equal(decoded, [[0, 100, 255], [3, 0, 1]])


def test_grey_jpeg_is_close() -> None:
    decoded = decode_image(encode(Image.new("L", (16, 16), 100), "JPEG", quality=95))
    assert decoded.shape == (16, 16)
    assert np.abs(decoded.astype(int) - 100).max() <= 2


def test_colour_jpeg_is_close_to_luma() -> None:
    decoded = decode_image(encode(Image.new("RGB", (16, 16), (200, 50, 50)), "JPEG", quality=95))
    assert np.abs(decoded.astype(int) - bt601(200, 50, 50)).max() <= 3


def test_cmyk_jpeg_is_converted() -> None:
    decoded = decode_image(encode(Image.new("CMYK", (8, 8), (0, 255, 255, 0)), "JPEG"))
    assert abs(int(decoded[4, 4]) - bt601(255, 0, 0)) <= 3


@pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
def test_exif_orientation_is_applied(fmt: str) -> None:
    exif = Image.Exif()
    exif[0x0112] = 6  # stored sideways: "rotate 90 degrees clockwise to display"
    wide = Image.new("L", (20, 10), 0)
    assert decode_image(encode(wide, fmt, exif=exif.tobytes())).shape == (20, 10)


def test_bytes_like_inputs_are_accepted() -> None:
    data = grey_png(77, (3, 2))
    for variant in (bytearray(data), memoryview(data)):
        np.testing.assert_array_equal(decode_image(variant), np.full((2, 3), 77))


@pytest.mark.parametrize("fmt", ["GIF", "BMP", "TIFF", "WEBP", "ICO", "PPM"])
def test_other_formats_are_rejected_by_name(fmt: str) -> None:
    try:
        data = encode(Image.new("RGB", (8, 8), (10, 20, 30)), fmt)
    except (KeyError, OSError):
        pytest.skip(f"this Pillow cannot write {fmt}")
    with pytest.raises(ImageDecodeError, match=fmt):
        decode_image(data)


@pytest.mark.parametrize(
    "data",
    [b"", b"hello, world", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", bytes(1000)],
    ids=["empty", "text", "png-signature-only", "jpeg-soi-only", "zeros"],
)
def test_undecodable_bytes_raise_decode_error(data: bytes) -> None:
    with pytest.raises(ImageDecodeError):
        decode_image(data)


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_truncated_images_raise_decode_error(fmt: str) -> None:
    noise = np.random.default_rng(3).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    data = encode(Image.fromarray(noise), fmt)
    with pytest.raises(ImageDecodeError):
        decode_image(data[: len(data) // 2])


def test_zero_size_png_header_raises_decode_error() -> None:
    with pytest.raises(ImageDecodeError):
        decode_image(png_header_only(0, 10))


def test_pixel_limit_is_checked_before_decoding() -> None:
    # Under Pillow's own bomb limit, so this is our check; the missing pixel data would
    # otherwise surface as "truncated".
    with pytest.raises(ImageTooLargeError, match="6000x6000"):
        decode_image(png_header_only(6000, 6000))
    with pytest.raises(ImageDecodeError, match="truncated"):
        decode_image(png_header_only(100, 100))


def test_decompression_bomb_is_rejected_fast() -> None:
    bomb = png_header_only(30000, 30000)
    started = time.perf_counter()
    with pytest.raises(ImageTooLargeError):
        decode_image(bomb)
    assert time.perf_counter() - started < 1.0
    assert len(bomb) < 100


def test_highly_compressed_large_png_is_rejected() -> None:
    data = encode(Image.new("L", (2000, 2000), 0), "PNG")  # ~4 MP of zeros in a few kB
    assert len(data) < 50_000
    with pytest.raises(ImageTooLargeError):
        decode_image(data, max_pixels=1_000_000)


def test_a_jpeg_over_the_pixel_bound_is_decoded_at_the_least_reduction_that_fits() -> None:
    rng = np.random.default_rng(0)
    photo = Image.fromarray(rng.integers(0, 255, (3000, 4000, 3), dtype=np.uint8))
    data = encode(photo, "JPEG")
    # 12 MP: 1/2 is still 3 MP, 1/4 (1000 x 750) fits 2 MP.
    assert decode_image(data, max_pixels=2_097_152).shape == (750, 1000)
    assert decoded_pixels(data, 2_097_152) == 750_000
    assert decode_image_rgb(data, max_pixels=4_000_000).shape == (1500, 2000, 3)
    with pytest.raises(ImageTooLargeError, match="500x375"):  # even 1/8 is over the bound
        decode_image(data, max_pixels=100_000)
    # Within the bound nothing changes: the same pixels as a full decode.
    small = encode(photo.resize((400, 300)), "JPEG")
    full = np.asarray(Image.open(io.BytesIO(small)).convert("L"))
    assert np.array_equal(decode_image(small, max_pixels=120_000), full)
    assert decoded_pixels(small, 120_000) == 120_000


def test_a_png_over_the_pixel_bound_is_refused_before_decoding() -> None:
    data = encode(Image.new("RGB", (4000, 4000)), "PNG")  # 46 KB of zeros, 48 MB decoded
    assert decoded_pixels(data, 2_097_152) == 16_000_000
    started = time.perf_counter()
    with pytest.raises(ImageTooLargeError, match="4000x4000"):
        decode_image(data, max_pixels=2_097_152)
    assert time.perf_counter() - started < 0.1
    assert decoded_pixels(b"not an image", 2_097_152) == 0


def test_max_pixels_is_inclusive() -> None:
    data = grey_png(9, (100, 100))
    assert decode_image(data, max_pixels=10_000).shape == (100, 100)
    with pytest.raises(ImageTooLargeError):
        decode_image(data, max_pixels=9_999)


def test_max_bytes_is_enforced() -> None:
    data = grey_png(9, (100, 100))
    assert decode_image(data, max_bytes=len(data)).shape == (100, 100)
    with pytest.raises(ImageTooLargeError, match="bytes"):
        decode_image(data, max_bytes=len(data) - 1)


# --------------------------------------------------------------------------------------------
# decode_image: arrays and Pillow images
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("array", "expected"),
    [
        (np.full((4, 5), 51, np.uint8), 51),
        (np.full((4, 5, 1), 51, np.uint8), 51),
        (np.full((4, 5), 0.2, np.float32), 51),
        (np.full((4, 5), 0.2, np.float64), 51),
        (np.full((4, 5, 1), 0.2, np.float16), 51),
        (np.full((4, 5), 257 * 51, np.uint16), 51),
        (np.full((4, 5), 51, np.int64), 51),
        (np.ones((4, 5), bool), 255),
        (np.tile(np.array([255, 0, 0], np.uint8), (4, 5, 1)), bt601(255, 0, 0)),
        (np.tile(np.array([1.0, 0.0, 0.0]), (4, 5, 1)), bt601(255, 0, 0)),
        (np.tile(np.array([200, 200, 200, 128], np.uint8), (4, 5, 1)), 100),
        (np.tile(np.array([200, 128], np.uint8), (4, 5, 1)), 100),
    ],
    ids=[
        "u8-hw",
        "u8-hw1",
        "f32",
        "f64",
        "f16-hw1",
        "u16",
        "i64",
        "bool",
        "u8-rgb",
        "f64-rgb",
        "u8-rgba",
        "u8-la",
    ],
)
def test_arrays_of_several_layouts_and_dtypes(array: np.ndarray, expected: int) -> None:
    decoded = decode_image(array)
    assert decoded.dtype == np.uint8
    assert decoded.shape == (4, 5)
    assert np.all(decoded == expected)


def test_array_result_is_a_copy() -> None:
    array = np.full((3, 3), 10, np.uint8)
    decoded = decode_image(array)
    array[:] = 99
    assert np.all(decoded == 10)
    assert decoded.flags.c_contiguous


@pytest.mark.parametrize(
    "array",
    [
        np.zeros((0, 5), np.uint8),
        np.zeros((5, 0, 3), np.uint8),
        np.zeros(5, np.uint8),
        np.zeros((2, 2, 5), np.uint8),
        np.zeros((2, 2, 3, 1), np.uint8),
        np.array(3, np.uint8),
        np.full((2, 2), 1.5),
        np.full((2, 2), -0.1, np.float32),
        np.array([[0.5, np.nan]]),
        np.array([[0.5, np.inf]]),
        np.full((2, 2), 256, np.int32),
        np.full((2, 2), -1, np.int8),
        np.zeros((2, 2), np.complex64),
        np.array([["a", "b"]]),
        np.array([[None, None]], dtype=object),
    ],
    ids=[
        "zero-rows",
        "zero-cols",
        "1-d",
        "5-channels",
        "4-d",
        "0-d",
        "float-over-1",
        "float-negative",
        "nan",
        "inf",
        "int-over-255",
        "int-negative",
        "complex",
        "strings",
        "objects",
    ],
)
def test_bad_arrays_raise_decode_error(array: np.ndarray) -> None:
    with pytest.raises(ImageDecodeError):
        decode_image(array)


def test_array_pixel_limit() -> None:
    with pytest.raises(ImageTooLargeError):
        decode_image(np.zeros((101, 100), np.uint8), max_pixels=10_000)


def test_pillow_images_of_several_modes() -> None:
    np.testing.assert_array_equal(decode_image(Image.new("L", (3, 2), 40)), np.full((2, 3), 40))
    rgb = decode_image(Image.new("RGB", (3, 2), (0, 255, 0)))
    assert np.all(rgb == bt601(0, 255, 0))
    assert np.all(decode_image(Image.new("1", (3, 2), 1)) == 255)
    wide = Image.fromarray(np.full((2, 3), 257 * 7, np.uint16))
    assert np.all(decode_image(wide) == 7)
    assert np.all(decode_image(Image.new("F", (3, 2), 0.2)) == 51)


def test_caller_pillow_image_is_not_mutated() -> None:
    image = Image.new("RGB", (3, 2), (1, 2, 3))
    decode_image(image)
    assert image.mode == "RGB"
    assert image.size == (3, 2)


@pytest.mark.parametrize("value", ["image.png", 42, [[0, 1], [2, 3]], None])
def test_unsupported_input_types(value: Any) -> None:
    with pytest.raises(ImageDecodeError, match="unsupported image type"):
        decode_image(value)


# --------------------------------------------------------------------------------------------
# to_model_input
# --------------------------------------------------------------------------------------------


def test_square_image_of_target_size_is_unchanged() -> None:
    grey = np.random.default_rng(4).integers(0, 256, (64, 64), dtype=np.uint8)
    out = to_model_input(grey, 64)
    np.testing.assert_array_equal(out, grey)
    assert out is not grey


@pytest.mark.parametrize("shape", [(1, 1), (2, 2), (7, 7), (300, 300)])
def test_uniform_square_images_stay_uniform(shape: tuple[int, int]) -> None:
    out = to_model_input(np.full(shape, 200, np.uint8), 128)
    assert out.shape == (128, 128)
    assert out.dtype == np.uint8
    assert np.all(out == 200)


def test_wide_image_is_padded_top_and_bottom() -> None:
    out = to_model_input(np.full((50, 100), 255, np.uint8), 128)  # fits as 128 x 64
    assert np.all(out[32:96] == 255)
    assert np.all(out[:32] == 0)
    assert np.all(out[96:] == 0)


def test_tall_image_is_padded_left_and_right() -> None:
    out = to_model_input(np.full((100, 50), 255, np.uint8), 128)
    assert np.all(out[:, 32:96] == 255)
    assert np.all(out[:, :32] == 0)
    assert np.all(out[:, 96:] == 0)


def test_odd_aspect_ratio_is_centred() -> None:
    out = to_model_input(np.full((3, 5), 200, np.uint8), 128)  # height round(76.8) = 77
    rows = np.nonzero(out.any(axis=1))[0]
    assert (rows[0], rows[-1]) == (25, 101)
    assert np.all(out[25:102] == 200)


def test_extreme_aspect_ratio_keeps_at_least_one_row() -> None:
    out = to_model_input(np.full((1, 1000), 200, np.uint8), 128)
    rows = np.nonzero(out.any(axis=1))[0]
    assert rows.tolist() == [63]
    assert np.all(out[63] == 200)


def test_downscaling_is_antialiased() -> None:
    # Every 4th column white: antialiased downscaling by 4 gives ~64 grey everywhere, whereas
    # point sampling (nearest or plain bilinear) would land on the black columns only.
    stripes = np.zeros((512, 512), np.uint8)
    stripes[:, ::4] = 255
    out = to_model_input(stripes, 128)
    assert out.min() >= 40 and out.max() <= 90
    assert abs(float(out.mean()) - 255 / 4) < 3


@pytest.mark.parametrize(
    "grey",
    [np.zeros((4, 4), np.float32), np.zeros((4, 4, 1), np.uint8), np.zeros((0, 4), np.uint8)],
)
def test_to_model_input_rejects_non_grey_uint8(grey: np.ndarray) -> None:
    with pytest.raises(ImageDecodeError):
        to_model_input(grey, 128)


def test_to_model_input_rejects_bad_size() -> None:
    with pytest.raises(ValueError):
        to_model_input(np.zeros((4, 4), np.uint8), 100)


# --------------------------------------------------------------------------------------------
# ViewTriplet
# --------------------------------------------------------------------------------------------


def test_from_images_keeps_view_order_and_values() -> None:
    triplet = ViewTriplet.from_images([grey_png(10), grey_png(100), grey_png(200)])
    assert triplet.image_size == 128
    assert triplet.views.shape == (3, 128, 128)
    assert triplet.views.dtype == np.uint8
    for channel, value in enumerate((10, 100, 200)):
        assert np.all(triplet.views[channel] == value)
    tensor = triplet.to_tensor()
    assert tensor.dtype == torch.float32
    assert tensor.shape == (3, 128, 128)
    for channel, value in enumerate((10, 100, 200)):
        expected = torch.full((128, 128), value / 127.5 - 1.0)
        assert torch.allclose(tensor[channel], expected, rtol=0.0, atol=1e-6)


def test_known_grey_level_maps_to_expected_tensor_value() -> None:
    tensor = ViewTriplet.from_images([grey_png(51)] * 3).to_tensor()
    assert torch.allclose(tensor, torch.full((3, 128, 128), -0.6), atol=1e-6)


def test_from_images_accepts_mixed_sources_and_shapes() -> None:
    sources: list[bytes | np.ndarray] = [
        encode(Image.new("RGB", (40, 20), (255, 0, 0)), "PNG"),
        encode(Image.new("L", (10, 30), 120), "JPEG", quality=95),
        np.full((5, 5, 4), [0, 255, 0, 255], np.uint8),
    ]
    triplet = ViewTriplet.from_images(sources, image_size=64)
    assert triplet.views.shape == (3, 64, 64)
    # view_0: wide red image, padded above and below
    assert np.all(triplet.views[0, 16:48] == bt601(255, 0, 0))
    assert np.all(triplet.views[0, :16] == 0)
    # view_1: tall JPEG, padded left and right; JPEG is lossy
    centre = triplet.views[1, :, 32].astype(int)
    assert np.abs(centre - 120).max() <= 3
    assert np.all(triplet.views[1, :, :5] == 0)
    # view_2: green array
    assert np.all(triplet.views[2] == bt601(0, 255, 0))


def test_from_images_reads_a_stacked_array_as_three_views() -> None:
    stacked = np.stack([np.full((8, 8), v, np.uint8) for v in (1, 2, 3)])
    triplet = ViewTriplet.from_images(stacked, image_size=32)
    assert [int(triplet.views[i, 0, 0]) for i in range(3)] == [1, 2, 3]


@pytest.mark.parametrize("count", [0, 1, 2, 4])
def test_wrong_number_of_views(count: int) -> None:
    with pytest.raises(ViewCountError, match=rf"expected exactly 3 views .*got {count}$"):
        ViewTriplet.from_images([grey_png(1)] * count)


@pytest.mark.parametrize("single", [grey_png(1), "abc", Image.new("L", (4, 4))])
def test_a_single_image_is_not_three_views(single: Any) -> None:
    with pytest.raises(ViewCountError, match="single"):
        ViewTriplet.from_images(single)


def test_not_a_sequence_is_a_view_count_error() -> None:
    with pytest.raises(ViewCountError):
        ViewTriplet.from_images(42)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("bad", "error", "index"),
    [
        (b"garbage", ImageDecodeError, 0),
        (encode(Image.new("RGB", (4, 4)), "GIF"), ImageDecodeError, 1),
        (png_header_only(6000, 6000), ImageTooLargeError, 2),
        (np.full((4, 4), np.nan), ImageDecodeError, 1),
    ],
)
def test_errors_name_the_offending_view(
    bad: Any, error: type[InvalidInputError], index: int
) -> None:
    images: list[Any] = [grey_png(1), grey_png(2), grey_png(3)]
    images[index] = bad
    with pytest.raises(error, match=rf"^view_{index}: "):
        ViewTriplet.from_images(images)


def test_from_images_passes_limits_through() -> None:
    with pytest.raises(ImageTooLargeError, match=r"^view_0: "):
        ViewTriplet.from_images([grey_png(1, (50, 50))] * 3, max_pixels=2_499)
    with pytest.raises(ImageTooLargeError, match=r"^view_0: .*bytes"):
        ViewTriplet.from_images([grey_png(1)] * 3, max_bytes=10)


def test_from_images_rejects_bad_image_size() -> None:
    with pytest.raises(ValueError):
        ViewTriplet.from_images([grey_png(1)] * 3, image_size=100)


def test_preprocessing_follows_image_size() -> None:
    small = ViewTriplet.from_images([grey_png(1)] * 3, image_size=64)
    assert small.preprocessing == preprocessing_identity(64)
    assert "size=64" in small.preprocessing
    assert ViewTriplet.from_images([grey_png(1)] * 3).preprocessing != small.preprocessing


def test_to_tensor_range_and_extremes() -> None:
    views = np.random.default_rng(5).integers(0, 256, (3, 32, 32), dtype=np.uint8)
    views[0, 0, 0], views[0, 0, 1] = 0, 255
    tensor = ViewTriplet(views=views, image_size=32).to_tensor()
    assert tensor.dtype == torch.float32
    assert float(tensor.min()) == -1.0
    assert float(tensor.max()) == 1.0
    expected = torch.from_numpy(views.astype(np.float32) / np.float32(127.5) - np.float32(1))
    assert torch.equal(tensor, expected)


def test_triplet_is_immutable_and_owns_its_views() -> None:
    views = np.zeros((3, 32, 32), np.uint8)
    triplet = ViewTriplet(views=views, image_size=32)
    views[:] = 7
    assert np.all(triplet.views == 0)
    with pytest.raises(ValueError):
        triplet.views[0, 0, 0] = 1
    with pytest.raises(AttributeError):
        triplet.image_size = 64  # type: ignore[misc]
    tensor = triplet.to_tensor()
    tensor += 1  # the tensor is the caller's to modify
    assert np.all(triplet.views == 0)


def test_triplet_equality_hash_and_repr() -> None:
    a = ViewTriplet(views=np.zeros((3, 32, 32), np.uint8), image_size=32)
    b = ViewTriplet(views=np.zeros((3, 32, 32), np.uint8), image_size=32)
    c = ViewTriplet(views=np.ones((3, 32, 32), np.uint8), image_size=32)
    assert a == b
    assert hash(a) == hash(b)
    assert a != c
    assert len({a, b, c}) == 2
    assert repr(a) == "ViewTriplet(image_size=32, views=uint8(3, 32, 32))"


@pytest.mark.parametrize(
    ("views", "size"),
    [
        (np.zeros((3, 32, 32), np.float32), 32),
        (np.zeros((2, 32, 32), np.uint8), 32),
        (np.zeros((3, 32, 32), np.uint8), 64),
        (np.zeros((3, 40, 40), np.uint8), 40),
    ],
)
def test_triplet_construction_is_validated(views: np.ndarray, size: int) -> None:
    with pytest.raises(ValueError):
        ViewTriplet(views=views, image_size=size)


def test_to_png_shows_views_side_by_side() -> None:
    views = np.stack([np.full((32, 32), v, np.uint8) for v in (10, 100, 200)])
    views[1, 3, 4] = 255
    png = ViewTriplet(views=views, image_size=32).to_png()
    with Image.open(io.BytesIO(png)) as image:
        assert image.format == "PNG"
        assert image.mode == "L"
        assert image.size == (96, 32)
        np.testing.assert_array_equal(np.asarray(image), np.concatenate(list(views), axis=1))


def test_stack_tensors() -> None:
    triplets = [
        ViewTriplet.from_images([grey_png(v), grey_png(v + 1), grey_png(v + 2)], image_size=32)
        for v in (0, 50, 250)
    ]
    batch = stack_tensors(triplets)
    assert batch.shape == (3, 3, 32, 32)
    assert batch.dtype == torch.float32
    for row, triplet in enumerate(triplets):
        assert torch.equal(batch[row], triplet.to_tensor())


def test_stack_tensors_rejects_empty_and_mixed_sizes() -> None:
    with pytest.raises(ValueError):
        stack_tensors([])
    small = ViewTriplet(views=np.zeros((3, 32, 32), np.uint8), image_size=32)
    large = ViewTriplet(views=np.zeros((3, 64, 64), np.uint8), image_size=64)
    with pytest.raises(ValueError):
        stack_tensors([small, large])


# --------------------------------------------------------------------------------------------
# orthographic_views: output and layout
# --------------------------------------------------------------------------------------------


def test_views_shape_range_and_background(cloud_views: np.ndarray) -> None:
    assert cloud_views.shape == (3, 128, 128)
    assert cloud_views.dtype == np.uint8
    for view in cloud_views:
        assert view.max() == 255  # the nearest point of the object is brightest
        assert (view == 0).any()  # background
        assert (view > 0).mean() > 0.05


def test_views_follow_the_documented_layout() -> None:
    # A box of extents 8 x 4 x 1: axis 1 is its length, axis 2 its width, axis 3 its height.
    rng = np.random.default_rng(6)
    box = rng.uniform(-1.0, 1.0, size=(40_000, 3)) * [4.0, 2.0, 0.5]
    box = box @ random_rotation(rng).T + [10.0, -3.0, 2.0]
    views = orthographic_views(box, splat=0, margin=0.05)
    usable = 128 * 0.9  # largest extent spans image_size * (1 - 2 * margin) pixels

    def span(view: np.ndarray) -> tuple[int, int]:
        rows, cols = np.nonzero(view)
        return int(cols.max() - cols.min() + 1), int(rows.max() - rows.min() + 1)

    expected = [(usable, usable / 2), (usable, usable / 8), (usable / 2, usable / 8)]
    for view, (width, height) in zip(views, expected, strict=True):
        got_width, got_height = span(view)
        assert abs(got_width - width) <= 3
        assert abs(got_height - height) <= 3
        rows, cols = np.nonzero(view)
        # within the margin, and the bounding box centred
        assert rows.min() >= 6 and cols.min() >= 6 and rows.max() <= 121 and cols.max() <= 121
        assert abs((cols.min() + cols.max()) / 2 - 63.5) <= 1.5
        assert abs((rows.min() + rows.max()) / 2 - 63.5) <= 1.5
    # view_0 looks onto the flat top face: depth is nearly uniform and near 255 almost everywhere
    top = views[0][views[0] > 0]
    assert np.median(top) >= 250


def test_depth_is_linear_in_distance_with_nearest_brightest() -> None:
    # Two flat 8 x 4 layers, 2 apart along the thinnest axis: a frame with a hole and a strip
    # across that hole, so each is visible from either side. Both are centred in (x, y), so the
    # principal frame is not tilted and every visible pixel is either the near layer (255) or
    # the far one, 255 - 254 * 2 / 8 = 191.5 (depth shares the scale of the largest extent, 8).
    base = np.random.default_rng(7).uniform(-1.0, 1.0, size=(20_000, 2)) * [4.0, 2.0]
    base = np.vstack([base, -base])
    frame = base[np.abs(base[:, 0]) > 1.0]
    strip = base[np.abs(base[:, 0]) <= 1.5]
    slab = np.vstack(
        [
            np.column_stack([frame, np.zeros(len(frame))]),
            np.column_stack([strip, np.full(len(strip), 2.0)]),
        ]
    )
    views = orthographic_views(slab, splat=0)
    levels = np.unique(views[0]).tolist()
    assert set(levels) <= {0, 191, 192, 255}
    assert 255 in levels and (191 in levels or 192 in levels)


def test_point_order_does_not_matter(cloud: np.ndarray, cloud_views: np.ndarray) -> None:
    rng = np.random.default_rng(8)
    for _ in range(3):
        shuffled = cloud[rng.permutation(len(cloud))]
        np.testing.assert_array_equal(orthographic_views(shuffled), cloud_views)


@pytest.mark.parametrize("seed", range(6))
def test_rotation_and_translation_invariance(
    cloud: np.ndarray, cloud_views: np.ndarray, seed: int
) -> None:
    rng = np.random.default_rng(100 + seed)
    moved = cloud @ random_rotation(rng).T + rng.normal(size=3) * 50.0
    views = orthographic_views(moved)
    assert occupancy_difference(views, cloud_views) < 0.02
    assert depth_difference(views, cloud_views) < 2.0


@pytest.mark.parametrize("factor", [1e-3, 0.37, 4.0, 1e4])
def test_scale_invariance(cloud: np.ndarray, cloud_views: np.ndarray, factor: float) -> None:
    views = orthographic_views(cloud * factor)
    assert occupancy_difference(views, cloud_views) < 0.02
    assert depth_difference(views, cloud_views) < 2.0


def test_mirror_image_gives_mirrored_views(cloud: np.ndarray, cloud_views: np.ndarray) -> None:
    # The frame is right-handed: a reflected object is seen from the other side in view_0 (same
    # silhouette, other depths) and upside down in view_1 and view_2.
    mirrored = orthographic_views(cloud * [-1.0, 1.0, 1.0])
    assert occupancy_difference(mirrored[0], cloud_views[0]) < 0.02
    assert not np.array_equal(mirrored[0], cloud_views[0])
    for view in (1, 2):
        flipped = np.flipud(cloud_views[view])
        assert occupancy_difference(mirrored[view], flipped) < 0.02
        assert depth_difference(mirrored[view], flipped) < 2.0


def test_views_are_deterministic(cloud: np.ndarray, cloud_views: np.ndarray) -> None:
    np.testing.assert_array_equal(orthographic_views(cloud.copy()), cloud_views)


def test_input_types(cloud: np.ndarray, cloud_views: np.ndarray) -> None:
    as_list = orthographic_views(cloud.tolist())
    np.testing.assert_array_equal(as_list, cloud_views)
    as_float32 = orthographic_views(cloud.astype(np.float32))
    assert occupancy_difference(as_float32, cloud_views) < 0.02
    integers = np.rint(cloud * 100).astype(np.int32)
    assert occupancy_difference(orthographic_views(integers), cloud_views) < 0.02


def test_splat_is_a_square_max_filter(cloud: np.ndarray) -> None:
    sparse = orthographic_views(cloud, splat=0)
    for radius in (1, 2):
        side = 2 * radius + 1
        padded = np.pad(sparse, ((0, 0), (radius, radius), (radius, radius)))
        windows = np.lib.stride_tricks.sliding_window_view(padded, (side, side), axis=(1, 2))
        expected = windows.max(axis=(-1, -2))
        np.testing.assert_array_equal(orthographic_views(cloud, splat=radius), expected)


def test_margin_zero_uses_the_whole_image(cloud: np.ndarray) -> None:
    views = orthographic_views(cloud, margin=0.0, splat=0)
    _, cols = np.nonzero(views[0])
    assert cols.min() == 0 and cols.max() == 127


def test_other_image_sizes(cloud: np.ndarray) -> None:
    for size in (32, 224):
        views = orthographic_views(cloud, image_size=size)
        assert views.shape == (3, size, size)


def test_from_points(cloud: np.ndarray) -> None:
    triplet = ViewTriplet.from_points(cloud, image_size=64, splat=2)
    np.testing.assert_array_equal(triplet.views, orthographic_views(cloud, image_size=64, splat=2))
    assert triplet.image_size == 64
    assert triplet.to_tensor().shape == (3, 64, 64)
    assert triplet.preprocessing == preprocessing_identity(64)


def test_sign_fallback_uses_the_farther_extreme() -> None:
    # Zero mean and exactly zero third moment, but the negative extreme is farther away, so the
    # skewness rule cannot decide and the tail rule must. (Private helper: the rule is subtle
    # enough to pin down directly.)
    long_negative_tail = np.array([-4.0, 1.0, 1.0, 1.0, 1.0])
    short_positive_tail = np.array([2.0, -0.5, -0.5, -0.5, -0.5])
    values = np.concatenate([long_negative_tail, *[short_positive_tail] * 8])
    assert values.mean() == 0.0 and np.mean(values**3) == 0.0
    assert views_module._preferred_sign(values) == -1.0
    assert views_module._preferred_sign(-values) == 1.0
    assert views_module._preferred_sign(np.array([-1.0, 0.0, 1.0])) == 1.0


def test_500k_points_are_fast() -> None:
    points = np.random.default_rng(9).normal(size=(500_000, 3)) * [3.0, 1.5, 0.5]
    orthographic_views(points)  # warm-up
    started = time.perf_counter()
    orthographic_views(points)
    # Generous bound for shared CI machines; typically ~25 ms on 2 cores.
    assert time.perf_counter() - started < 1.0


# --------------------------------------------------------------------------------------------
# orthographic_views: bad clouds
# --------------------------------------------------------------------------------------------


def test_non_finite_points_are_counted(cloud: np.ndarray) -> None:
    bad = cloud.copy()
    bad[3, 0] = np.nan
    bad[10, 2] = np.inf
    bad[11] = -np.inf
    with pytest.raises(PointCloudError, match=rf"^3 of {len(cloud)} points have NaN or infinite"):
        orthographic_views(bad)


def test_too_few_points() -> None:
    points = np.random.default_rng(10).normal(size=(31, 3))
    with pytest.raises(PointCloudError, match="too few points: got 31, need at least 32"):
        orthographic_views(points)
    assert orthographic_views(points, min_points=31).shape == (3, 128, 128)


def test_too_many_points() -> None:
    points = np.random.default_rng(11).normal(size=(101, 3))
    with pytest.raises(PointCloudError, match="too many points"):
        orthographic_views(points, max_points=100)


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((100, 2)),
        np.zeros((100, 4)),
        np.zeros(300),
        np.zeros((10, 10, 3)),
        np.zeros((3, 100)),
        np.array(1.0),
    ],
    ids=["n-by-2", "n-by-4", "1-d", "3-d", "transposed", "scalar"],
)
def test_wrong_shapes(points: np.ndarray) -> None:
    with pytest.raises(PointCloudError, match=r"expected an \(N, 3\) array"):
        orthographic_views(points)


@pytest.mark.parametrize(
    "points",
    [
        [[1.0, 2.0, 3.0], [1.0, 2.0]] * 20,
        [["a", "b", "c"]] * 40,
        np.zeros((40, 3), np.complex128),
        np.zeros((40, 3), bool),
        [[object(), object(), object()]] * 40,
        None,
    ],
    ids=["ragged", "strings", "complex", "bool", "objects", "none"],
)
def test_non_numeric_points(points: Any) -> None:
    with pytest.raises(PointCloudError):
        orthographic_views(points)


def far_away_cloud(spread: float) -> np.ndarray:
    """100 points 1e6 from the origin, scattered by ``spread``."""
    noise = np.random.default_rng(0).normal(size=(100, 3)) * spread
    return np.tile([1e6, 1e6, 1e6], (100, 1)) + noise


@pytest.mark.parametrize(
    "points",
    [np.zeros((100, 3)), np.tile([1.5, -2.0, 3.0], (100, 1)), far_away_cloud(1e-5)],
    ids=["all-zero", "identical", "spread-1e-11-of-position"],
)
def test_degenerate_clouds(points: np.ndarray) -> None:
    with pytest.raises(PointCloudError, match="degenerate"):
        orthographic_views(points)


def test_small_but_resolvable_cloud_far_away_is_fine() -> None:
    views = orthographic_views(far_away_cloud(1e-3))  # 1e-9 of its distance: well above noise
    assert all(view.max() == 255 for view in views)


def test_flat_and_thin_clouds_are_fine() -> None:
    rng = np.random.default_rng(12)
    flat = np.column_stack([rng.normal(size=(500, 2)) * [2.0, 1.0], np.zeros(500)])
    rod = np.outer(rng.normal(size=500), [1.0, 2.0, 3.0]) + rng.normal(size=(500, 3)) * 0.5
    for points in (flat, rod):
        views = orthographic_views(points)
        assert all(view.max() == 255 for view in views)


@pytest.mark.parametrize(
    "points",
    [
        np.outer(np.linspace(-1, 1, 500), [1.0, 2.0, 3.0]),  # a perfect line: a dot end-on
        np.repeat([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5]], 50, axis=0),  # two spots
    ],
)
def test_clouds_that_project_to_a_dot_are_refused(points: np.ndarray) -> None:
    with pytest.raises(PointCloudError, match=r"view_\d of the cloud covers \d pixel"):
        orthographic_views(points)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"splat": -1},
        {"splat": 100},
        {"splat": 1.5},
        {"margin": 0.5},
        {"margin": -0.1},
        {"min_points": 0},
        {"min_points": 10, "max_points": 5},
        {"image_size": 100},
    ],
)
def test_bad_arguments_are_value_errors_not_client_errors(
    cloud: np.ndarray, kwargs: dict[str, Any]
) -> None:
    with pytest.raises(ValueError) as caught:
        orthographic_views(cloud, **kwargs)
    assert not isinstance(caught.value, InvalidInputError)


# --------------------------------------------------------------------------------------------
# Fuzzing: hostile input only ever raises the documented client errors
# --------------------------------------------------------------------------------------------

# hypothesis wants the float width as a literal; keyed by numpy itemsize.
FLOAT_WIDTHS: dict[int, Literal[16, 32, 64]] = {2: 16, 4: 32, 8: 64}

_VALID_PNG = encode(
    Image.fromarray(np.random.default_rng(13).integers(0, 256, (24, 20, 3), dtype=np.uint8)),
    "PNG",
)
_VALID_JPEG = encode(
    Image.fromarray(np.random.default_rng(14).integers(0, 256, (24, 20), dtype=np.uint8)),
    "JPEG",
)
_VALID_PALETTE_PNG = encode(Image.new("P", (9, 7), 3), "PNG", transparency=3)


@st.composite
def mutated_images(draw: st.DrawFn) -> bytes:
    """A valid PNG/JPEG with some bytes overwritten and maybe truncated: reaches the decoders."""
    data = bytearray(draw(st.sampled_from([_VALID_PNG, _VALID_JPEG, _VALID_PALETTE_PNG])))
    edits = draw(
        st.lists(
            st.tuples(st.integers(0, len(data) - 1), st.integers(0, 255)), min_size=1, max_size=8
        )
    )
    for position, value in edits:
        data[position] = value
    cut = draw(st.one_of(st.just(len(data)), st.integers(1, len(data))))
    return bytes(data[:cut])


image_bytes = st.one_of(
    st.binary(max_size=256),
    st.binary(max_size=64).map(lambda tail: b"\x89PNG\r\n\x1a\n" + tail),
    st.binary(max_size=64).map(lambda tail: b"\xff\xd8\xff" + tail),
    mutated_images(),
)


def check_decoded(result: np.ndarray) -> None:
    assert result.dtype == np.uint8
    assert result.ndim == 2
    assert result.size > 0


@FUZZ
@given(data=image_bytes)
def test_fuzz_decode_image_bytes(data: bytes) -> None:
    try:
        result = decode_image(data)
    except InvalidInputError as exc:
        event(f"rejected: {type(exc).__name__}")
        return
    event("decoded")
    check_decoded(result)


@FUZZ
@given(data=st.data())
def test_fuzz_decode_image_arrays(data: st.DataObject) -> None:
    dtype = data.draw(
        st.sampled_from(
            [np.uint8, np.uint16, np.int16, np.int64, np.float16, np.float32, np.float64, bool]
        ),
        label="dtype",
    )
    shape = data.draw(
        st.one_of(
            hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
            st.tuples(st.integers(1, 5), st.integers(1, 5), st.sampled_from([1, 2, 3, 4])),
        ),
        label="shape",
    )
    elements: st.SearchStrategy[Any] | None = None
    if np.dtype(dtype).kind == "f" and data.draw(st.booleans(), label="unit range"):
        elements = st.floats(0.0, 1.0, width=FLOAT_WIDTHS[np.dtype(dtype).itemsize])
    array = data.draw(hnp.arrays(dtype=dtype, shape=shape, elements=elements), label="array")
    try:
        result = decode_image(array)
    except InvalidInputError as exc:
        event(f"rejected: {type(exc).__name__}")
        return
    event("decoded")
    check_decoded(result)
    assert result.shape == array.shape[:2]


@FUZZ
@given(
    images=st.one_of(
        st.lists(st.one_of(image_bytes, st.just(_VALID_PNG)), max_size=4),
        st.lists(st.one_of(mutated_images(), st.just(_VALID_JPEG)), min_size=3, max_size=3),
    )
)
def test_fuzz_from_images(images: list[bytes]) -> None:
    try:
        triplet = ViewTriplet.from_images(images, image_size=32)
    except InvalidInputError as exc:
        event(f"rejected: {type(exc).__name__}")
        return
    event("accepted")
    assert len(images) == 3
    assert triplet.views.shape == (3, 32, 32)


@FUZZ
@given(data=st.data())
def test_fuzz_orthographic_views(data: st.DataObject) -> None:
    finite = data.draw(st.booleans(), label="finite")
    dtype = data.draw(st.sampled_from([np.float64, np.float32, np.int64]), label="dtype")
    shape = data.draw(
        st.one_of(
            st.tuples(st.integers(0, 40), st.just(3)),
            hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6),
        ),
        label="shape",
    )
    if dtype is np.int64:
        elements: st.SearchStrategy[Any] = st.integers(-(2**62), 2**62)
    else:
        width = FLOAT_WIDTHS[np.dtype(dtype).itemsize]
        elements = st.floats(allow_nan=not finite, allow_infinity=not finite, width=width)
    points = data.draw(hnp.arrays(dtype=dtype, shape=shape, elements=elements), label="points")
    try:
        views = orthographic_views(points, image_size=32, min_points=4)
    except PointCloudError:
        event("rejected")
        return
    event("rendered")
    assert views.shape == (3, 32, 32)
    assert views.dtype == np.uint8
    assert all(view.max() == 255 for view in views)


# --------------------------------------------------------------------------------------------
# Colour (for the per-view colour fusions) and the fusion in the identity
# --------------------------------------------------------------------------------------------


def test_decode_image_rgb_keeps_colour_and_its_luma_is_the_grey_path() -> None:
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, size=(20, 24, 3), dtype=np.uint8)
    data = encode(Image.fromarray(pixels), "PNG")
    rgb = views_module.decode_image_rgb(data)
    assert rgb.shape == (20, 24, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, pixels)
    np.testing.assert_array_equal(views_module.decode_image_rgb(pixels), pixels)
    # No alpha: the luma of the colour is exactly what the grey path decodes.
    np.testing.assert_array_equal(views_module._bt601_luma(rgb), decode_image(data))


def test_decode_image_rgb_grey_sources_and_alpha_on_black() -> None:
    grey = views_module.decode_image_rgb(grey_png(90, (8, 6)))
    assert grey.shape == (6, 8, 3) and (grey == 90).all()
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 0], rgba[..., 1], rgba[..., 2], rgba[..., 3] = 200, 100, 50, 128
    out = views_module.decode_image_rgb(encode(Image.fromarray(rgba), "PNG"))
    np.testing.assert_array_equal(
        out[0, 0], [(200 * 128 + 127) // 255, (100 * 128 + 127) // 255, (50 * 128 + 127) // 255]
    )
    with pytest.raises(ImageDecodeError, match="GIF"):
        views_module.decode_image_rgb(encode(Image.new("RGB", (4, 4)), "GIF"))


def test_to_model_input_fits_colour_like_grey() -> None:
    rgb = np.zeros((10, 20, 3), np.uint8)
    rgb[..., 1] = 255
    fitted = to_model_input(rgb, 32)
    assert fitted.shape == (32, 32, 3)
    grey_fit = to_model_input(np.full((10, 20), 255, np.uint8), 32)
    np.testing.assert_array_equal(fitted[..., 1], grey_fit)
    assert not fitted[..., 0].any()


def test_from_images_with_colour_keeps_rgb_views_and_grey_stays_the_grey_path() -> None:
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, size=(32, 32, 3), dtype=np.uint8) for _ in range(3)]
    pngs = [encode(Image.fromarray(i), "PNG") for i in images]
    plain = ViewTriplet.from_images(pngs, image_size=32)
    coloured = ViewTriplet.from_images(pngs, image_size=32, colour=True)
    assert plain.colour is None
    assert coloured.colour is not None and coloured.colour.shape == (3, 32, 32, 3)
    assert not coloured.colour.flags.writeable
    np.testing.assert_array_equal(coloured.colour, np.stack(images))
    np.testing.assert_array_equal(coloured.views, plain.views)  # native size, no alpha
    assert coloured != plain and coloured == ViewTriplet.from_images(
        pngs, image_size=32, colour=True
    )
    assert "colour=uint8(3, 32, 32, 3)" in repr(coloured)
    with pytest.raises(ValueError, match="colour must have shape"):
        ViewTriplet(views=plain.views, image_size=32, colour=np.zeros((3, 32, 32), np.uint8))


def test_preprocessing_identity_names_the_fusion_and_stacked_is_unchanged() -> None:
    stacked = preprocessing_identity(128)
    assert stacked == preprocessing_identity(128, "stacked")
    # The string every store written before fusions existed holds.
    assert "grey=bt601" in stacked and "order=v0,v1,v2" in stacked and "fusion" not in stacked
    names = {preprocessing_identity(128, f) for f in views_module.VIEW_FUSIONS}
    assert len(names) == len(views_module.VIEW_FUSIONS)
    colour = preprocessing_identity(128, "per-view-max-colour")
    assert "fuse=view-max" in colour and "rgb=as-is" in colour and "grey" not in colour
    assert "fuse=view-mean" in preprocessing_identity(128, "per-view-mean")
    # Storage keeps 256 characters: backbone name + weights hash + input note (<= 64) and an
    # int8 runtime suffix must fit around the longest preprocessing string.
    longest = max(len(preprocessing_identity(1024, f)) for f in views_module.VIEW_FUSIONS)
    assert longest + len(":runtime=onnxruntime-int8-dynamic") + 64 <= 256
    with pytest.raises(ValueError, match="unknown view fusion"):
        preprocessing_identity(128, "per-view-median")
