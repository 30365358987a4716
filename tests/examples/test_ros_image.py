"""Image decoding and PNG encoding (``den3d_ros.image``, clients/ros) and the bridge's view
triplets without ROS (``den3d_ros.bridge.BridgeCore`` with a recording client); where ROS 1's
Python packages are installed, a real ``sensor_msgs/Image`` through ROS's serialization."""

from __future__ import annotations

import array
import io
import struct
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from PIL import Image

from den3d_client import Den3dAPIError, Problem, Recognition, ScoredLabel, TeachAccepted
from den3d_ros.bridge import BridgeCore, Newest, parse_args
from den3d_ros.image import (
    ENCODINGS,
    ImageEncodingError,
    decode_image,
    encode_image,
    image_from_msg,
    png,
)
from tests.examples.ros_helpers import ros_sensor_msgs

RNG = np.random.default_rng(11)
H, W = 5, 7
RGB = RNG.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
GREY = RNG.integers(0, 256, size=(H, W), dtype=np.uint8)


def _decode(encoding: str, data: Any, step: int, bigendian: bool = False) -> np.ndarray:
    return decode_image(encoding, data, width=W, height=H, step=step, is_bigendian=bigendian)


def _rows(pixel_bytes: np.ndarray, step: int) -> bytes:
    """(H, W * pixel size) uint8 rows padded with 0xAA up to ``step`` (padding must not leak)."""
    out = np.full((H, step), 0xAA, dtype=np.uint8)
    out[:, : pixel_bytes.shape[1]] = pixel_bytes
    return out.tobytes()


@pytest.mark.parametrize("step_pad", [0, 3, 17])
def test_rgb8_bgr8_rgba8_bgra8_by_hand(step_pad: int) -> None:
    alpha = np.full((H, W, 1), 9, dtype=np.uint8)
    layouts = {
        "rgb8": RGB,
        "bgr8": RGB[:, :, ::-1],
        "rgba8": np.concatenate([RGB, alpha], axis=2),
        "bgra8": np.concatenate([RGB[:, :, ::-1], alpha], axis=2),
    }
    for encoding, planes in layouts.items():
        row = planes.reshape(H, -1)
        data = _rows(row, row.shape[1] + step_pad)
        out = _decode(encoding, data, row.shape[1] + step_pad)
        assert out.dtype == np.uint8 and out.shape == (H, W, 3) and out.flags.c_contiguous
        np.testing.assert_array_equal(out, RGB, err_msg=encoding)


@pytest.mark.parametrize("encoding", ["mono8", "8UC1"])
def test_mono8_with_row_padding(encoding: str) -> None:
    data = _rows(GREY, W + 5)
    out = _decode(encoding, data, W + 5)
    assert out.shape == (H, W)
    np.testing.assert_array_equal(out, GREY)


def test_the_last_row_need_not_carry_its_padding() -> None:
    data = _rows(GREY, W + 4)[:-4]
    np.testing.assert_array_equal(_decode("mono8", data, W + 4), GREY)


@pytest.mark.parametrize("bigendian", [False, True])
def test_16_bit_samples_honour_the_byte_order_and_keep_the_high_byte(bigendian: bool) -> None:
    wide = RNG.integers(0, 65536, size=(H, W), dtype=np.uint32)
    fmt = ">" if bigendian else "<"
    packed = b"".join(
        b"".join(struct.pack(fmt + "H", int(v)) for v in row) + b"\x00\x00" for row in wide
    )
    step = 2 * W + 2
    out = _decode("mono16", packed, step, bigendian)
    np.testing.assert_array_equal(out, (wide >> 8).astype(np.uint8))
    np.testing.assert_array_equal(_decode("16UC1", packed, step, bigendian), out)
    # The same bytes read in the other order are other pixels: the flag is honoured.
    swapped = _decode("mono16", packed, step, not bigendian)
    expected_swapped = (((wide & 0xFF) << 8 | wide >> 8) >> 8).astype(np.uint8)
    np.testing.assert_array_equal(swapped, expected_swapped)


@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("encoding", ["rgb16", "bgr16", "rgba16", "bgra16"])
def test_16_bit_colour_round_trips(encoding: str, bigendian: bool) -> None:
    data, step = encode_image(RGB, encoding, step=ENCODINGS[encoding].channels * 2 * W + 6,
                              is_bigendian=bigendian)  # fmt: skip
    np.testing.assert_array_equal(_decode(encoding, data, step, bigendian), RGB)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_encode_image_round_trips_colour_and_repeats_grey(encoding: str) -> None:
    data, step = encode_image(RGB, encoding, step=4 * W + 1)
    np.testing.assert_array_equal(_decode(encoding, data, step), RGB)
    data, step = encode_image(GREY, encoding)
    out = _decode(encoding, data, step)
    assert (out == GREY[:, :, None]).all()


def test_colour_to_mono_is_bt601_luma_as_pillow() -> None:
    data, step = encode_image(RGB, "mono8")
    ours = _decode("mono8", data, step).astype(int)
    pillows = np.asarray(Image.fromarray(RGB).convert("L")).astype(int)
    assert np.abs(ours - pillows).max() <= 1


@pytest.mark.parametrize(
    ("encoding", "why"),
    [
        ("32FC1", "floating-point"),
        ("64FC1", "floating-point"),
        ("bayer_rggb8", "debayered"),
        ("yuv422", "YUV"),
        ("8UC3", "channel order"),
        ("16SC1", "signed"),
        ("jpeg", "not supported"),
        ("", "not supported"),
    ],
)
def test_other_encodings_are_refused_with_the_reason(encoding: str, why: str) -> None:
    with pytest.raises(ImageEncodingError, match=why) as caught:
        _decode(encoding, bytes(4 * H * W * 8), 4 * W * 8)
    assert repr(encoding) in str(caught.value) and "rgb8" in str(caught.value)


def test_layouts_the_data_does_not_hold_are_refused() -> None:
    with pytest.raises(ImageEncodingError, match="step 20 is shorter"):
        _decode("rgb8", bytes(1000), 20)
    with pytest.raises(ImageEncodingError, match="data holds 34 bytes"):
        _decode("mono8", bytes(H * W - 1), W)
    with pytest.raises(ImageEncodingError, match="must be positive"):
        decode_image("mono8", b"", width=0, height=0, step=0)


def test_ros2_arrays_and_lists_as_data() -> None:
    data = _rows(GREY, W)
    np.testing.assert_array_equal(_decode("mono8", array.array("B", data), W), GREY)
    np.testing.assert_array_equal(_decode("mono8", list(data), W), GREY)
    msg = SimpleNamespace(encoding="mono8", data=array.array("B", data), width=W, height=H,
                          step=W, is_bigendian=0)  # fmt: skip
    np.testing.assert_array_equal(image_from_msg(msg), GREY)


@pytest.mark.parametrize("pixels", [GREY, RGB, np.zeros((1, 1), np.uint8)], ids=["L", "RGB", "1"])
def test_png_is_what_pillow_reads(pixels: np.ndarray) -> None:
    for level in (0, 1, 9):
        with Image.open(io.BytesIO(png(pixels, level=level))) as im:
            assert im.mode == ("RGB" if pixels.ndim == 3 else "L")
            np.testing.assert_array_equal(np.asarray(im), pixels)


def test_png_refuses_what_it_cannot_encode() -> None:
    with pytest.raises(ValueError, match="uint8"):
        png(GREY.astype(np.uint16))
    with pytest.raises(ValueError, match="shape"):
        png(np.zeros((2, 2, 4), np.uint8))
    with pytest.raises(ValueError, match="one pixel"):
        png(np.zeros((0, 3), np.uint8))


# ------------------------------------------------------------ the bridge without ROS
class Recording:
    """A light client stand-in: answers from a script, records every call."""

    def __init__(self, answers: list[Any]) -> None:
        self.answers = answers
        self.calls: list[tuple[str, dict[str, Any]]] = []

    def recognize(self, **kw: Any) -> Recognition:
        self.calls.append(("recognize", kw))
        answer = self.answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer  # type: ignore[no-any-return]

    def teach(self, label: str, **kw: Any) -> TeachAccepted:
        self.calls.append(("teach", {"label": label, **kw}))
        return TeachAccepted(job_id="j1", category=label, examples_stored=1)


def _seen(label: str, known: bool) -> Recognition:
    return Recognition(label=label, confidence=0.9, known=known, novelty=0.5,
                       novelty_threshold=1.0, top_k=(ScoredLabel(label=label, score=0.9),),
                       model_version=2, recognition_id="r1", timings_ms={})  # fmt: skip


def test_a_triplet_is_sent_as_three_pngs_and_taught_with_the_same_views() -> None:
    no_model = Den3dAPIError(Problem(title="Conflict", status=409, detail="no model"))
    client = Recording([no_model, _seen("mug", True)])
    published: dict[str, list[dict[str, Any]]] = {"answer": [], "ask": [], "taught": []}
    core = BridgeCore(
        client,
        publish_answer=published["answer"].append,
        publish_ask=published["ask"].append,
        publish_taught=published["taught"].append,
    )
    views = [RGB, GREY, RGB[:, :, ::-1].copy()]
    answer = core.on_views(views, seq=4, frame_id="cam0", stamp=12.5,
                           encodings=["rgb8", "mono8", "bgr8"])  # fmt: skip
    assert answer["input"] == "views" and answer["asked"] and answer["error"] is None
    assert answer["views"] == ["7x5 rgb8", "7x5 mono8", "7x5 bgr8"]
    assert published["ask"][0]["frame_id"] == "cam0" and published["ask"][0]["stamp"] == 12.5
    sent = client.calls[0][1]["views"]
    assert len(sent) == 3
    for png_bytes, pixels in zip(sent, views, strict=True):
        with Image.open(io.BytesIO(png_bytes)) as im:
            np.testing.assert_array_equal(np.asarray(im), pixels)
    taught = core.on_label("mug")
    assert taught is not None and taught["action"] == "taught" and taught["input"] == "views"
    name, kw = client.calls[1]
    assert name == "teach" and kw["views"] == sent and "cloud" not in kw
    assert kw["idempotency_key"].startswith("ros-bridge-")
    # Known now: no question, nothing kept, a label that agrees is ignored.
    answer = core.on_views(views, seq=5)
    assert answer["label"] == "mug" and answer["known"] and not answer["asked"]
    assert core.on_label("mug") is None
    with pytest.raises(ValueError, match="3 images"):
        core.on_views(views[:2])


def test_the_same_views_and_label_give_the_same_idempotency_key() -> None:
    keys = []
    for _ in range(2):
        client = Recording([_seen("cup", False)])
        core = BridgeCore(client, publish_answer=lambda _: None, publish_ask=lambda _: None,
                          publish_taught=lambda _: None)  # fmt: skip
        core.on_views([GREY, GREY, GREY])
        core.on_label("cup")
        keys.append(client.calls[1][1]["idempotency_key"])
    assert keys[0] == keys[1]


def test_the_newest_triplet_slot_drops_what_a_newer_one_replaced() -> None:
    slot = Newest()
    assert slot.take(timeout=0.01) is None
    slot.put("a")
    slot.put("b")
    assert slot.take(timeout=1.0) == "b" and slot.dropped == 1
    assert slot.take(timeout=0.01) is None


def test_image_topics_options() -> None:
    assert parse_args([]).image_topics == ["/den3d/view_0", "/den3d/view_1", "/den3d/view_2"]
    args = parse_args(["--image-topics", "/cam0/image, /cam1/image,/cam2/image", "__name:=x"])
    assert args.image_topics == ["/cam0/image", "/cam1/image", "/cam2/image"]
    assert parse_args(["--image-topics", ""]).image_topics == []
    with pytest.raises(SystemExit):
        parse_args(["--image-topics", "/a,/b"])


# ------------------------------------------------------------ a real sensor_msgs/Image
@pytest.mark.parametrize(("encoding", "bigendian"), [("bgr8", 0), ("mono16", 1), ("rgb8", 0)])
def test_a_ros_image_through_ros_serialization(encoding: str, bigendian: int) -> None:
    image_type = ros_sensor_msgs().msg.Image
    pixels = RGB if encoding != "mono16" else GREY
    data, step = encode_image(pixels, encoding, step=None, is_bigendian=bool(bigendian))
    data, step = encode_image(pixels, encoding, step=step + 3, is_bigendian=bool(bigendian))
    msg = image_type(height=H, width=W, encoding=encoding, is_bigendian=bigendian, step=step,
                     data=data)  # fmt: skip
    buf = io.BytesIO()
    msg.serialize(buf)
    received = image_type()
    received.deserialize(buf.getvalue())
    np.testing.assert_array_equal(image_from_msg(received), pixels)
