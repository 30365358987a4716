"""Decode a ``sensor_msgs/Image`` into a uint8 array (pure numpy) and encode it as PNG.

No ROS import: ``sensor_msgs/Image`` has the same fields in ROS 1 and ROS 2 (``height``,
``width``, ``encoding``, ``is_bigendian``, ``step``, ``data``), so this module serves both as
it is. :func:`image_from_msg` takes any object with those attributes, :func:`decode_image`
takes them one by one; :func:`png` encodes the result with Pillow (the light client's
``images`` extra), as the light client sends views.

Encodings read (the names of ROS's ``sensor_msgs/image_encodings``):

* ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8`` -> ``(H, W, 3)`` RGB (alpha is dropped);
* ``mono8``, ``8UC1`` -> ``(H, W)`` grey;
* ``rgb16``, ``bgr16``, ``rgba16``, ``bgra16`` -> ``(H, W, 3)``, ``mono16``, ``16UC1`` ->
  ``(H, W)``: 16-bit samples in the message's byte order (``is_bigendian``), kept as their
  high byte (``value >> 8``, the 16-to-8-bit scaling of ``cv_bridge``).

Any ``step`` at least ``width`` x pixel size is honoured (row padding). Every other encoding
(floats, Bayer, YUV, multi-channel ``8UC3`` whose channel order is unknown, ...) raises
:class:`ImageEncodingError` saying why, as does data too short for its rows.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np

from den3d_ros.pointcloud2 import message_bytes


@dataclass(frozen=True)
class Encoding:
    """How one ``sensor_msgs/Image`` encoding lays out a pixel."""

    channels: int  # samples a pixel
    depth: int  # bytes a sample: 1 or 2
    order: str  # the channels' names in memory, e.g. "bgr"; "l" for grey


#: Encoding name -> layout: every encoding :func:`decode_image` reads.
ENCODINGS: dict[str, Encoding] = {
    "rgb8": Encoding(3, 1, "rgb"),
    "bgr8": Encoding(3, 1, "bgr"),
    "rgba8": Encoding(4, 1, "rgba"),
    "bgra8": Encoding(4, 1, "bgra"),
    "mono8": Encoding(1, 1, "l"),
    "8UC1": Encoding(1, 1, "l"),
    "rgb16": Encoding(3, 2, "rgb"),
    "bgr16": Encoding(3, 2, "bgr"),
    "rgba16": Encoding(4, 2, "rgba"),
    "bgra16": Encoding(4, 2, "bgra"),
    "mono16": Encoding(1, 2, "l"),
    "16UC1": Encoding(1, 2, "l"),
}

#: Why an encoding that is not read is refused, by its prefix (the rest: "not supported").
REFUSED_BECAUSE: dict[str, str] = {
    "32F": "floating-point images (depth in metres) have no fixed range to map to 8 bits",
    "64F": "floating-point images have no fixed range to map to 8 bits",
    "bayer_": "Bayer mosaics must be debayered first (image_proc)",
    "yuv": "YUV images must be converted to rgb8 first (image_proc)",
    "nv": "YUV images must be converted to rgb8 first (image_proc)",
    "8UC": "the channel order of a multi-channel 8UC image is not known (publish rgb8 or bgr8)",
    "16UC": "the channel order of a multi-channel 16UC image is not known (publish rgb16)",
    "8S": "signed samples are not image intensities",
    "16S": "signed samples are not image intensities",
    "32S": "32-bit integer samples are not image intensities",
}


class ImageEncodingError(ValueError):
    """The message is not an image this module reads, or its data does not hold it."""


def encoding_of(name: str) -> Encoding:
    """The layout of encoding ``name``; :class:`ImageEncodingError` with the reason if refused."""
    found = ENCODINGS.get(name)
    if found is not None:
        return found
    why = next(
        (reason for prefix, reason in REFUSED_BECAUSE.items() if name.startswith(prefix)),
        "not supported",
    )
    readable = ", ".join(ENCODINGS)
    raise ImageEncodingError(f"encoding {name!r} is refused: {why} (read: {readable})")


def decode_image(
    encoding: str,
    data: Any,
    *,
    width: int,
    height: int,
    step: int,
    is_bigendian: bool = False,
) -> np.ndarray:
    """The uint8 pixels of an image: ``(H, W, 3)`` RGB for colour encodings, ``(H, W)`` grey
    for mono ones (see the module's list). A new, C-contiguous array."""
    layout = encoding_of(encoding)
    if width <= 0 or height <= 0:
        raise ImageEncodingError(f"width {width} and height {height} must be positive")
    row = width * layout.channels * layout.depth
    if step < row:
        raise ImageEncodingError(
            f"step {step} is shorter than a row of {width} {encoding} pixels ({row} bytes)"
        )
    raw = message_bytes(data)
    needed = (height - 1) * step + row  # the last row need not carry its padding
    if raw.size < needed:
        raise ImageEncodingError(
            f"data holds {raw.size} bytes; {height} rows of step {step} need {needed}"
        )
    if raw.size >= height * step:
        rows = raw[: height * step].reshape(height, step)[:, :row]
    else:
        padded = np.zeros(height * step, dtype=np.uint8)
        padded[:needed] = raw[:needed]
        rows = padded.reshape(height, step)[:, :row]
    if layout.depth == 2:
        sample = np.dtype(">u2" if is_bigendian else "<u2")
        wide = np.ascontiguousarray(rows).view(sample)
        samples = (wide >> 8).astype(np.uint8)
    else:
        samples = rows
    pixels = samples.reshape(height, width, layout.channels)
    if layout.order == "l":
        return np.ascontiguousarray(pixels[:, :, 0])
    rgb = [layout.order.index(c) for c in "rgb"]
    return np.ascontiguousarray(pixels[:, :, rgb])


def image_from_msg(msg: Any) -> np.ndarray:
    """:func:`decode_image` of a ``sensor_msgs/Image`` (ROS 1 or ROS 2) message."""
    return decode_image(
        str(msg.encoding),
        msg.data,
        width=int(msg.width),
        height=int(msg.height),
        step=int(msg.step),
        is_bigendian=bool(msg.is_bigendian),
    )


def png(pixels: np.ndarray, *, level: int = 1) -> bytes:
    """An 8-bit PNG of ``(H, W)`` grey or ``(H, W, 3)`` RGB uint8 pixels (zlib ``level``:
    1 is fast and still small for camera images)."""
    from PIL import Image  # the light client's ``images`` extra; decoding needs only numpy

    arr = np.asarray(pixels)
    if arr.dtype != np.uint8:
        raise ValueError(f"png needs uint8 pixels, got {arr.dtype}")
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
        raise ValueError(f"png needs (H, W) or (H, W, 3) pixels, got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError("png needs at least one pixel")
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(out, format="PNG", compress_level=level)
    return out.getvalue()


def encode_image(
    pixels: np.ndarray, encoding: str, *, step: int | None = None, is_bigendian: bool = False
) -> tuple[bytes, int]:
    """The ``data`` and ``step`` of an Image of ``pixels`` (``(H, W)`` grey or ``(H, W, 3)``
    RGB uint8) in ``encoding`` (for publishing and for tests): grey is repeated into colour
    channels, colour becomes grey by ITU-R BT.601 luma; 16-bit samples are ``value * 257``;
    ``step`` (default: no padding) pads each row with zeros."""
    layout = encoding_of(encoding)
    arr = np.asarray(pixels)
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3):
        raise ValueError(f"encode_image needs uint8 (H, W) or (H, W, 3) pixels, got {arr.shape}")
    height, width = arr.shape[:2]
    if layout.order == "l":
        if arr.ndim == 3:
            luma = arr[:, :, :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
            arr = np.clip(np.rint(luma), 0, 255).astype(np.uint8)
        planes = arr[:, :, None]
    else:
        rgb = arr if arr.ndim == 3 else np.repeat(arr[:, :, None], 3, axis=2)
        alpha = np.full((height, width, 1), 255, dtype=np.uint8)
        by_name = {"r": rgb[:, :, :1], "g": rgb[:, :, 1:2], "b": rgb[:, :, 2:3], "a": alpha}
        planes = np.concatenate([by_name[c] for c in layout.order], axis=2)
    if layout.depth == 2:
        order = ">u2" if is_bigendian else "<u2"
        body = (planes.astype(np.uint32) * 257).astype(order).reshape(height, -1).view(np.uint8)
    else:
        body = planes.reshape(height, -1)
    row = body.shape[1]
    step = row if step is None else step
    if step < row:
        raise ValueError(f"step {step} is shorter than a row ({row} bytes)")
    out = np.zeros((height, step), dtype=np.uint8)
    out[:, :row] = body
    return out.tobytes(), step
