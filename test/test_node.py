"""The localizer node as a real ROS 2 process: poses, robustness, services, signals, memory under load.

The node runs as a subprocess (``python -m semcond_ros.localizer_node``) on this test run's own ROS
domain with loopback DDS; the test talks to it through rclpy in this process. The map is a small
synthetic one (conditioned features without reasoning, 1024 keypoints), built once and cached.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID, NodeIO  # noqa: E402

from semcond_core.evaluation import pose_error  # noqa: E402
from semcond_ros import conversions as conv  # noqa: E402
from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

T0 = 1_750_000_000 * 1_000_000_000


@pytest.fixture(scope="module")
def map_dir():
    return ros_utils.map_dir()


@pytest.fixture(scope="module")
def test_frames():
    return [(f, f.load_image()) for f in ros_utils.scene("test")]


@pytest.fixture(scope="module")
def client():
    c = RosClient("test_node_client", domain_id=DOMAIN_ID)
    yield c
    c.close()


@pytest.fixture(scope="module")
def io(map_dir, client):
    proc = LocalizerProcess(map_dir, params={"qos": "reliable", "compressed_topic": "image/compressed",
                                             "num_threads": 2, "gate": False},  # frames are not a trajectory
                            domain_id=DOMAIN_ID).start()
    io = NodeIO(client, proc, compressed="image/compressed")
    try:
        io.wait_ready()
        yield io
    finally:
        proc.stop()


class Stamps:
    """Unique, increasing stamps across the module."""

    def __init__(self) -> None:
        self.i = 0

    def __call__(self) -> int:
        self.i += 1
        return T0 + self.i * 50_000_000


stamp = Stamps()


def _localize(io: NodeIO, frame, image, timeout: float = 120.0):
    ns = stamp()
    io.send(image, frame.camera, ns)
    assert io.wait_answer(ns, timeout), f"no answer from the node:\n{io.proc.log_tail()}"
    return ns


def test_dds_env_defaults_and_user_settings():
    import xml.etree.ElementTree as ET

    from semcond_ros.dds import SHM_SEGMENT_BYTES, dds_env

    env = dds_env({"PATH": "/bin"}, domain_id=42)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "42"
    root = ET.parse(env["FASTDDS_DEFAULT_PROFILES_FILE"]).getroot()
    ns = {"d": "http://www.eprosima.com"}
    kinds = {t.find("d:type", ns).text: t for t in root.iterfind(".//d:transport_descriptor", ns)}
    assert set(kinds) == {"SHM", "UDPv4"}
    assert int(kinds["SHM"].find("d:segment_size", ns).text) == SHM_SEGMENT_BYTES == 16 * 2**20
    assert [a.text for a in kinds["UDPv4"].iterfind(".//d:address", ns)] == ["127.0.0.1"]
    assert root.find(".//d:useBuiltinTransports", ns).text == "false"
    # the user's own choices win
    mine = dds_env({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_DEFAULT_PROFILES_FILE": "/etc/my.xml"})
    assert mine["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET" and mine["FASTDDS_DEFAULT_PROFILES_FILE"] == "/etc/my.xml"
    assert "FASTDDS_DEFAULT_PROFILES_FILE" not in dds_env({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"})
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in env  # kilted warns on stderr about the old name
    assert dds_env({"ROS_DISTRO": "humble"})["FASTRTPS_DEFAULT_PROFILES_FILE"] == env["FASTDDS_DEFAULT_PROFILES_FILE"]


def test_help_exits_0_without_ros():
    out = subprocess.run([sys.executable, "-m", "semcond_ros.localizer_node", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0
    for p in ("map", "image_topic", "qos", "max_rate_hz", "compressed_topic", "relocalize"):
        assert p in out.stdout


@pytest.mark.parametrize("case", ["missing", "corrupt", "none"])
def test_bad_map_exits_2_with_one_line(case, tmp_path):
    args = [sys.executable, "-m", "semcond_ros.localizer_node", "--ros-args"]
    if case == "missing":
        target = tmp_path / "no_such_map"
        args += ["-p", f"map:={target}"]
    elif case == "corrupt":
        target = tmp_path / "corrupt_map"
        target.mkdir()
        (target / "map.yaml").write_text("format: [this is: not, a map\n")
        args += ["-p", f"map:={target}"]
    else:
        target = "map:="
    out = subprocess.run(args, capture_output=True, text=True, timeout=120, env=ros_utils.ros_env())
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("localizer: error:")
    assert str(target.name if case != "none" else "map:=") in lines[0]


@pytest.mark.parametrize("params", [["-p", "max_keypoints:=many"], ["-p", "qos:=fast"], ["-p"],
                                    ["-p", "semantic_precision:=half"]])
def test_bad_parameters_exit_2(params, map_dir):
    args = [sys.executable, "-m", "semcond_ros.localizer_node", "--ros-args", "-p", f"map:={map_dir}", *params]
    out = subprocess.run(args, capture_output=True, text=True, timeout=120, env=ros_utils.ros_env())
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("localizer: error:")


def test_sigterm_during_startup_exits_0(map_dir):
    """A signal while the map loads stops the node cleanly too."""
    proc = LocalizerProcess(map_dir, domain_id=DOMAIN_ID).start()
    try:
        def handler_installed() -> bool:  # SigCgt bit of SIGTERM: our handler is in place
            with open(f"/proc/{proc.pid}/status") as f:
                caught = next(int(ln.split()[1], 16) for ln in f if ln.startswith("SigCgt:"))
            return bool(caught >> (signal.SIGTERM - 1) & 1)

        deadline = time.monotonic() + 60
        while not handler_installed() and proc.alive and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
    finally:
        code = proc.stop(sig=signal.SIGTERM, timeout=60)
    assert code == 0, proc.log_tail()


def test_poses_near_ground_truth_with_stamps_and_frame(io, test_frames):
    errors = []
    for frame, image in test_frames:
        ns = _localize(io, frame, image)
        st = io.status[ns]
        vals = {kv.key: kv.value for kv in st.values}
        if vals["localized"] != "true":
            errors.append((np.inf, np.inf))
            assert ns not in io.poses  # nothing published when not localized
            continue
        assert io.client.wait_for(lambda: ns in io.poses and ns in io.poses_cov, 10)
        msg = io.poses[ns]
        assert msg.header.frame_id == "map"
        assert conv.stamp_to_ns(msg.header.stamp) == ns
        cov_msg = io.poses_cov[ns]
        assert cov_msg.header.frame_id == "map"
        cov = np.array(cov_msg.pose.covariance).reshape(6, 6)
        assert np.allclose(cov, cov.T) and np.all(np.diag(cov) > 0)
        est = conv.pose_from_ros(msg.pose)
        np.testing.assert_allclose(conv.pose_from_ros(cov_msg.pose.pose).matrix, est.matrix, atol=1e-9)
        errors.append(pose_error(est, frame.cam_from_world))
    errors = np.array(errors)
    good = (errors[:, 0] < 0.10) & (errors[:, 1] < 2.0)
    assert good.sum() >= len(errors) - 1, errors
    assert np.median(errors[:, 0]) < 0.05, errors


def test_compressed_input(io, test_frames):
    import cv2

    frame, image = test_frames[0]
    from sensor_msgs.msg import CompressedImage

    ns = stamp()
    ok, png = cv2.imencode(".png", image)
    msg = CompressedImage(format="png", data=png.tobytes())
    msg.header.stamp.sec, msg.header.stamp.nanosec = conv.ns_to_stamp_fields(ns)
    msg.header.frame_id = "camera_optical"
    io.pub_info.publish(conv.camera_to_info_msg(frame.camera, ns))
    io.pub_compressed.publish(msg)
    assert io.wait_answer(ns)
    assert io.client.wait_for(lambda: ns in io.poses, 10)
    t, r = pose_error(conv.pose_from_ros(io.poses[ns].pose), frame.cam_from_world)
    assert t < 0.1 and r < 2.0


def _raw_image(data: bytes, enc: str, w: int, h: int, step: int, ns: int):
    from sensor_msgs.msg import Image

    m = Image(height=h, width=w, encoding=enc, step=step, data=data)
    m.header.stamp.sec, m.header.stamp.nanosec = conv.ns_to_stamp_fields(ns)
    return m


def test_malformed_messages_are_counted_and_node_keeps_answering(io, test_frames):
    from sensor_msgs.msg import CameraInfo, CompressedImage

    frame, image = test_frames[1]
    h, w = image.shape[:2]
    base = io.wait_diag(lambda d: True, timeout=10)
    assert base is not None
    n0 = int(base["malformed"])
    ci0 = int(base["camera_info_malformed"])
    good = image.tobytes()
    bad_images = {
        "step": _raw_image(good, "bgr8", w, h, w * 3 - 1, stamp()),
        "data_length": _raw_image(good[:-7], "bgr8", w, h, w * 3, stamp()),
        "empty": _raw_image(b"", "bgr8", 0, 0, 0, stamp()),
        "too_large": _raw_image(b"\0" * 60000, "bgr8", 20000, 1, 60000, stamp()),
        "encoding": _raw_image(good, "yuv422", w, h, w * 3, stamp()),
    }
    bad_info = conv.camera_to_info_msg(frame.camera, stamp())
    bad_info.distortion_model, bad_info.d = "equidistant", [0.1, 0.2, 0.0, 0.0]
    sends = [(io.pub_image, m) for m in bad_images.values()]
    sends += [(io.pub_compressed, CompressedImage(format="jpeg", data=b"\xff\xd8\xff garbage")),
              (io.pub_info, bad_info), (io.pub_info, CameraInfo(width=0, height=0))]
    # one at a time: a burst could overflow the node's input queue (depth 5) and lose messages legitimately
    for k, (pub, m) in enumerate(sends, start=1):
        pub.publish(m)
        assert io.wait_diag(lambda d: int(d["malformed"]) >= n0 + k, timeout=30) is not None, (k, io.last_diag())
    # an image whose aspect ratio does not fit the camera is refused at localization time
    ns_mismatch = stamp()
    io.pub_image.publish(conv.numpy_to_image_msg(np.ascontiguousarray(image[: h // 2]), stamp_ns=ns_mismatch))
    assert io.wait_answer(ns_mismatch, 60)
    assert io.status[ns_mismatch].message.startswith("malformed")

    expected = n0 + len(bad_images) + 1 + 2 + 1  # images, compressed, camera_info, size mismatch
    d = io.wait_diag(lambda d: int(d["malformed"]) >= expected, timeout=30)
    assert d is not None, (expected, n0, ci0, io.last_diag())
    assert int(d["malformed"]) == expected
    assert int(d["camera_info_malformed"]) == ci0 + 2
    for reason in ("step", "data_length", "empty", "too_large", "encoding", "decode", "distortion_model",
                   "size_mismatch"):
        assert int(d.get(f"malformed_{reason}", 0)) >= 1, (reason, d)
    assert io.proc.alive
    # still answers a good frame, with the last good camera_info kept
    ns = stamp()
    io.pub_image.publish(conv.numpy_to_image_msg(image, stamp_ns=ns))
    assert io.wait_answer(ns)
    assert ns in io.status and {kv.key: kv.value for kv in io.status[ns].values}["localized"] == "true"


def test_diagnostics_report_rates_latency_and_stages(io):
    d = io.wait_diag(lambda d: int(d["processed"]) > 0, timeout=10)
    assert d is not None
    for key in ("input_rate_hz", "output_rate_hz", "latency_ms_p50", "latency_ms_p95", "dropped", "failed",
                "malformed", "inliers_mean", "time_extract_ms", "time_pnp_ms"):
        assert key in d, key
    assert float(d["latency_ms_p95"]) >= float(d["latency_ms_p50"]) > 0
    assert int(d["localized"]) >= 1 and float(d["inliers_mean"]) >= 30
    assert d["map_frame"] == "the mapping dataset's poses"   # an SfM map without `map align` says "up to scale"
    # the map's own images against their poses, and the floor it puts under the covariance: the node's figures are
    # the map's (map_consistency; this 320x240 map has too few points seen by 3 other images to check: n/a, no floor)
    from semcond_core.mapbundle import MapBundle

    with MapBundle.load(io.proc.map_dir) as bundle:
        s = bundle.consistency().summary()
    median = s["rotation_deg_median"]
    assert d["map_consistency_deg"] == ("n/a" if median is None else f"{median:.3f}")
    assert d["covariance_floor_deg"] == f"{s['floor_rotation_deg']:.3f}"
    assert s["images_checked"] == 0 and "map consistency: no map image has enough points seen by other map images " \
        "to be checked against its pose; the published covariance has no map floor" in io.proc.log_text()   # not "0 ... agree to n/a"


def test_proportional_image_size_scales_the_camera(io, test_frames):
    import cv2

    frame, image = test_frames[3]
    half = cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)
    ns = stamp()
    io.send(half, frame.camera, ns)  # camera_info at full resolution, image at half
    assert io.wait_answer(ns)
    assert not io.status[ns].message.startswith("malformed"), io.status[ns].message


def test_relocalize_service(io, test_frames):
    from std_srvs.srv import Trigger

    cli = io.client.node.create_client(Trigger, io.proc.topic("relocalize"))
    assert cli.wait_for_service(timeout_sec=30)

    def call():
        fut = cli.call_async(Trigger.Request())
        assert io.client.wait_for(fut.done, 30)
        return fut.result()

    first = call()
    assert first.success and first.message == "tracking prior cleared"
    second = call()
    assert second.success and second.message == "no tracking prior was set"
    frame, image = test_frames[2]
    ns = _localize(io, frame, image)  # relocalizes from scratch (global retrieval)
    assert io.client.wait_for(lambda: ns in io.poses, 10)
    assert call().message == "tracking prior cleared"  # a new prior was set by that success
    io.client.node.destroy_client(cli)


def test_sigterm_exits_0(io):
    code = io.proc.stop(sig=signal.SIGTERM, timeout=30)
    assert code == 0, io.proc.log_tail()
    assert "Traceback" not in io.proc.log_text()


def test_flood_30hz_60s_bounded_memory_and_responsive(map_dir, client, test_frames):
    """30 Hz of 320×240 images for 60 s: the node drops what it cannot process (counted), its memory
    stays flat, and it answers a frame right after the flood.

    RSS swings by ~100 MB within one extraction, so memory is compared as the median of frequent samples
    over the first and the last 15 s of the 60 s, measured after a warm-up that fills the feature cache.
    """
    proc = LocalizerProcess(map_dir, params={"num_threads": 2, "feature_cache_size": 8, "gate": False},
                            domain_id=DOMAIN_ID).start()  # default QoS (sensor_data, best effort)
    io = NodeIO(client, proc)
    try:
        io.wait_ready()
        frames = test_frames
        # no camera_info yet: the map's camera is used (the synthetic scene has one camera)
        frame, image = frames[0]
        ns = stamp()
        io.send(image, None, ns)
        assert io.wait_answer(ns, 120)
        assert {kv.key: kv.value for kv in io.status[ns].values}["localized"] == "true"
        assert "using the map's camera intrinsics" in proc.log_text()

        period = 1.0 / 30
        state = {"sent": 0, "next": time.monotonic()}

        def flood_until(done) -> list[tuple[float, int]]:
            samples, last_sample = [], 0.0
            while not done():
                frame, image = frames[state["sent"] % len(frames)]
                io.send(image, frame.camera, stamp())
                state["sent"] += 1
                now = time.monotonic()
                if now - last_sample >= 0.25:
                    samples.append((now, proc.rss_bytes()))
                    last_sample = now
                assert proc.alive, proc.log_tail()
                state["next"] += period
                time.sleep(max(0.0, state["next"] - time.monotonic()))
            return samples

        # warm-up: every map image touched by retrieval, the feature cache full (8 frames)
        flood_until(lambda: (d := io.last_diag()) is not None and int(d["processed"]) >= 12)
        t0 = time.monotonic()
        samples = flood_until(lambda: time.monotonic() - t0 >= 60.0)
        early = [r for t, r in samples if t - t0 < 15.0]
        late = [r for t, r in samples if t - t0 >= 45.0]
        growth = (np.median(late) - np.median(early)) / np.median(early)
        assert growth < 0.10, (np.median(early) / 2**20, np.median(late) / 2**20)
        msgs_sent = state["sent"]
        # responsive: the next frame is answered
        frame, image = frames[0]
        ns = _localize(io, frame, image, timeout=60)
        assert ns in io.status
        d = io.wait_diag(lambda d: int(d["processed"]) > 0 and float(d["input_rate_hz"]) == 0.0, timeout=30)
        assert d is not None, (msgs_sent, io.last_diag())
        assert int(d["received"]) >= 0.9 * msgs_sent  # best effort on loopback loses (almost) nothing
        # what it could not keep up with is counted, not lost silently (queue_size 1, at most one frame in flight;
        # on this CPU it cannot keep up with 30 Hz, so most frames are dropped)
        unprocessed = int(d["received"]) - int(d["processed"]) - int(d["rate_skipped"])
        assert int(d["dropped"]) >= unprocessed - 2, d
        assert int(d["processed"]) + int(d["dropped"]) + int(d["rate_skipped"]) <= int(d["received"])
        assert len(io.status) >= int(d["processed"]) - 1
        print(f"flood: sent {msgs_sent}, received {d['received']}, processed {d['processed']}, dropped "
              f"{d['dropped']}, RSS median {np.median(early) / 2**20:.0f} → {np.median(late) / 2**20:.0f} MiB "
              f"({100 * growth:+.1f} %)")
    finally:
        code = proc.stop(sig=signal.SIGINT, timeout=30)
    assert code == 0, proc.log_tail()
