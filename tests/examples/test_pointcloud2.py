"""PointCloud2 decoding (``den3d_ros.pointcloud2``, clients/ros): every layout the message can
describe, checked without ROS and, where ROS 1's Python packages are installed, against real
``sensor_msgs`` messages built and read by ROS's own ``sensor_msgs.point_cloud2``."""

from __future__ import annotations

import struct
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from den3d_ros.pointcloud2 import (
    FLOAT32,
    FLOAT64,
    INT16,
    UINT8,
    CloudLayoutError,
    Field,
    decode_xyz,
    encode_xyz,
    xyz_from_msg,
)
from tests.examples.ros_helpers import ros_sensor_msgs

RNG = np.random.default_rng(7)
POINTS = RNG.normal(size=(50, 3)).astype(np.float32)
XYZ = [Field(a, 4 * i, FLOAT32) for i, a in enumerate("xyz")]


def _structured(points: np.ndarray, layout: dict[str, Any], itemsize: int) -> bytes:
    spec: Any = {**layout, "itemsize": itemsize}
    arr = np.zeros(len(points), dtype=np.dtype(spec))
    for i, axis in enumerate("xyz"):
        arr[axis] = points[:, i]
    if "intensity" in layout["names"]:
        arr["intensity"] = 99
    return arr.tobytes()


def test_packed_little_endian_float32_round_trips() -> None:
    fields, data, step = encode_xyz(POINTS)
    out = decode_xyz(
        fields, data, width=50, height=1, point_step=step, row_step=50 * step, is_bigendian=False
    )
    assert out.dtype == np.float32 and out.shape == (50, 3)
    np.testing.assert_array_equal(out, POINTS)


@pytest.mark.parametrize("bigendian", [False, True])
def test_any_offsets_padding_other_fields_and_endianness(bigendian: bool) -> None:
    order = ">" if bigendian else "<"
    # z first, then an rgb-like uint8, x as float64, y at an odd offset; 40-byte points.
    layout = {
        "names": ["z", "intensity", "x", "y"],
        "formats": [order + "f4", "u1", order + "f8", order + "f4"],
        "offsets": [0, 4, 8, 17],
    }
    data = _structured(POINTS, layout, 40)
    fields = [
        Field("z", 0, FLOAT32),
        Field("intensity", 4, UINT8),
        Field("x", 8, FLOAT64),
        Field("y", 17, FLOAT32),
    ]
    out = decode_xyz(
        fields, data, width=50, height=1, point_step=40, row_step=2000, is_bigendian=bigendian
    )
    np.testing.assert_allclose(out, POINTS, rtol=1e-6)
    # The same bytes read with the other byte order are other numbers: the flag is honoured.
    other = decode_xyz(
        fields,
        data,
        width=50,
        height=1,
        point_step=40,
        row_step=2000,
        is_bigendian=not bigendian,
        keep_invalid=True,
    )
    assert not np.allclose(other, POINTS, equal_nan=True)


def test_integer_coordinates_are_read_as_numbers() -> None:
    ints = np.array([[1, -2, 3], [400, 500, -600]], dtype=np.int16)
    data = ints.astype(">i2").tobytes()
    fields = [Field(a, 2 * i, INT16) for i, a in enumerate("xyz")]
    out = decode_xyz(fields, data, width=2, height=1, point_step=6, row_step=12, is_bigendian=True)
    np.testing.assert_array_equal(out, ints.astype(np.float32))


def test_an_organized_cloud_with_row_padding_and_no_returns() -> None:
    height, width, step, row_step = 4, 5, 16, 5 * 16 + 12  # 12 bytes of padding per row
    grid = RNG.normal(size=(height, width, 3)).astype(np.float32)
    grid[1, 2] = np.nan  # no return there
    grid[3, 0, 1] = np.inf
    rows = []
    layout = {"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8]}
    for r in range(height):
        rows.append(_structured(grid[r], layout, step) + b"\xab" * 12)
    data = b"".join(rows)[:-12]  # the last row's padding may be missing
    fields = [Field(a, 4 * i, FLOAT32) for i, a in enumerate("xyz")]
    kw: dict[str, Any] = {
        "width": width,
        "height": height,
        "point_step": step,
        "row_step": row_step,
    }
    out = decode_xyz(fields, data, is_bigendian=False, **kw)
    flat = grid.reshape(-1, 3)
    valid = np.isfinite(flat).all(axis=1)
    assert out.shape == (int(valid.sum()), 3) == (18, 3)
    np.testing.assert_array_equal(out, flat[valid])
    everything = decode_xyz(fields, data, is_bigendian=False, keep_invalid=True, **kw)
    np.testing.assert_array_equal(everything, flat)


def test_an_empty_cloud_is_zero_points() -> None:
    fields, _data, step = encode_xyz(np.zeros((0, 3)))
    out = decode_xyz(
        fields, b"", width=0, height=1, point_step=step, row_step=0, is_bigendian=False
    )
    assert out.shape == (0, 3)


@pytest.mark.parametrize(
    ("fields", "data", "kw", "message"),
    [
        ([Field("x", 0, FLOAT32), Field("y", 4, FLOAT32)], b"\0" * 12, {}, "no z field"),
        ([Field(a, 4 * i, 99) for i, a in enumerate("xyz")], b"\0" * 12, {}, "unknown datatype"),
        (
            [Field("x", 0, FLOAT32), Field("y", 4, FLOAT32), Field("z", 10, FLOAT32)],
            b"\0" * 12,
            {},
            "does not fit in point_step 12",
        ),
        (XYZ, b"\0" * 11, {}, "holds 11 bytes"),
        (XYZ, b"\0" * 12, {"row_step": 8}, "row_step 8"),
        (XYZ, b"\0" * 12, {"point_step": 0}, "point_step 0"),
    ],
)  # fmt: skip
def test_a_layout_the_data_does_not_hold_is_refused_with_the_reason(
    fields: list[Field], data: bytes, kw: dict[str, int], message: str
) -> None:
    args: dict[str, Any] = {"width": 1, "height": 1, "point_step": 12, "row_step": 12, **kw}
    with pytest.raises(CloudLayoutError, match=message):
        decode_xyz(fields, data, is_bigendian=False, **args)


def test_a_message_object_with_ros2_s_array_data() -> None:
    """ROS 2 hands ``data`` over as ``array.array('B')``; ROS 1 as ``bytes``."""
    import array

    fields, data, step = encode_xyz(POINTS)
    msg = SimpleNamespace(
        fields=fields,
        data=array.array("B", data),
        width=50,
        height=1,
        point_step=step,
        row_step=50 * step,
        is_bigendian=False,
    )
    np.testing.assert_array_equal(xyz_from_msg(msg), POINTS)


# ------------------------------------------------------------ real sensor_msgs messages


def test_a_cloud_built_by_ros_s_own_create_cloud() -> None:
    sensor_msgs = ros_sensor_msgs()
    from sensor_msgs.msg import PointField
    from std_msgs.msg import Header

    fields = [
        PointField("x", 0, PointField.FLOAT32, 1),
        PointField("y", 4, PointField.FLOAT32, 1),
        PointField("z", 8, PointField.FLOAT32, 1),
        PointField("rgb", 12, PointField.UINT32, 1),
        PointField("intensity", 16, PointField.FLOAT64, 1),
    ]
    rows = [(float(x), float(y), float(z), 0xFF00FF, 0.5) for x, y, z in POINTS]
    msg = sensor_msgs.point_cloud2.create_cloud(Header(frame_id="camera"), fields, rows)
    assert msg.point_step == 24 and isinstance(msg.data, bytes)
    np.testing.assert_array_equal(xyz_from_msg(msg), POINTS)


def test_a_big_endian_padded_message_reads_as_ros_s_read_points_reads_it() -> None:
    sensor_msgs = ros_sensor_msgs()
    from sensor_msgs.msg import PointCloud2, PointField

    step = 32
    data = b"".join(
        struct.pack(">d", x) + b"\0" * 4 + struct.pack(">f", y) + struct.pack(">f", z) + b"\0" * 12
        for x, y, z in POINTS.tolist()
    )
    msg = PointCloud2(
        height=1,
        width=len(POINTS),
        fields=[
            PointField("x", 0, PointField.FLOAT64, 1),
            PointField("y", 12, PointField.FLOAT32, 1),
            PointField("z", 16, PointField.FLOAT32, 1),
        ],
        is_bigendian=True,
        point_step=step,
        row_step=step * len(POINTS),
        data=data,
        is_dense=True,
    )
    ros = np.array(list(sensor_msgs.point_cloud2.read_points(msg, ("x", "y", "z"))))
    ours = xyz_from_msg(msg)
    np.testing.assert_allclose(ours, ros.astype(np.float32))
    np.testing.assert_allclose(ours, POINTS, rtol=1e-6)
    # It survives ROS's own serialization: what arrives on a topic is what was published.
    import io

    buf = io.BytesIO()
    msg.serialize(buf)
    received = PointCloud2()
    received.deserialize(buf.getvalue())
    np.testing.assert_array_equal(xyz_from_msg(received), ours)
