"""ROS message ↔ numpy / Camera / Pose conversions (rclpy message classes, no DDS traffic)."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")

import cv2  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image  # noqa: E402

from semcond_core.types import Camera, Pose  # noqa: E402
from semcond_ros import conversions as conv  # noqa: E402
from semcond_ros.conversions import ConversionError  # noqa: E402

RNG = np.random.default_rng(0)
H, W = 7, 11  # odd sizes catch stride mistakes


def _msg(arr_bytes: bytes, enc: str, w: int = W, h: int = H, step: int | None = None, big: int = 0) -> Image:
    m = Image()
    m.height, m.width, m.encoding, m.is_bigendian = h, w, enc, big
    m.step = step if step is not None else len(arr_bytes) // h
    m.data = arr_bytes
    return m


def _img(channels: int, dtype=np.uint8) -> np.ndarray:
    hi = 65535 if dtype == np.uint16 else 255
    shape = (H, W) if channels == 1 else (H, W, channels)
    return RNG.integers(0, hi + 1, shape).astype(dtype)


# --------------------------------------------------------------------------------------- raw encodings

@pytest.mark.parametrize("enc,channels,dtype", [
    ("mono8", 1, np.uint8), ("8UC1", 1, np.uint8), ("mono16", 1, np.uint16), ("16UC1", 1, np.uint16),
    ("bgr8", 3, np.uint8), ("8UC3", 3, np.uint8), ("rgb8", 3, np.uint8),
    ("bgra8", 4, np.uint8), ("rgba8", 4, np.uint8), ("8UC4", 4, np.uint8)])
def test_every_encoding_roundtrips(enc, channels, dtype):
    arr = _img(channels, dtype)
    msg = conv.numpy_to_image_msg(arr, encoding=enc, stamp_ns=1_500_000_000_123_456_789, frame_id="cam")
    assert msg.step == W * channels * np.dtype(dtype).itemsize
    assert conv.stamp_to_ns(msg.header.stamp) == 1_500_000_000_123_456_789 and msg.header.frame_id == "cam"
    back = conv.image_to_numpy(msg)
    assert back.dtype == dtype and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)


def test_channel_orders_become_bgr():
    bgr = _img(3)
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    alpha = RNG.integers(0, 256, (H, W, 1), dtype=np.uint8)
    cases = {
        "bgr8": bgr, "8UC3": bgr, "rgb8": rgb,
        "bgra8": np.concatenate([bgr, alpha], axis=2), "8UC4": np.concatenate([bgr, alpha], axis=2),
        "rgba8": np.concatenate([rgb, alpha], axis=2),
    }
    for enc, arr in cases.items():
        out = conv.image_msg_to_bgr(conv.numpy_to_image_msg(arr, encoding=enc))
        assert out.flags.c_contiguous and out.dtype == np.uint8
        np.testing.assert_array_equal(out, bgr, err_msg=enc)


def test_mono_stays_grey_and_16_bit_scales_to_8():
    grey = _img(1)
    out = conv.image_msg_to_bgr(conv.numpy_to_image_msg(grey, encoding="mono8"))
    assert out.shape == (H, W)
    np.testing.assert_array_equal(out, grey)
    g16 = np.zeros((H, W), np.uint16)
    g16[0, :4] = [0, 257, 32768, 65535]
    out = conv.image_msg_to_bgr(conv.numpy_to_image_msg(g16, encoding="mono16"))
    assert out.dtype == np.uint8
    assert out[0, :4].tolist() == [0, 1, 128, 255]


def test_zero_copy_for_bgr8():
    arr = _img(3)
    msg = conv.numpy_to_image_msg(arr)
    view = conv.image_to_numpy(msg)
    assert np.shares_memory(view, np.frombuffer(msg.data, np.uint8))
    assert np.shares_memory(conv.image_msg_to_bgr(msg), np.frombuffer(msg.data, np.uint8))


@pytest.mark.parametrize("enc,channels,dtype,pad", [
    ("bgr8", 3, np.uint8, 5), ("mono8", 1, np.uint8, 3), ("mono16", 1, np.uint16, 1), ("rgba8", 4, np.uint8, 12)])
def test_row_padding_is_skipped(enc, channels, dtype, pad):
    arr = _img(channels, dtype)
    row = W * channels * np.dtype(dtype).itemsize
    step = row + pad
    buf = np.full((H, step), 0xEE, np.uint8)
    buf[:, :row] = np.ascontiguousarray(arr).view(np.uint8).reshape(H, row)
    msg = _msg(buf.tobytes(), enc, step=step)
    back = conv.image_to_numpy(msg)
    np.testing.assert_array_equal(back, arr)
    assert np.shares_memory(back, np.frombuffer(msg.data, np.uint8)) or dtype != np.uint8


def test_big_endian_mono16():
    arr = _img(1, np.uint16)
    arr[0, 0] = 0x0102  # asymmetric bytes: a swap mistake shows
    msg = _msg(arr.astype(">u2").tobytes(), "mono16", step=W * 2, big=1)
    back = conv.image_to_numpy(msg)
    assert back.dtype == np.uint16 and back.dtype.isnative
    np.testing.assert_array_equal(back, arr)
    little = _msg(arr.astype("<u2").tobytes(), "mono16", step=W * 2, big=0)
    np.testing.assert_array_equal(conv.image_to_numpy(little), arr)
    # the same bytes read with the wrong flag give different values (the flag is honoured)
    wrong = _msg(arr.astype(">u2").tobytes(), "mono16", step=W * 2, big=0)
    assert conv.image_to_numpy(wrong)[0, 0] == 0x0201


@pytest.mark.parametrize("kind", ["step", "data_short", "data_long", "zero", "too_large", "encoding"])
def test_malformed_images_raise_with_reason(kind):
    good = np.zeros((H, W, 3), np.uint8).tobytes()
    if kind == "step":
        msg, reason = _msg(good, "bgr8", step=W * 3 - 1), "step"
    elif kind == "data_short":
        msg, reason = _msg(good[:-1], "bgr8", step=W * 3), "data_length"
    elif kind == "data_long":
        msg, reason = _msg(good + b"\0", "bgr8", step=W * 3), "data_length"
    elif kind == "zero":
        msg, reason = _msg(b"", "bgr8", w=0, h=0, step=0), "empty"
    elif kind == "too_large":
        msg, reason = _msg(b"\0" * (20000 * 3), "bgr8", w=20000, h=1, step=60000), "too_large"
    else:
        msg, reason = _msg(good, "yuv422", step=W * 3), "encoding"
    with pytest.raises(ConversionError) as exc:
        conv.image_msg_to_bgr(msg)
    assert exc.value.reason == reason
    assert str(exc.value)  # a message for the log


def test_numpy_to_image_refuses_mismatched_arrays():
    with pytest.raises(ConversionError):
        conv.numpy_to_image_msg(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ConversionError):
        conv.numpy_to_image_msg(np.zeros((4, 4), np.uint8), encoding="bgr8")


# --------------------------------------------------------------------------------------- compressed

def _compressed(data: bytes, fmt: str) -> CompressedImage:
    m = CompressedImage()
    m.format = fmt
    m.data = data
    return m


def test_compressed_png_and_jpeg_decode():
    arr = _img(3)
    ok, png = cv2.imencode(".png", arr)
    np.testing.assert_array_equal(conv.compressed_msg_to_bgr(_compressed(png.tobytes(), "png")), arr)
    smooth = cv2.GaussianBlur(np.kron(_img(3), np.ones((8, 8, 1), np.uint8)), (5, 5), 0)
    ok, jpg = cv2.imencode(".jpg", smooth, [cv2.IMWRITE_JPEG_QUALITY, 95])
    out = conv.compressed_msg_to_bgr(_compressed(jpg.tobytes(), "jpeg"))
    np.testing.assert_array_equal(out, cv2.imdecode(jpg, cv2.IMREAD_COLOR))  # BGR, not swapped
    assert np.abs(out.astype(int) - smooth).mean() < 10
    grey = _img(1)
    ok, gpng = cv2.imencode(".png", grey)
    assert conv.compressed_msg_to_bgr(_compressed(gpng.tobytes(), "png")).shape == (H, W)


@pytest.mark.parametrize("data,reason", [(b"", "empty"), (b"\xff\xd8\xff\xe0garbage", "decode")])
def test_malformed_compressed(data, reason):
    with pytest.raises(ConversionError) as exc:
        conv.compressed_msg_to_bgr(_compressed(data, "jpeg"))
    assert exc.value.reason == reason


def test_a_jpeg_cut_short_is_refused_not_decoded_half_grey():
    """A JPEG that ends before its end-of-image marker is refused with its own reason, ``truncated`` (cut in transit
    or by the recorder), also on the node's path that decodes a large JPEG reduced. ``cv2.imread`` decodes such a
    file with the missing rows grey; this ``cv2.imdecode`` (5.0) mostly returns None (reason ``decode``, which told
    a cut message from garbage no better), but decodes one that lacks only the marker."""
    from types import SimpleNamespace

    from semcond_core import frame_policy

    img = cv2.GaussianBlur(RNG.integers(0, 256, (480, 640, 3)).astype(np.uint8), (7, 7), 0)
    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    whole = jpg.tobytes()
    assert conv.compressed_msg_to_bgr(_compressed(whole, "jpeg")).shape == (480, 640, 3)
    for cut in (whole[: len(whole) * 4 // 5], whole[:-2]):
        with pytest.raises(ConversionError) as exc:
            conv.compressed_msg_to_bgr(_compressed(cut, "jpeg"))
        assert exc.value.reason == "truncated" and "cut short" in str(exc.value)
        with pytest.raises(ConversionError) as exc:   # decoded at 1/2 of its size for a 320 px processing side
            frame_policy.prepare_compressed(SimpleNamespace(format="jpeg", data=np.frombuffer(cut, np.uint8)), 320)
        assert exc.value.reason == "truncated"
    assert frame_policy.prepare_compressed(_compressed(whole, "jpeg"), 320).used_size is not None


# --------------------------------------------------------------------------------------- camera info

def _info(k=(500.0, 0, 320, 0, 510.0, 240, 0, 0, 1), d=(), model="plumb_bob", w=640, h=480) -> CameraInfo:
    m = CameraInfo()
    m.width, m.height, m.distortion_model = w, h, model
    m.k = [float(x) for x in k]
    m.d = [float(x) for x in d]
    return m


def test_camera_info_pinhole_and_plumb_bob():
    cam = conv.camera_from_info(_info())
    assert cam.model == "PINHOLE" and (cam.width, cam.height) == (640, 480)
    assert cam.params == (500.0, 510.0, 320.0, 240.0)
    cam = conv.camera_from_info(_info(d=(0.1, -0.05, 0.001, 0.002, 0.0)))
    assert cam.model == "OPENCV"
    assert cam.params == (500.0, 510.0, 320.0, 240.0, 0.1, -0.05, 0.001, 0.002)
    # all-zero coefficients of another model are plain pinhole
    assert conv.camera_from_info(_info(d=(0,) * 8, model="rational_polynomial")).model == "PINHOLE"


def test_camera_info_roundtrip():
    for cam in (Camera("PINHOLE", 320, 240, (260.0, 262.0, 159.5, 119.5)),
                Camera("OPENCV", 640, 480, (500.0, 501.0, 320.0, 240.0, 0.1, -0.02, 0.001, -0.002))):
        assert conv.camera_from_info(conv.camera_to_info_msg(cam)) == cam


@pytest.mark.parametrize("kwargs,reason", [
    (dict(d=(0.1, 0, 0, 0, 0, 0.2, 0, 0), model="rational_polynomial"), "distortion_model"),
    (dict(d=(0.1, 0.1, 0, 0), model="equidistant"), "distortion_model"),
    (dict(d=(0.1, 0, 0, 0, 0.05)), "distortion_model"),          # plumb_bob k3 ≠ 0
    (dict(k=(0,) * 9), "uncalibrated"),
    (dict(w=0, h=0), "empty"),
    (dict(w=100000, h=10), "too_large")])
def test_camera_info_refused(kwargs, reason):
    with pytest.raises(ConversionError) as exc:
        conv.camera_from_info(_info(**kwargs))
    assert exc.value.reason == reason


def test_camera_info_binning_and_roi():
    m = _info()
    m.binning_x = m.binning_y = 2
    cam = conv.camera_from_info(m)
    assert (cam.width, cam.height) == (320, 240)
    np.testing.assert_allclose(cam.params, (250.0, 255.0, 159.75, 119.75))
    m = _info()
    m.roi.x_offset, m.roi.y_offset, m.roi.width, m.roi.height = 100, 50, 200, 100
    cam = conv.camera_from_info(m)
    assert (cam.width, cam.height) == (200, 100)
    np.testing.assert_allclose(cam.params, (500.0, 510.0, 220.0, 190.0))


# --------------------------------------------------------------------------------------- poses

def _world_from_cam_pose() -> tuple[Pose, np.ndarray, np.ndarray]:
    """Camera at (1, 2, 3) looking along world +x with image-down = world −z."""
    R_wc = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)  # columns: cam x, y, z in world
    c = np.array([1.0, 2.0, 3.0])
    cam_from_world = Pose(R_wc.T, -R_wc.T @ c)
    return cam_from_world, R_wc, c


def test_pose_msg_is_camera_in_map():
    pose, R_wc, c = _world_from_cam_pose()
    msg = conv.pose_to_msg(pose)
    np.testing.assert_allclose([msg.position.x, msg.position.y, msg.position.z], c, atol=1e-12)
    q = Pose.from_qt([msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z], [0, 0, 0])
    np.testing.assert_allclose(q.R, R_wc, atol=1e-12)
    back = conv.pose_from_ros(msg)
    np.testing.assert_allclose(back.matrix, pose.matrix, atol=1e-12)


def test_pose_roundtrip_random_and_stamped_messages():
    from builtin_interfaces.msg import Time

    for _ in range(20):
        q = RNG.normal(size=4)
        pose = Pose.from_qt(q, RNG.normal(size=3))
        back = conv.pose_from_ros(conv.pose_to_msg(pose))
        np.testing.assert_allclose(back.matrix, pose.matrix, atol=1e-9)
    stamp = Time(sec=12, nanosec=34)
    ps = conv.pose_stamped_msg(pose, "map", stamp)
    assert ps.header.frame_id == "map" and ps.header.stamp == stamp
    cov = np.diag(np.arange(1.0, 7.0))
    pc = conv.pose_with_covariance_msg(pose, cov, "map", stamp)
    np.testing.assert_allclose(np.array(pc.pose.covariance).reshape(6, 6), cov)
    for bad in (None, np.full((6, 6), np.nan), np.eye(3)):   # no certainty is made up
        with pytest.raises(ValueError, match="finite 6x6"):
            conv.pose_with_covariance_msg(pose, bad, "map", stamp)
    tf = conv.transform_msg(pose, "map", "camera", stamp)
    np.testing.assert_allclose([tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z],
                               pose.center, atol=1e-9)
    assert tf.child_frame_id == "camera"


def test_invalid_quaternion_refused():
    pose, _, _ = _world_from_cam_pose()
    msg = conv.pose_to_msg(pose)
    msg.orientation.x = msg.orientation.y = msg.orientation.z = msg.orientation.w = 0.0
    with pytest.raises(ConversionError):
        conv.pose_from_ros(msg)


def test_rosbags_messages_decode_like_rclpy_ones():
    """The bag loader decodes rosbags messages with the same functions (duck typing)."""
    from rclpy.serialization import serialize_message

    from semcond_core.datasets.bag import image_to_bgr8, typestore

    arr = _img(3)
    raw = serialize_message(conv.numpy_to_image_msg(arr, encoding="rgb8", stamp_ns=5))
    msg = typestore().deserialize_cdr(raw, "sensor_msgs/msg/Image")
    np.testing.assert_array_equal(image_to_bgr8(msg), arr[..., ::-1])
