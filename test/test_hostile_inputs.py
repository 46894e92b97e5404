"""Hostile inputs through the real node (subprocess, rclpy on loopback DDS) and the real CLI: the
regression suite of issue #15.

* CameraInfo checked against the images: the wrong-K case (a 1280×960 camera's K declared at 640×480
  scale) and another aspect ratio are refused and counted as camera_info problems, never blamed on the
  images, and no pose is computed with them.
* Frames: a 12 MP frame is shrunk to the map's processing size with the intrinsics scaled exactly
  (localized); a frame above the hard bound is refused from its header fields.
* Logging: every malformed kind is logged at least once (throttled per input and reason).
* Maps: every corrupt map of the issue is exit 2 with one line naming the problem, never a
  traceback — through the node and through `semcond localize`; an unexpected exception at start-up is
  one line plus the debug hint, and the traceback appears only with ``--log-level debug``.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID, NodeIO  # noqa: E402

from semcond_core.evaluation import pose_error  # noqa: E402
from semcond_core.types import Camera  # noqa: E402
from semcond_ros import conversions as conv  # noqa: E402
from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

T0 = 1_760_000_000 * 1_000_000_000
_count = iter(range(1, 10**9))


def stamp() -> int:
    return T0 + next(_count) * 50_000_000


@pytest.fixture(scope="module")
def map_dir():
    return ros_utils.map_dir()


@pytest.fixture(scope="module")
def test_frames():
    return [(f, f.load_image()) for f in ros_utils.scene("test")]


@pytest.fixture(scope="module")
def io(map_dir):
    client = RosClient("test_hostile_client", domain_id=DOMAIN_ID)
    proc = LocalizerProcess(map_dir, params={"qos": "reliable", "compressed_topic": "image/compressed",
                                             "num_threads": 2, "gate": False}, domain_id=DOMAIN_ID).start()
    io = NodeIO(client, proc, compressed="image/compressed")
    try:
        io.wait_ready()
        yield io
    finally:
        code = proc.stop()
        text = proc.log_text()
        client.close()
        assert code == 0, text[-3000:]
        assert "Traceback" not in text, text[-3000:]


def _values(io: NodeIO, ns: int) -> dict:
    return {kv.key: kv.value for kv in io.status[ns].values}


def _diag_count(d: dict, key: str) -> int:
    return int(d.get(key, 0))


def _answer(io: NodeIO, image, info, ns: int | None = None) -> int:
    ns = ns or stamp()
    if info is not None:
        io.pub_info.publish(info)
    io.pub_image.publish(conv.numpy_to_image_msg(image, stamp_ns=ns, frame_id="camera_optical"))
    assert io.wait_answer(ns, 120), io.proc.log_tail()
    return ns


def _wait_count(io: NodeIO, key: str, at_least: int) -> dict:
    d = io.wait_diag(lambda d: _diag_count(d, key) >= at_least, timeout=30)
    assert d is not None, (key, at_least, io.last_diag())
    return d


def _info(camera: Camera, ns: int):
    return conv.camera_to_info_msg(camera, ns, "camera_optical")


def test_wrong_k_is_refused_counted_and_never_used(io, test_frames):
    """The issue's case 3 at this map's scale: CameraInfo declaring the image size but carrying the K of
    a camera with twice the resolution (principal point at the image corner). Before, the next frame
    came back localized metres off; now the CameraInfo is refused (principal_point) and, no good
    CameraInfo having come before it, the frame is refused (camera_info_refused) and counted — neither
    the wrong K nor the map's camera (which may not be this camera's) is used. (First test of the
    module: the node has seen no CameraInfo yet.)"""
    frame, image = test_frames[0]
    cam = frame.camera
    d0 = io.wait_diag(lambda d: True, timeout=10)
    n0, ci0 = _diag_count(d0, "malformed_principal_point"), _diag_count(d0, "camera_info_malformed")
    wrong = Camera("PINHOLE", cam.width, cam.height, (2 * cam.params[0], 2 * cam.params[1],
                                                      2 * cam.params[2] + 0.5, 2 * cam.params[3] + 0.5))
    io.pub_info.publish(_info(wrong, stamp()))
    d = _wait_count(io, "malformed_principal_point", n0 + 1)  # refused on arrival, counted
    assert _diag_count(d, "camera_info_malformed") >= ci0 + 1
    ns = _answer(io, image, None)
    assert _values(io, ns)["localized"] == "false", io.status[ns].message
    assert "camera_info was refused (principal_point)" in io.status[ns].message
    _wait_count(io, "malformed_camera_info_refused", 1)
    assert not io.client.wait_for(lambda: ns in io.poses, 2)  # nothing published
    assert "principal point" in io.proc.log_text()
    # a good CameraInfo restores localization
    ns = _answer(io, image, _info(cam, stamp()))
    assert _values(io, ns)["localized"] == "true", io.status[ns].message
    assert io.client.wait_for(lambda: ns in io.poses, 10)
    t, r = pose_error(conv.pose_from_ros(io.poses[ns].pose), frame.cam_from_world)
    assert t < 0.05 and r < 1.0, (t, r)


def test_camera_info_of_another_aspect_ratio_is_blamed_not_the_images(io, test_frames):
    """The issue's case 4: a CameraInfo with another aspect ratio than the images. It is refused as
    camera_info_size (once), the last good camera stays in use, no image is dropped. (Runs after the
    wrong-K test, which ended with a good CameraInfo.)"""
    frame, image = test_frames[1]
    cam = frame.camera
    d0 = io.wait_diag(lambda d: True, timeout=10)
    sz0, mm0 = _diag_count(d0, "malformed_camera_info_size"), _diag_count(d0, "malformed_size_mismatch")
    square = Camera("PINHOLE", cam.width, cam.width, (cam.params[0], cam.params[1], cam.params[2],
                                                      (cam.width - 1) / 2))
    answered = []
    for _ in range(2):
        ns = stamp()
        answered.append(_answer(io, image, _info(square, ns), ns))
    d = _wait_count(io, "malformed_camera_info_size", sz0 + 2)
    assert _diag_count(d, "malformed_size_mismatch") == mm0
    for ns in answered:
        assert _values(io, ns)["localized"] == "true", io.status[ns].message
        assert "camera_info refused (camera_info_size)" in io.status[ns].message
    assert "refusing malformed camera_info (camera_info_size)" in io.proc.log_text()


def test_12mp_frame_is_shrunk_to_the_map_size_with_exact_intrinsics(io, test_frames):
    """A 4000×3000 mono8 frame (12.5× the map's 320×240) with its CameraInfo at full resolution: shrunk
    to 320×240 before extraction, K scaled exactly, localized like the map-sized frame."""
    import cv2

    frame, image = test_frames[2]
    cam = frame.camera
    big = cv2.resize(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (4000, 3000), interpolation=cv2.INTER_CUBIC)
    big_cam = cam.scaled(4000 / cam.width, 3000 / cam.height)
    ns = stamp()
    ns = _answer(io, big, _info(big_cam, ns), ns)
    assert _values(io, ns)["localized"] == "true", io.status[ns].message
    assert io.client.wait_for(lambda: ns in io.poses, 10)
    t, r = pose_error(conv.pose_from_ros(io.poses[ns].pose), frame.cam_from_world)
    assert t < 0.05 and r < 1.0, (t, r)
    # and the map-sized frame after it (CameraInfo at its own size again) is fine too
    ns2 = stamp()
    ns2 = _answer(io, image, _info(cam, ns2), ns2)
    assert _values(io, ns2)["localized"] == "true"


def _raw_image(data: bytes, enc: str, w: int, h: int, step: int):
    from sensor_msgs.msg import Image

    m = Image(height=h, width=w, encoding=enc, step=step, data=data)
    ns = stamp()
    m.header.stamp.sec, m.header.stamp.nanosec = conv.ns_to_stamp_fields(ns)
    return m


def test_every_malformed_kind_is_counted_and_logged(io, test_frames):
    """One message of each kind, in a burst-like sequence: each is counted under its reason and logged at
    least once (the throttle is per input and reason), the node keeps answering."""
    import cv2
    from sensor_msgs.msg import CameraInfo, CompressedImage

    frame, image = test_frames[3]
    h, w = image.shape[:2]
    good = image.tobytes()
    ok, png = cv2.imencode(".png", image)
    ok, jpg = cv2.imencode(".jpg", image)
    bomb = bytearray(png.tobytes())
    bomb[16:24] = (20000).to_bytes(4, "big") * 2
    nan_k = conv.camera_to_info_msg(frame.camera)
    nan_k.k = [float("nan")] * 9
    fisheye = conv.camera_to_info_msg(frame.camera)
    fisheye.distortion_model, fisheye.d = "equidistant", [0.1, 0.2, 0.0, 0.0]
    uncalibrated = conv.camera_to_info_msg(frame.camera)
    uncalibrated.k = [0.0] * 9
    skewed = conv.camera_to_info_msg(Camera("PINHOLE", w, h, (5000.0, 100.0, (w - 1) / 2, (h - 1) / 2)))
    sends = {
        ("image", "step"): (io.pub_image, _raw_image(good, "bgr8", w, h, w * 3 - 1)),
        ("image", "data_length"): (io.pub_image, _raw_image(good[:-7], "bgr8", w, h, w * 3)),
        ("image", "empty"): (io.pub_image, _raw_image(b"", "bgr8", 0, 0, 0)),
        ("image", "too_large"): (io.pub_image, _raw_image(b"", "mono8", 8000, 7000, 8000)),  # 56 MP, no data
        ("image", "encoding"): (io.pub_image, _raw_image(good, "foo", w, h, w * 3)),
        ("image", "encoding", "yuv422"): (io.pub_image, _raw_image(good, "yuv422", w, h, w * 2)),
        ("compressed image", "decode"): (io.pub_compressed, CompressedImage(format="jpeg", data=b"\xff\xd8\xff x")),
        ("compressed image", "too_large"): (io.pub_compressed, CompressedImage(format="png", data=bytes(bomb))),
        ("compressed image", "truncated"): (io.pub_compressed,
                                            CompressedImage(format="jpeg", data=jpg.tobytes()[: jpg.size * 4 // 5])),
        ("camera_info", "distortion_model"): (io.pub_info, fisheye),
        ("camera_info", "camera_info"): (io.pub_info, nan_k),
        ("camera_info", "uncalibrated"): (io.pub_info, uncalibrated),
        ("camera_info", "empty"): (io.pub_info, CameraInfo(width=0, height=0)),
        ("camera_info", "focal"): (io.pub_info, skewed),
    }
    d0 = io.wait_diag(lambda d: True, timeout=10)
    n0 = int(d0["malformed"])
    for k, (pub, m) in enumerate(sends.values(), start=1):
        pub.publish(m)
        assert io.wait_diag(lambda d: int(d["malformed"]) >= n0 + k, timeout=30) is not None, (k, io.last_diag())
    d = io.last_diag()
    for _, reason, *_ in sends:
        assert _diag_count(d, f"malformed_{reason}") >= 1, (reason, d)
    text = io.proc.log_text()
    for what, reason, *_ in sends:
        assert f"malformed {what} ({reason})" in text, (what, reason)
    # kinds that share a reason are told apart too (the issue: 'foo', yuv422 and equidistant were never logged)
    for kind in ("'foo'", "'yuv422'", "'equidistant'"):
        assert kind in text, kind
    ns = _answer(io, image, conv.camera_to_info_msg(frame.camera))
    assert _values(io, ns)["localized"] == "true"


# --------------------------------------------------------------------------------------- corrupt maps

def _garbage(p: Path) -> None:
    p.write_bytes(np.random.default_rng(0).integers(0, 256, p.stat().st_size, dtype=np.uint8).tobytes())


def _edit_yaml(d: Path, edit) -> None:
    import yaml

    meta = yaml.safe_load((d / "map.yaml").read_text())
    edit(meta)
    (d / "map.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))


CORRUPT = {
    # name: (damage(map copy) → path to pass, expected text in the one line)
    "points3D.bin same-size garbage": (lambda d: (_garbage(d / "sfm" / "points3D.bin"), d)[1],
                                       "points3D.bin does not match the SHA-256"),
    "database.db random bytes": (lambda d: (_garbage(d / "database.db"), d)[1], "database.db is not an SQLite"),
    "map.yaml with a Latin-1 byte": (lambda d: (open(d / "map.yaml", "ab").write(b"# \xe9\n"), d)[1],
                                     "map.yaml is not UTF-8 text"),
    "map.yaml binary garbage": (lambda d: (_garbage(d / "map.yaml"), d)[1], "map.yaml is not UTF-8 text"),
    "map path is a file": (lambda d: d / "map.yaml", "is a file, not a map directory"),
    "map without content hashes": (lambda d: (_edit_yaml(d, lambda m: m.pop("files")), d)[1],
                                   "built by an older semcond"),
    "settings of the wrong type": (
        lambda d: (_edit_yaml(d, lambda m: m["settings"].__setitem__("max_keypoints", "many")), d)[1],
        "settings.max_keypoints is 'many', expected int"),
}

#: a broken install (a module that fails to import), for the last-resort handlers of both entry points
BROKEN = "import sys; sys.modules['semcond_core.localization'] = None; "


def _one_error_line(stderr: str, prefix: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith(prefix), stderr
    return lines[0]


@pytest.mark.parametrize("case", list(CORRUPT))
def test_corrupt_map_node_exits_2_with_one_line(case, map_dir, tmp_path):
    d = tmp_path / "map"
    shutil.copytree(map_dir, d)
    target = CORRUPT[case][0](d)
    out = subprocess.run([sys.executable, "-m", "semcond_ros.localizer_node", "--ros-args", "-p", f"map:={target}"],
                         capture_output=True, text=True, timeout=120, env=ros_utils.ros_env())
    assert out.returncode == 2, out.stderr
    line = _one_error_line(out.stderr, "localizer: error:")
    assert CORRUPT[case][1] in line and "Traceback" not in out.stdout + out.stderr


@pytest.mark.parametrize("debug", [False, True])
def test_unexpected_error_is_one_line_with_the_debug_hint(debug, map_dir):
    """The node's last-resort handler on a real unexpected exception (an import failing as in a broken
    install): one error line with the hint, exit 2; the traceback only with --log-level debug."""
    argv = ["--ros-args", "-p", f"map:={map_dir}"] + (["--log-level", "debug"] if debug else [])
    out = subprocess.run([sys.executable, "-c", BROKEN + "from semcond_ros.localizer_node import main; "
                          "sys.exit(main(sys.argv))", *argv], capture_output=True, text=True, timeout=120,
                         env=ros_utils.ros_env())
    assert out.returncode == 2, out.stderr
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("localizer: error:")]
    assert len(errors) == 1 and "unexpected ModuleNotFoundError" in errors[0], out.stderr[-2000:]
    assert "--ros-args --log-level debug" in errors[0]
    assert ("Traceback" in out.stderr) == debug
    if not debug:
        _one_error_line(out.stderr, "localizer: error:")


@pytest.mark.parametrize("case", ["points3D.bin same-size garbage", "database.db random bytes",
                                  "map.yaml with a Latin-1 byte", "map path is a file", "settings of the wrong type"])
def test_corrupt_map_cli_exits_2_with_one_line(case, map_dir, tmp_path):
    d = tmp_path / "map"
    shutil.copytree(map_dir, d)
    target = CORRUPT[case][0](d)
    out = subprocess.run([sys.executable, "-m", "semcond_core.cli", "localize", str(target), "synthetic:x",
                          "--results", str(tmp_path / "r.txt")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    line = _one_error_line(out.stderr, "semcond: error:")
    assert CORRUPT[case][1] in line


@pytest.mark.parametrize("verbose", [False, True])
def test_cli_unexpected_error_is_one_line_with_the_hint(verbose, map_dir, tmp_path):
    argv = (["-v"] if verbose else []) + ["localize", str(map_dir), "synthetic:x", "--results", str(tmp_path / "r")]
    out = subprocess.run([sys.executable, "-c", BROKEN + "from semcond_core.cli import main; sys.exit(main(sys.argv[1:]))",
                          *argv], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("semcond: error:")]
    assert len(errors) == 1 and "unexpected ModuleNotFoundError" in errors[0], out.stderr
    assert ("Traceback" in out.stderr) == verbose
    if not verbose:
        assert "semcond -v" in errors[0] and len(out.stderr.strip().splitlines()) == 1
