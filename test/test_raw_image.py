"""The node's raw image path (semcond_ros.raw_image): the fields and pixels read from the serialized bytes equal
rclpy's deserialization, on odd sizes, strides, encodings, byte orders and header lengths, and what the converters
refuse they refuse alike."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

pytest.importorskip("rclpy")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from semcond_core import frame_policy  # noqa: E402
from semcond_ros import conversions as conv  # noqa: E402
from semcond_ros.raw_image import RawFormatError, parse_image  # noqa: E402

ENCODINGS = {"mono8": (1, 1), "8UC1": (1, 1), "mono16": (1, 2), "16UC1": (1, 2), "bgr8": (3, 1), "rgb8": (3, 1),
             "8UC3": (3, 1), "bgra8": (4, 1), "rgba8": (4, 1), "8UC4": (4, 1)}


def _message(encoding: str, width: int, height: int, pad: int, frame_id: str, bigendian: int = 0,
             data_delta: int = 0, seed: int = 0) -> Image:
    channels, item = ENCODINGS.get(encoding, (2, 1))
    step = width * channels * item + pad
    rng = np.random.default_rng(seed)
    msg = Image(height=height, width=width, encoding=encoding, is_bigendian=bigendian, step=step)
    msg.data = rng.integers(0, 256, max(0, step * height + data_delta), dtype=np.uint8).tobytes()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1_700_000_123, 987_654_321
    return msg


def _prepared(msg):
    try:
        p = frame_policy.prepare_image_message(msg, 0, conv.image_msg_to_bgr)
        return "ok", p.image, p.original_size
    except conv.ConversionError as err:
        return "refused", err.reason, str(err)


CASES = [  # (encoding, width, height, row padding, frame_id, is_bigendian)
    *[(e, w, h, pad, fid, 0) for e, (w, h), pad, fid in itertools.product(
        ("mono8", "bgr8", "rgb8", "bgra8", "rgba8", "8UC3", "mono16", "16UC1"),
        ((17, 16), (33, 20)), (0, 3), ("", "c", "cam", "camera_optical_frame"))],
    ("mono16", 19, 16, 2, "cam", 1), ("16UC1", 21, 17, 0, "x", 1), ("bgr8", 640, 480, 0, "camera_optical", 0),
]


@pytest.mark.parametrize("encoding,width,height,pad,frame_id,bigendian", CASES)
def test_parsed_fields_and_pixels_equal_rclpy_deserialization(encoding, width, height, pad, frame_id, bigendian):
    msg = _message(encoding, width, height, pad, frame_id, bigendian, seed=width * 31 + pad)
    buf = serialize_message(msg)
    ref = deserialize_message(buf, Image)
    raw = parse_image(buf)
    assert raw.header.stamp == (ref.header.stamp.sec, ref.header.stamp.nanosec)
    assert (raw.header.frame_id, raw.height, raw.width, raw.encoding, raw.is_bigendian, raw.step) == \
        (ref.header.frame_id, ref.height, ref.width, ref.encoding, ref.is_bigendian, ref.step)
    assert np.array_equal(raw.data, np.frombuffer(ref.data, np.uint8))
    assert np.shares_memory(raw.data, np.frombuffer(buf, np.uint8))   # a view, not a copy
    a, b = _prepared(raw), _prepared(ref)
    assert a[0] == b[0] == "ok"
    assert a[1].dtype == b[1].dtype and a[1].shape == b[1].shape and np.array_equal(a[1], b[1])
    assert a[2] == b[2]


@pytest.mark.parametrize("encoding,delta,pad", [("bgr8", -1, 0), ("bgr8", 5, 0), ("mono8", 0, -1),
                                                ("yuv422", 0, 0), ("bgr8", None, 0)])
def test_malformed_images_are_refused_alike(encoding, delta, pad):
    if delta is None:   # no pixels at all
        msg = _message(encoding, 8, 8, pad, "cam")
        msg.data = b""
    else:
        msg = _message(encoding, 20, 16, pad, "cam", data_delta=delta)
    buf = serialize_message(msg)
    a, b = _prepared(parse_image(buf)), _prepared(deserialize_message(buf, Image))
    assert a[0] == b[0]
    assert a[1] == b[1] if a[0] == "refused" else np.array_equal(a[1], b[1])


def test_stamp_factory_and_stamp_ns():
    buf = serialize_message(_message("mono8", 16, 16, 0, "cam"))
    raw = parse_image(buf, lambda sec, nsec: type("T", (), {"sec": sec, "nanosec": nsec})())
    assert conv.stamp_to_ns(raw.header.stamp) == 1_700_000_123 * 10 ** 9 + 987_654_321


def test_not_a_serialized_image_raises():
    buf = serialize_message(_message("bgr8", 16, 16, 0, "cam"))
    with pytest.raises(RawFormatError):
        parse_image(buf[:-7])                       # pixels cut short
    with pytest.raises(RawFormatError):
        parse_image(buf[:30])                       # fields cut short
    with pytest.raises(RawFormatError):
        parse_image(b"\x7f\x7f\x00\x00" + buf[4:])  # unknown encapsulation
    with pytest.raises(RawFormatError):
        parse_image(b"")
