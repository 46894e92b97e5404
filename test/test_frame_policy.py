"""Hostile frames and camera_info on the ROS-free parts: processing-size policy (shrink + exact intrinsics),
the hard pixel bound (refused before any allocation), compressed-image headers, CameraInfo checks
against the image, and the per-key log throttle. The end-to-end cases through DDS are in
test_hostile_inputs.py."""
from __future__ import annotations

import tracemalloc
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from semcond_core import frame_policy as fp
from semcond_core.camera_check import CameraCheckConfig, CameraSelector, camera_for_image, check_intrinsics
from semcond_core.datasets.bag import MAX_PIXELS, ConversionError, compressed_to_bgr8
from semcond_core.image_header import compressed_image_size, jpeg_size, png_size
from semcond_core.log_throttle import KeyedThrottle, message_kind
from semcond_core.types import Camera


def _msg(arr: np.ndarray, encoding: str, pad: int = 0):
    h, w = arr.shape[:2]
    row = arr.reshape(h, -1).view(np.uint8)
    data = np.zeros((h, row.shape[1] + pad), np.uint8)
    data[:, :row.shape[1]] = row
    return SimpleNamespace(encoding=encoding, width=w, height=h, step=data.shape[1], data=data.tobytes(),
                           is_bigendian=0)


def test_processing_size_and_side():
    assert fp.processing_size(8000, 6000, 640) == (640, 480)
    assert fp.processing_size(4000, 3000, 320) == (320, 240)
    assert fp.processing_size(3000, 4000, 320) == (240, 320)
    assert fp.processing_size(320, 240, 640) == (320, 240)   # never enlarged
    assert fp.processing_size(1000, 3, 100) == (100, 1)      # never zero
    assert fp.processing_size(5000, 5000, 0) == (5000, 5000)  # 0 = no limit
    cams = [Camera("PINHOLE", 640, 480, (500, 500, 319.5, 239.5)), Camera("PINHOLE", 480, 720, (5, 5, 1, 1))]
    assert fp.processing_side(cams) == 720
    assert fp.processing_side(cams, max_image_side=1024) == 1024
    assert fp.processing_side([]) == 0


@pytest.mark.parametrize("size", [(3200, 2400), (3207, 2405), (1000, 750), (700, 500)])
def test_shrink_keeps_geometry_exact(size):
    """A bright dot at a known sub-pixel position lands where the shrunk frame's camera projects it —
    for exact block factors, sizes that are not multiples of the factor (edge crop) and small reductions.
    (Without the half-pixel term of the scaling, the dot would be ~0.45 px off.)"""
    W, H = size
    cam = Camera("PINHOLE", W, H, (0.81 * W, 0.82 * W, W / 2 + 1.3, H / 2 - 1.3))
    point = np.array([[0.31, -0.17, 2.0]])
    u, v = cam.project(point)[0]
    yy, xx = np.mgrid[0:H, 0:W]
    sigma = 4.0 * W / 320
    img = np.clip(255 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2)), 0, 255).astype(np.uint8)
    frame = fp.prepare(img, "mono", 320)
    assert max(frame.size) == 320 and frame.original_size == (W, H) and frame.resized
    small = frame.camera(cam)
    assert (small.width, small.height) == frame.size
    w = frame.image.astype(np.float64)
    cy, cx = (np.indices(w.shape) * w).reshape(2, -1).sum(1) / w.sum()
    np.testing.assert_allclose([cx, cy], small.project(point)[0], atol=0.05)
    # and the same through a padded bgr8 message (a strided view of the buffer)
    bgr = np.repeat(img[..., None], 3, axis=2)
    frame2 = fp.prepare_image_message(_msg(bgr, "bgr8", pad=5), 320, fallback=None)
    np.testing.assert_array_equal(frame2.image[..., 1], frame.image)
    assert frame2.camera(cam) == small


@pytest.mark.parametrize("encoding", ["mono8", "bgr8", "rgb8", "bgra8", "rgba8", "mono16"])
def test_huge_frames_shrunk_per_encoding(encoding):
    """4000×3000 (12 MP) of every layout comes out at the processing size, in BGR/grey uint8."""
    rng = np.random.default_rng(1)
    ch = {"mono8": 1, "mono16": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}[encoding]
    dtype = np.uint16 if encoding == "mono16" else np.uint8
    small = rng.integers(0, 255, (30, 40, ch), dtype=np.uint8)
    big = np.repeat(np.repeat(small, 100, axis=0), 100, axis=1).astype(dtype) * (257 if dtype == np.uint16 else 1)
    frame = fp.prepare_image_message(_msg(big.squeeze(), encoding), 40, fallback=None)
    assert frame.original_size == (4000, 3000) and frame.size == (40, 30)
    expect = {"mono8": small[..., 0], "mono16": small[..., 0], "bgr8": small, "rgb8": small[..., ::-1],
              "bgra8": small[..., :3], "rgba8": small[..., 2::-1]}[encoding]
    np.testing.assert_array_equal(frame.image, expect)


def test_frame_above_the_hard_bound_refused_before_allocation():
    """A message declaring more than MAX_PIXELS is refused from its header fields, before anything is
    allocated for its pixels (here its data is even empty, so a data-length check would say otherwise)."""
    w, h = 8000, MAX_PIXELS // 8000 + 1
    msg = SimpleNamespace(encoding="bgr8", width=w, height=h, step=3 * w, data=b"", is_bigendian=0)
    tracemalloc.start()
    with pytest.raises(ConversionError) as err:
        fp.prepare_image_message(msg, 640, fallback=None)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert err.value.reason == "too_large" and "MP" in str(err.value)
    assert peak < 1 << 20
    # the same bound for encodings handled by a fallback converter, which is then never called
    with pytest.raises(ConversionError, match="MP"):
        fp.prepare_image_message(SimpleNamespace(encoding="yuv422", width=w, height=h, step=2 * w, data=b""),
                                 640, fallback=lambda m: pytest.fail("converter called for a huge frame"))


def test_compressed_headers_and_decompression_bomb():
    img = np.random.default_rng(2).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    for ext in (".png", ".jpg"):
        ok, buf = cv2.imencode(ext, img)
        assert compressed_image_size(buf) == (53, 37)
    assert png_size(b"GIF89a" + b"\0" * 30) is None and jpeg_size(b"\xff\xd8\xff\xe0\x00") is None
    # a PNG header declaring 20000×20000 (400 MP) with no pixel data: refused without decoding
    ok, buf = cv2.imencode(".png", img)
    bomb = bytearray(buf.tobytes())
    bomb[16:24] = (20000).to_bytes(4, "big") * 2
    with pytest.raises(ConversionError, match="20000x20000") as err:
        compressed_to_bgr8(SimpleNamespace(format="png", data=bytes(bomb)))
    assert err.value.reason == "too_large"


def _camera(w=640, h=480, f=525.0, cx=None, cy=None) -> Camera:
    return Camera("PINHOLE", w, h, (f, f, (w - 1) / 2 if cx is None else cx, (h - 1) / 2 if cy is None else cy))


def test_check_intrinsics():
    check_intrinsics(_camera())
    wrong_k = _camera(640, 480, 1050.0, 639.5, 479.5)  # the K of a 1280×960 camera declared as 640×480
    with pytest.raises(ConversionError) as err:
        check_intrinsics(wrong_k)
    assert err.value.reason == "principal_point"
    check_intrinsics(wrong_k, CameraCheckConfig(max_principal_offset=0.5))  # "anywhere inside" allows it
    with pytest.raises(ConversionError) as err:
        check_intrinsics(Camera("PINHOLE", 640, 480, (2000.0, 100.0, 319.5, 239.5)))
    assert err.value.reason == "focal"


def test_camera_for_image_scales_exactly_or_refuses_the_aspect():
    cam = _camera()
    assert camera_for_image(cam, 640, 480) is cam
    half = camera_for_image(cam, 320, 240)
    np.testing.assert_allclose(half.params, (262.5, 262.5, 159.5, 119.5))
    with pytest.raises(ConversionError) as err:
        camera_for_image(_camera(640, 640), 640, 480)
    assert err.value.reason == "camera_info_size"


def test_camera_selector_blames_the_camera_info_not_the_images():
    map_cam = _camera()
    sel = CameraSelector(map_cam)
    # nothing received: the map's camera
    choice = sel.select(640, 480)
    assert choice.camera == map_cam and choice.source == "map" and choice.refused is None
    # another aspect ratio and nothing good before it: this camera is not described by anything we can
    # trust (it may not be the map's camera), so its frames are refused, at every image until a good one
    sel.offer(_camera(640, 640))
    for _ in range(2):
        with pytest.raises(ConversionError) as err:
            sel.select(640, 480)
        assert err.value.reason == "camera_info_refused" and "camera_info_size" in str(err.value)
    # a good one (other focal) becomes current when an image fits it, and stays in use
    mine = _camera(f=600.0)
    sel.offer(mine)
    assert sel.select(640, 480).camera == mine and sel.current == mine
    sel.offer(_camera(640, 640))
    choice = sel.select(640, 480)
    assert choice.camera == mine and choice.source == "camera_info" and choice.refused.reason == "camera_info_size"
    assert "camera_info refused (camera_info_size)" in choice.note
    assert sel.select(640, 480).refused is None  # counted once, not at every image
    # a resized image scales the current camera exactly
    assert sel.select(320, 240).camera == mine.scaled(0.5, 0.5)
    # an image that nothing fits is the image's fault
    with pytest.raises(ConversionError) as err:
        sel.select(640, 100)
    assert err.value.reason == "size_mismatch"
    # inconsistent intrinsics are refused when offered; frames say so until a good one comes
    with pytest.raises(ConversionError):
        sel.offer(_camera(640, 480, 1050.0, 639.5, 479.5))
    assert sel.current == mine
    choice = sel.select(640, 480)
    assert choice.camera == mine and choice.refused is None
    assert choice.note == "latest camera_info refused (principal_point), using the last good camera_info"
    sel.offer(mine)
    assert sel.select(640, 480).note == ""
    # the same wrong K on a fresh node (nothing good yet): refused, never the map's camera instead
    fresh = CameraSelector(map_cam)
    with pytest.raises(ConversionError):
        fresh.offer(_camera(640, 480, 1050.0, 639.5, 479.5))
    with pytest.raises(ConversionError) as err:
        fresh.select(640, 480)
    assert err.value.reason == "camera_info_refused" and "principal_point" in str(err.value)


def test_wrong_k_would_give_a_wrong_pose():
    """Why the principal-point check matters: the issue's wrong K (a 1280×960 camera's K declared at
    640×480) projects the same scene points more than 100 px away from the true K."""
    pts = np.random.default_rng(3).uniform([-1, -1, 2], [1, 1, 4], (50, 3))
    true_k, wrong_k = _camera(), _camera(640, 480, 1050.0, 639.5, 479.5)
    d = np.linalg.norm(true_k.project(pts) - wrong_k.project(pts), axis=1)
    assert np.median(d) > 100


def test_keyed_throttle_logs_every_key_once_then_rate_limits():
    now = [0.0]
    th = KeyedThrottle(5.0, clock=lambda: now[0])
    keys = [("image", r) for r in ("step", "encoding", "too_large")] + [("camera_info", "distortion_model")]
    assert [th.allow(k) for k in keys] == [0, 0, 0, 0]        # each kind at least once
    assert [th.allow(k) for k in keys] == [None] * 4          # then throttled per key
    assert th.allow(keys[0]) is None
    now[0] = 5.0
    assert th.allow(keys[0]) == 2 and th.allow(keys[1]) == 1  # with the count suppressed meanwhile
    assert KeyedThrottle.suffix(2) == " (2 more like this since the last report)" and KeyedThrottle.suffix(0) == ""
    small = KeyedThrottle(5.0, clock=lambda: now[0], max_keys=2)
    for k in range(10):
        assert small.allow(k) == 0
    assert len(small._last) == 2


def test_message_kind_separates_kinds_not_sizes():
    assert message_kind("bgr8 image 640x480: data has 12 bytes") == message_kind("bgr8 image 20x1: data has 7 bytes")
    assert message_kind("unsupported image encoding 'foo'") != message_kind("unsupported image encoding 'yuv422'")
    assert len(message_kind("x" * 500)) == 80


@pytest.mark.parametrize("size", [(3200, 2400), (3205, 2403), (900, 700)])
def test_large_jpeg_decoded_reduced_with_exact_intrinsics(size):
    """A JPEG several times the processing side is decoded at 1/8, 1/4 or 1/2 (scaled DCT), cropped to
    whole blocks, shrunk: the dot still lands where the resulting camera projects it."""
    W, H = size
    cam = Camera("PINHOLE", W, H, (0.8 * W, 0.8 * W, W / 2 - 2.7, H / 2 + 3.1))
    point = np.array([[-0.21, 0.13, 2.0]])
    u, v = cam.project(point)[0]
    yy, xx = np.mgrid[0:H, 0:W]
    sigma = 4.0 * W / 320
    img = np.clip(255 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2)), 0, 255).astype(np.uint8)
    ok, jpg = cv2.imencode(".jpg", np.repeat(img[..., None], 3, axis=2), [cv2.IMWRITE_JPEG_QUALITY, 98])
    frame = fp.prepare_compressed(SimpleNamespace(format="jpeg", data=jpg.tobytes()), 320)
    assert frame.original_size == (W, H) and max(frame.size) == 320
    assert frame.used_size is not None  # the reduced decode was used
    small = frame.camera(cam)
    w = frame.image[..., 1].astype(np.float64)
    cy, cx = (np.indices(w.shape) * w).reshape(2, -1).sum(1) / w.sum()
    np.testing.assert_allclose([cx, cy], small.project(point)[0], atol=0.1)
