"""ROS 2 messages ↔ semcond values: images, camera intrinsics, poses.

Images: the encodings in :data:`ENCODINGS` (mono8, mono16, bgr8, rgb8, bgra8, rgba8, 8UC1, 8UC3,
8UC4, 16UC1) are converted here, zero-copy where possible (``np.frombuffer`` on the message
buffer), honouring ``step`` (row padding) and ``is_bigendian``. Other encodings go through
``cv_bridge`` when it is importable (a real ROS install), else they are refused. Every malformed
message raises :class:`ConversionError` whose ``reason`` is a short key (``encoding``, ``step``,
``data_length``, ``empty``, ``too_large``, ``decode``, ``truncated`` (a JPEG cut short), ...), used by the
node's counters.

Poses: a :class:`~semcond_core.types.Pose` is ``cam_from_world``; the ROS pose of the camera in the
map frame is ``world_from_camera = pose.inverse()``.

The decoding itself lives in :mod:`semcond_core.datasets.bag` (ROS-free, shared with the bag
dataset loader); this module adds message construction, which needs the rclpy message packages.
"""
from __future__ import annotations

import functools
import logging
import sys
from typing import Any

import numpy as np

from semcond_core.datasets.bag import (  # noqa: F401  (re-exported API)
    ENCODINGS,
    MAX_IMAGE_SIDE,
    MAX_PIXELS,
    ConversionError,
    camera_from_info,
    check_image_size,
    compressed_to_bgr8,
    image_to_numpy,
    pose_from_ros,
    pose_to_ros_fields,
    stamp_name,
    stamp_to_ns,
    to_bgr8,
)
from semcond_core.types import Camera, Pose

log = logging.getLogger(__name__)

__all__ = [
    "ENCODINGS", "ConversionError", "image_to_numpy", "image_msg_to_bgr", "compressed_msg_to_bgr",
    "numpy_to_image_msg", "camera_from_info", "camera_to_info_fields", "camera_to_info_msg",
    "pose_from_ros", "pose_to_msg", "pose_stamped_msg", "pose_with_covariance_msg", "transform_msg",
    "stamp_to_ns", "stamp_name", "ns_to_stamp_fields",
]


@functools.lru_cache(maxsize=1)
def _cv_bridge() -> Any | None:
    """A ROS 2 ``cv_bridge.CvBridge`` when one is importable and works with rclpy messages, else None."""
    try:
        from cv_bridge import CvBridge  # type: ignore[import-not-found]

        bridge = CvBridge()
        from sensor_msgs.msg import Image

        probe = Image(height=1, width=1, encoding="mono8", step=1, data=b"\x00")
        bridge.imgmsg_to_cv2(probe, desired_encoding="passthrough")
        return bridge
    except Exception:  # not installed, or the ROS 1 PyPI package that breaks on ROS 2 messages
        return None


def image_msg_to_bgr(msg: Any) -> np.ndarray:
    """``sensor_msgs/Image`` → contiguous uint8 BGR ``(H, W, 3)``, or uint8 grey ``(H, W)`` for mono
    encodings (16-bit grey is scaled to 8 bit). Raises :class:`ConversionError` on malformed input."""
    enc = str(msg.encoding)
    if enc in ENCODINGS:
        return to_bgr8(image_to_numpy(msg), ENCODINGS[enc][2])
    bridge = _cv_bridge()
    if bridge is None:
        raise ConversionError("encoding", f"unsupported image encoding {enc!r}; supported: {', '.join(ENCODINGS)} "
                                          "(others need cv_bridge from a ROS install)")
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    check_image_size(width, height, f"{enc} image")
    if len(msg.data) != step * height:
        raise ConversionError("data_length", f"{enc} image {width}x{height}: data has {len(msg.data)} bytes, "
                                             f"expected step·height = {step * height}")
    try:
        return np.ascontiguousarray(bridge.imgmsg_to_cv2(msg, desired_encoding="bgr8"))
    except Exception as err:
        raise ConversionError("encoding", f"cv_bridge cannot convert {enc!r} to bgr8: {err}") from None


def compressed_msg_to_bgr(msg: Any) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` → uint8 BGR or grey (cv2.imdecode); a JPEG cut short (no end-of-image
    marker after its scan, which cv2 decodes with the missing rows grey) is a :class:`ConversionError`
    ``truncated``."""
    return compressed_to_bgr8(msg)


def ns_to_stamp_fields(ns: int) -> tuple[int, int]:
    return int(ns // 1_000_000_000), int(ns % 1_000_000_000)


def _stamp_msg(ns: int | None) -> Any:
    from builtin_interfaces.msg import Time

    if ns is None:
        return Time()
    sec, nsec = ns_to_stamp_fields(ns)
    return Time(sec=sec, nanosec=nsec)


def _header(stamp_ns: int | None, frame_id: str, stamp: Any = None) -> Any:
    from std_msgs.msg import Header

    return Header(stamp=stamp if stamp is not None else _stamp_msg(stamp_ns), frame_id=frame_id)


def default_encoding(arr: np.ndarray) -> str:
    if arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 1):
        return {np.dtype(np.uint8): "mono8", np.dtype(np.uint16): "mono16"}.get(arr.dtype, "")
    if arr.ndim == 3 and arr.dtype == np.uint8:
        return {3: "bgr8", 4: "bgra8"}.get(arr.shape[2], "")
    return ""


def numpy_to_image_msg(arr: np.ndarray, encoding: str | None = None, stamp_ns: int | None = None,
                       frame_id: str = "camera") -> Any:
    """numpy image → ``sensor_msgs/Image`` (``msg.data = arr.tobytes()``, the fast path).

    ``encoding`` defaults to mono8/mono16/bgr8/bgra8 from the array's shape and dtype; the caller
    is responsible for the channel order matching the encoding (e.g. pass ``"rgb8"`` for RGB).
    """
    from sensor_msgs.msg import Image

    arr = np.asarray(arr)
    enc = encoding or default_encoding(arr)
    if enc not in ENCODINGS:
        raise ConversionError("encoding", f"cannot build an Image with encoding {enc!r} from a "
                                          f"{arr.dtype} array of shape {arr.shape}")
    dtype, channels, _ = ENCODINGS[enc]
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] != channels or arr.dtype != dtype:
        raise ConversionError("encoding", f"{enc} needs a {dtype} array with {channels} channel(s), got "
                                          f"{arr.dtype} {arr.shape}")
    h, w = arr.shape[:2]
    msg = Image()
    msg.header = _header(stamp_ns, frame_id)
    msg.height, msg.width, msg.encoding = int(h), int(w), enc
    msg.is_bigendian = int(sys.byteorder == "big" and dtype.itemsize > 1)
    msg.step = int(w * channels * dtype.itemsize)
    msg.data = np.ascontiguousarray(arr).tobytes()
    return msg


def camera_to_info_fields(camera: Camera) -> dict[str, Any]:
    """CameraInfo fields (``distortion_model``, ``d``, ``k``, ``r``, ``p``) for a semcond camera."""
    K = camera.K
    if camera.model not in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"):
        raise ConversionError("camera", f"camera model {camera.model} has no CameraInfo equivalent")
    d = [*camera.dist.tolist(), 0.0] if camera.has_distortion else []
    P = np.zeros((3, 4))
    P[:3, :3] = K
    return {
        "distortion_model": "plumb_bob" if d else "",
        "d": np.array(d, dtype=np.float64),
        "k": K.reshape(-1).astype(np.float64),
        "r": np.eye(3).reshape(-1),
        "p": P.reshape(-1),
    }


def camera_to_info_msg(camera: Camera, stamp_ns: int | None = None, frame_id: str = "camera") -> Any:
    from sensor_msgs.msg import CameraInfo

    f = camera_to_info_fields(camera)
    msg = CameraInfo()
    msg.header = _header(stamp_ns, frame_id)
    msg.width, msg.height = int(camera.width), int(camera.height)
    msg.distortion_model = f["distortion_model"]
    msg.d = f["d"].tolist()
    msg.k = f["k"].tolist()
    msg.r = f["r"].tolist()
    msg.p = f["p"].tolist()
    return msg


def pose_to_msg(pose: Pose) -> Any:
    """``cam_from_world`` → ``geometry_msgs/Pose`` of the camera in the map (world_from_camera)."""
    from geometry_msgs.msg import Point, Quaternion
    from geometry_msgs.msg import Pose as PoseMsg

    (x, y, z), (qx, qy, qz, qw) = pose_to_ros_fields(pose)
    return PoseMsg(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def pose_stamped_msg(pose: Pose, frame_id: str, stamp: Any) -> Any:
    from geometry_msgs.msg import PoseStamped

    return PoseStamped(header=_header(None, frame_id, stamp), pose=pose_to_msg(pose))


def pose_with_covariance_msg(pose: Pose, covariance: np.ndarray, frame_id: str, stamp: Any) -> Any:
    """``PoseWithCovarianceStamped``; ``covariance`` is 6×6 in ROS order (x y z rx ry rz) of
    world_from_camera. A missing or non-finite covariance is a ``ValueError``: no certainty is made up."""
    from geometry_msgs.msg import PoseWithCovariance, PoseWithCovarianceStamped

    cov = None if covariance is None else np.asarray(covariance, dtype=np.float64)
    if cov is None or cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise ValueError(f"a pose covariance must be a finite 6x6 matrix, got "
                         f"{'None' if cov is None else f'shape {cov.shape}, finite={bool(np.all(np.isfinite(cov)))}'}")
    return PoseWithCovarianceStamped(header=_header(None, frame_id, stamp),
                                     pose=PoseWithCovariance(pose=pose_to_msg(pose),
                                                             covariance=cov.reshape(-1).tolist()))


def transform_msg(pose: Pose, parent_frame: str, child_frame: str, stamp: Any) -> Any:
    """``geometry_msgs/TransformStamped`` parent (map) → child (camera) = world_from_camera."""
    from geometry_msgs.msg import Quaternion, TransformStamped, Transform, Vector3

    (x, y, z), (qx, qy, qz, qw) = pose_to_ros_fields(pose)
    return TransformStamped(header=_header(None, parent_frame, stamp), child_frame_id=child_frame,
                            transform=Transform(translation=Vector3(x=x, y=y, z=z),
                                                rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))
