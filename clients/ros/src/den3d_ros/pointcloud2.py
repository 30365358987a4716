"""Decode the x, y, z of a ``sensor_msgs/PointCloud2`` into an (N, 3) float32 array: pure numpy.

No ROS import: the message's layout is the same in ROS 1 and ROS 2, so this module serves both
as it is (:mod:`den3d_ros.bridge` is the ROS 1 node that uses it). :func:`xyz_from_msg` takes
any object with the message's attributes (``fields``, ``data``, ``width``, ``height``,
``point_step``, ``row_step``, ``is_bigendian``); :func:`decode_xyz` takes them one by one.

Every layout the message can describe is read as it is described: any ``point_step`` (padding
and other fields such as ``rgb`` or ``intensity`` between and after x, y, z), any offsets,
any numeric ``datatype`` for x, y and z (each its own), big- or little-endian, organized
(``height > 1``) clouds with ``row_step`` padding. Points with a non-finite coordinate (how an
organized cloud marks "no return") are dropped unless ``keep_invalid``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

#: ``sensor_msgs/PointField`` datatypes: constant -> numpy type (byte order applied later).
DATATYPES: dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)

AXES = ("x", "y", "z")


class PointFieldLike(Protocol):
    """A ``sensor_msgs/PointField`` as the decoder reads it (ROS 1, ROS 2 or :class:`Field`)."""

    @property
    def name(self) -> str: ...
    @property
    def offset(self) -> int: ...
    @property
    def datatype(self) -> int: ...
    @property
    def count(self) -> int: ...


@dataclass(frozen=True)
class Field:
    """A ``sensor_msgs/PointField`` without ROS (the four attributes the decoder reads)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


class CloudLayoutError(ValueError):
    """The message does not describe x, y, z points that its data holds; says what is wrong."""


def message_bytes(data: Any) -> np.ndarray:
    """The message's bytes as uint8, without copying: ROS 1 gives ``bytes``, ROS 2 an
    ``array.array('B')``; a plain list of ints is copied."""
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:
        return np.asarray(list(data), dtype=np.uint8)


def point_dtype(
    fields: Iterable[PointFieldLike], point_step: int, *, is_bigendian: bool
) -> np.dtype[Any]:
    """A structured dtype of one point: x, y, z at their offsets, ``point_step`` bytes long."""
    order = ">" if is_bigendian else "<"
    by_name = {f.name: f for f in fields}
    missing = [axis for axis in AXES if axis not in by_name]
    if missing:
        raise CloudLayoutError(
            f"the cloud has no {', '.join(missing)} field (fields: {sorted(by_name) or 'none'})"
        )
    names, formats, offsets = [], [], []
    for axis in AXES:
        f = by_name[axis]
        code = DATATYPES.get(int(f.datatype))
        if code is None:
            raise CloudLayoutError(f"field {axis} has unknown datatype {f.datatype}")
        if int(f.count) < 1:
            raise CloudLayoutError(f"field {axis} has count {f.count}")
        size = int(code[1:])
        if f.offset < 0 or f.offset + size > point_step:
            raise CloudLayoutError(
                f"field {axis} ({size} bytes at offset {f.offset}) does not fit in "
                f"point_step {point_step}"
            )
        names.append(axis)
        formats.append(order + code)
        offsets.append(int(f.offset))
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )


def decode_xyz(
    fields: Sequence[PointFieldLike],
    data: Any,
    *,
    width: int,
    height: int,
    point_step: int,
    row_step: int,
    is_bigendian: bool,
    keep_invalid: bool = False,
) -> np.ndarray:
    """The (N, 3) float32 x, y, z of a PointCloud2's fields and data (row-major for
    organized clouds; non-finite points dropped unless ``keep_invalid``)."""
    if width < 0 or height < 0:
        raise CloudLayoutError(f"width {width} and height {height} must not be negative")
    if point_step <= 0:
        raise CloudLayoutError(f"point_step {point_step} must be positive")
    if row_step < width * point_step:
        raise CloudLayoutError(
            f"row_step {row_step} is shorter than width {width} x point_step {point_step}"
        )
    dtype = point_dtype(fields, point_step, is_bigendian=is_bigendian)
    raw = message_bytes(data)
    # The last row need not carry its row_step padding.
    needed = (height - 1) * row_step + width * point_step if height and width else 0
    if raw.size < needed:
        raise CloudLayoutError(
            f"data holds {raw.size} bytes; {height} rows of {width} points need {needed}"
        )
    if needed == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if row_step == width * point_step:
        points = raw[: height * row_step].view(dtype)
    else:
        padded = np.zeros(height * row_step, dtype=np.uint8)
        padded[:needed] = raw[:needed]
        rows = padded.reshape(height, row_step)[:, : width * point_step]
        points = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    xyz = np.empty((points.size, 3), dtype=np.float32)
    for i, axis in enumerate(AXES):
        xyz[:, i] = points[axis]
    if not keep_invalid:
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
    return xyz


def xyz_from_msg(msg: Any, *, keep_invalid: bool = False) -> np.ndarray:
    """:func:`decode_xyz` of a ``sensor_msgs/PointCloud2`` (ROS 1 or ROS 2) message."""
    return decode_xyz(
        list(msg.fields),
        msg.data,
        width=int(msg.width),
        height=int(msg.height),
        point_step=int(msg.point_step),
        row_step=int(msg.row_step),
        is_bigendian=bool(msg.is_bigendian),
        keep_invalid=keep_invalid,
    )


def encode_xyz(
    points: np.ndarray, *, is_bigendian: bool = False, datatype: int = FLOAT32
) -> tuple[list[Field], bytes, int]:
    """The ``fields``, ``data`` and ``point_step`` of an unorganized cloud of (N, 3) points:
    x, y, z packed with no padding (for publishing and for tests)."""
    code = DATATYPES[datatype]
    size = int(code[1:])
    fields = [Field(axis, i * size, datatype) for i, axis in enumerate(AXES)]
    order = ">" if is_bigendian else "<"
    data = np.ascontiguousarray(np.asarray(points).reshape(-1, 3), dtype=order + code).tobytes()
    return fields, data, 3 * size
