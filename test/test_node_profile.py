"""The node's raw image subscription and its ``profile`` parameter, through real DDS (issue #12).

One node reads images from their serialized bytes (``raw_image``, the default) and reports the frame path's marks
(``profile:=true``); a second one deserializes them the ordinary way (``raw_image:=false``). The same pixels sent as
bgr8, as rgb8 and as row-padded bgr8 give the very same pose in both nodes, and the profile's marks come in the
frame path's order.
"""
from __future__ import annotations

import signal

import numpy as np
import pytest

pytest.importorskip("rclpy")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID, NodeIO, status_values  # noqa: E402

from semcond_ros import conversions as conv  # noqa: E402
from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

T0 = 1_780_000_000 * 1_000_000_000
MARKS = ("converted", "queued", "dequeued", "camera", "extracted", "localized", "pose_published",
         "pose_cov_published", "counted")


@pytest.fixture(scope="module")
def client():
    c = RosClient("test_node_profile_client", domain_id=DOMAIN_ID)
    yield c
    c.close()


def _messages(image: np.ndarray, ns: int):
    """The same pixels as bgr8, rgb8 and bgr8 with 5 bytes of row padding (stamps ns, ns+1, ns+2)."""
    h, w = image.shape[:2]
    bgr = conv.numpy_to_image_msg(image, stamp_ns=ns, frame_id="camera_optical")
    rgb = conv.numpy_to_image_msg(np.ascontiguousarray(image[..., ::-1]), encoding="rgb8", stamp_ns=ns + 1,
                                  frame_id="camera_optical")
    padded = np.zeros((h, w * 3 + 5), np.uint8)
    padded[:, : w * 3] = image.reshape(h, w * 3)
    pad = conv.numpy_to_image_msg(image, stamp_ns=ns + 2, frame_id="camera_optical")
    pad.step, pad.data = w * 3 + 5, padded.tobytes()
    return [bgr, rgb, pad]


def _run(client, params: dict, frame, image) -> tuple[list, list[dict]]:
    proc = LocalizerProcess(ros_utils.map_dir(), params={"qos": "reliable", "num_threads": 2, "gate": False,
                                                         **params}, domain_id=DOMAIN_ID).start()
    io = NodeIO(client, proc)
    poses, values = [], []
    try:
        io.wait_ready()
        for msg in _messages(image, T0):
            ns = conv.stamp_to_ns(msg.header.stamp)
            io.pub_info.publish(conv.camera_to_info_msg(frame.camera, ns, "camera_optical"))
            io.pub_image.publish(msg)
            assert io.wait_answer(ns, 120), proc.log_tail()
            vals = status_values(io.status[ns])
            assert vals["localized"] == "true", io.status[ns].message
            assert client.wait_for(lambda: ns in io.poses, 10)
            p = io.poses[ns].pose
            poses.append((p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
                          p.orientation.z, p.orientation.w))
            values.append(vals)
    finally:
        code = proc.stop(sig=signal.SIGTERM, timeout=60)
    assert code == 0, proc.log_tail()
    assert "Traceback" not in proc.log_text()
    return poses, values


def test_raw_and_deserialized_images_give_identical_poses_and_profile_marks(client):
    frame = ros_utils.scene("test")[0]
    image = frame.load_image()
    raw_poses, raw_vals = _run(client, {"profile": True}, frame, image)
    plain_poses, plain_vals = _run(client, {"raw_image": False}, frame, image)
    assert raw_poses[0] == raw_poses[1] == raw_poses[2]          # bgr8, rgb8, padded: the same pixels
    assert plain_poses == raw_poses                               # raw bytes or rclpy's message: the same pose
    for vals in raw_vals:
        marks = [float(vals[f"prof_{m}_ms"]) for m in MARKS]
        assert all(0.0 <= a <= b for a, b in zip(marks, marks[1:])), marks
        assert float(vals["prof_dur_texture_ms"]) > 0 and float(vals["prof_dur_semantic_ms"]) > 0
        assert float(vals["prof_before_receipt_to_callback_ms"]) >= 0.0
        assert float(vals["prof_gc_ms"]) >= 0.0 and int(vals["prof_gc_collections"]) >= 0
    assert not any(k.startswith("prof_") for vals in plain_vals for k in vals)


def test_pose_cov_published_marks_only_a_message_that_went_out(client):
    """A result without a covariance (a localizer configured with ``covariance="none"``) publishes ``pose`` and no
    ``pose_with_covariance``: the profile gets ``pose_published`` and no ``pose_cov_published`` (before, both).
    Real rclpy publishers and subscriptions; the second result, with a covariance, arrives after the first would
    have (reliable, one publisher per topic: in order), so the first's absence is seen without waiting for it."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from semcond_core.types import LocalizationResult, Pose
    from semcond_ros.frame_clock import FrameClock
    from semcond_ros.localizer_node import publish_pose

    node, qos = client.node, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    got: dict[str, list[int]] = {"pose": [], "cov": []}
    sec = lambda m: int(m.header.stamp.sec)  # noqa: E731
    node.create_subscription(PoseStamped, "/publish_pose_test/pose", lambda m: got["pose"].append(sec(m)), qos)
    node.create_subscription(PoseWithCovarianceStamped, "/publish_pose_test/pose_cov",
                             lambda m: got["cov"].append(sec(m)), qos)
    pub = node.create_publisher(PoseStamped, "/publish_pose_test/pose", qos)
    pub_cov = node.create_publisher(PoseWithCovarianceStamped, "/publish_pose_test/pose_cov", qos)
    assert client.wait_for(lambda: pub.get_subscription_count() and pub_cov.get_subscription_count(), 30)
    pose = Pose(np.eye(3), np.array([0.1, -0.2, 0.3]))
    clocks = []
    for sec_, cov in ((1, None), (2, np.eye(6) * 1e-4)):
        clock = FrameClock()
        sent = publish_pose(pub, pub_cov, LocalizationResult(True, pose, 100, 200, cov), "map", Time(sec=sec_), clock)
        assert sent == (cov is not None)
        clocks.append([name for name, _ in clock.marks])
    assert client.wait_for(lambda: got["pose"] == [1, 2] and got["cov"] == [2], 30), got
    assert clocks == [["pose_published"], ["pose_published", "pose_cov_published"]]
