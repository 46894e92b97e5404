"""``bag:PATH`` datasets (ROS 2 bags, ``.mcap`` or ``.db3``) read with ``rosbags`` — no ROS install needed.

A frame is an image message (``sensor_msgs/Image`` or ``CompressedImage``) with the latest
``CameraInfo`` at or before it and the ``geometry_msgs/PoseStamped`` ground truth on
``/ground_truth/pose`` that has the same header stamp (poses are ``world_from_camera`` in the map
frame, as ``semcond bag write`` writes them), or any pose topic interpolated at the image stamps
(:mod:`.bag_poses`, ``--pose-topic``). Without a calibrated CameraInfo the images get prior cameras for SfM to
estimate (:func:`load_bag`). Frame names are the image stamps
(``"<sec>.<nanosec:09d>"``). Images are decoded into a temporary folder (removed at exit) so the
frames behave like any other dataset.

This module also holds the message *decoding* shared with :mod:`semcond_ros.conversions`: it works on
any object with the message's fields (rclpy messages, rosbags messages), so the core library can
read bags without importing ROS.
"""
from __future__ import annotations

import atexit
import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from ..errors import DatasetError, InputError
from ..types import Camera, Pose

if TYPE_CHECKING:
    from .bag_poses import BagPoseSource

log = logging.getLogger(__name__)

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
GT_TOPIC = "/ground_truth/pose"
DEFAULT_IMAGE_TOPIC = "/camera/image_raw"
DEFAULT_CAMERA_INFO_TOPIC = "/camera/camera_info"

MAX_IMAGE_SIDE = 16384
#: hard bound on the pixels of any frame (50 MP, e.g. 8192×6104): larger ones are refused before
#: anything is allocated for them (frames up to it are shrunk to the processing size first)
MAX_PIXELS = 50_000_000


class ConversionError(InputError):
    """A ROS message cannot be turned into an image/camera/pose; ``reason`` is a short machine key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------------------- raw images

#: encoding → (numpy dtype (native), channels, channel order of the 3/4-channel layouts)
ENCODINGS: dict[str, tuple[np.dtype, int, str]] = {
    "mono8": (np.dtype(np.uint8), 1, "mono"),
    "8UC1": (np.dtype(np.uint8), 1, "mono"),
    "mono16": (np.dtype(np.uint16), 1, "mono"),
    "16UC1": (np.dtype(np.uint16), 1, "mono"),
    "bgr8": (np.dtype(np.uint8), 3, "bgr"),
    "8UC3": (np.dtype(np.uint8), 3, "bgr"),
    "rgb8": (np.dtype(np.uint8), 3, "rgb"),
    "bgra8": (np.dtype(np.uint8), 4, "bgra"),
    "8UC4": (np.dtype(np.uint8), 4, "bgra"),
    "rgba8": (np.dtype(np.uint8), 4, "rgba"),
}


def check_image_size(width: int, height: int, what: str) -> None:
    """Refuse zero sizes, sides above :data:`MAX_IMAGE_SIDE` and more than :data:`MAX_PIXELS` pixels."""
    if width <= 0 or height <= 0:
        raise ConversionError("empty", f"{what} has zero size ({width}x{height})")
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
        raise ConversionError("too_large", f"{what} is {width}x{height} pixels; sides above {MAX_IMAGE_SIDE} "
                                           "are refused as corrupt")
    if width * height > MAX_PIXELS:
        raise ConversionError("too_large", f"{what} is {width}x{height} = {width * height / 1e6:.1f} MP; frames "
                                           f"above {MAX_PIXELS / 1e6:.0f} MP are refused (send a smaller image)")


def image_to_numpy(msg: Any) -> np.ndarray:
    """``sensor_msgs/Image`` → numpy view of its pixels, without copying when possible.

    Returns ``(H, W)`` for mono encodings (uint8 or uint16, native byte order) and ``(H, W, C)`` in
    the message's channel order otherwise. Row padding (``step`` > width·bytes per pixel) is
    honoured (the result is then a strided view). Raises :class:`ConversionError` for unknown
    encodings, zero or absurd sizes, ``step`` too small and a data length that is not
    ``step·height``.
    """
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise ConversionError("encoding", f"unsupported image encoding {enc!r}; supported: {', '.join(ENCODINGS)}")
    dtype, channels, _ = ENCODINGS[enc]
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    check_image_size(width, height, f"{enc} image")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise ConversionError("step", f"{enc} image: step {step} is smaller than width·bytes per pixel = {row_bytes}")
    buf = np.frombuffer(msg.data, dtype=np.uint8) if not isinstance(msg.data, np.ndarray) \
        else msg.data.reshape(-1).view(np.uint8)
    if buf.size != step * height:
        raise ConversionError("data_length", f"{enc} image {width}x{height}: data has {buf.size} bytes, "
                                             f"expected step·height = {step}·{height} = {step * height}")
    rows = buf.reshape(height, step)[:, :row_bytes]
    if dtype.itemsize > 1:
        src = dtype.newbyteorder(">" if int(msg.is_bigendian) else "<")
        arr = rows.view(src)  # unaligned / strided views are fine for numpy
        if src != dtype:
            arr = arr.astype(dtype)  # byte swap to native order (copies)
    else:
        arr = rows
    return arr.reshape(height, width) if channels == 1 else arr.reshape(height, width, channels)


def to_bgr8(arr: np.ndarray, order: str) -> np.ndarray:
    """Pixels in ``order`` (mono, bgr, rgb, bgra, rgba; uint8 or uint16) → contiguous uint8 BGR, or
    uint8 grey ``(H, W)`` for mono."""
    if arr.dtype == np.uint16:
        arr = (arr.astype(np.uint32) * 255 + 32767) // 65535  # full 16-bit range → 8 bit, rounded
        arr = arr.astype(np.uint8)
    if order == "mono":
        return np.ascontiguousarray(arr)
    if order == "bgr":
        return np.ascontiguousarray(arr)
    if order == "rgb":
        return np.ascontiguousarray(arr[..., ::-1])
    if order == "bgra":
        return np.ascontiguousarray(arr[..., :3])
    if order == "rgba":
        return np.ascontiguousarray(arr[..., 2::-1])
    raise ValueError(f"unknown channel order {order!r}")


def image_to_bgr8(msg: Any) -> np.ndarray:
    """``sensor_msgs/Image`` → contiguous uint8 BGR ``(H, W, 3)`` (or grey ``(H, W)`` for mono)."""
    arr = image_to_numpy(msg)
    return to_bgr8(arr, ENCODINGS[str(msg.encoding)][2])


def compressed_to_bgr8(msg: Any, reduce: int = 1) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (JPEG/PNG/...) → uint8 BGR ``(H, W, 3)`` or grey ``(H, W)``.

    ``reduce`` (2, 4 or 8) decodes at that fraction of the size (JPEG's scaled DCT: output pixel i
    covers input pixels [i·f, (i+1)·f), ceil(W/f) wide; always BGR; EXIF orientation ignored, as at full size).
    A JPEG cut short (:func:`~semcond_core.image_header.jpeg_cut_short`) is a :class:`ConversionError`
    ``truncated``, never decoded."""
    import cv2

    data = msg.data
    buf = data.reshape(-1).view(np.uint8) if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    fmt = str(getattr(msg, "format", "")) or "unknown format"
    if buf.size == 0:
        raise ConversionError("empty", f"compressed image ({fmt}) has no data")
    from ..image_header import compressed_image_size, jpeg_cut_short

    declared = compressed_image_size(buf)  # JPEG/PNG header: refuse a huge image before decoding it
    if declared is not None:
        check_image_size(declared[0], declared[1], f"compressed image ({fmt})")
    if jpeg_cut_short(buf):  # cv2 would decode it without an error, the missing rows grey
        raise ConversionError("truncated", f"compressed image ({fmt}, {buf.size} bytes) is a JPEG cut short: its "
                                           "data ends before the end-of-image marker (cut in transit or by the "
                                           "recorder?); its missing rows would decode grey")
    flags = cv2.IMREAD_UNCHANGED if reduce == 1 else \
        {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[reduce] | \
        cv2.IMREAD_IGNORE_ORIENTATION
    img = cv2.imdecode(buf, flags)
    if img is None or img.size == 0:
        raise ConversionError("decode", f"cannot decode compressed image ({fmt}, {buf.size} bytes): "
                                        "truncated or not an image")
    check_image_size(int(img.shape[1]), int(img.shape[0]), f"compressed image ({fmt})")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        return to_bgr8(img, "mono")
    if img.shape[2] == 4:
        return to_bgr8(img, "bgra")
    return to_bgr8(img, "bgr")


# --------------------------------------------------------------------------------------- cameras

def camera_from_info(msg: Any) -> Camera:
    """``sensor_msgs/CameraInfo`` → :class:`Camera` of the image as published (binning and ROI applied).

    ``plumb_bob`` (k1 k2 p1 p2 [k3 = 0]) becomes an OPENCV camera, empty or all-zero distortion a
    PINHOLE one; other distortion models (and k3 ≠ 0) raise :class:`ConversionError`.
    """
    width, height = int(msg.width), int(msg.height)
    check_image_size(width, height, "camera_info")
    K = np.asarray(list(msg.k), dtype=np.float64)
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise ConversionError("camera_info", "camera_info K must be 9 finite numbers")
    K = K.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConversionError("uncalibrated", f"camera_info has no calibration (fx={K[0, 0]:g}, fy={K[1, 1]:g}); "
                                              "calibrate the camera or let the node use the map's intrinsics")
    D = np.asarray(list(msg.d), dtype=np.float64)
    model = str(msg.distortion_model)
    if D.size and not np.all(np.isfinite(D)):
        raise ConversionError("camera_info", "camera_info D contains non-finite values")
    if np.any(D != 0):
        if model != "plumb_bob":
            raise ConversionError("distortion_model", f"camera_info distortion model {model!r} is not supported "
                                                      "(only plumb_bob with k1 k2 p1 p2, or no distortion)")
        if D.size > 4 and np.any(D[4:] != 0):
            raise ConversionError("distortion_model", "camera_info plumb_bob k3 ≠ 0 is not supported "
                                                      "(k1 k2 p1 p2 only)")
    # binning and region of interest: K describes the full-resolution sensor
    bx = max(1, int(getattr(msg, "binning_x", 0) or 0))
    by = max(1, int(getattr(msg, "binning_y", 0) or 0))
    roi = getattr(msg, "roi", None)
    if roi is not None and int(roi.width) > 0 and int(roi.height) > 0 and \
            (int(roi.width), int(roi.height)) != (width, height):
        K[0, 2] -= int(roi.x_offset)
        K[1, 2] -= int(roi.y_offset)
        width, height = int(roi.width), int(roi.height)
    if bx > 1 or by > 1:
        K[0, 0] /= bx
        K[1, 1] /= by
        K[0, 2] = (K[0, 2] + 0.5) / bx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) / by - 0.5
        width, height = width // bx, height // by
    return Camera.from_K(K, width, height, D[:4] if D.size else None)


# --------------------------------------------------------------------------------------- poses and stamps

def stamp_to_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_name(ns: int) -> str:
    """Frame name of an image stamp: ``"<sec>.<nanosec:09d>"``."""
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def parent_from_child(position: Any, orientation: Any) -> Pose:
    """A ``geometry_msgs`` point/vector + quaternion (the child in the parent: a Pose, a Transform) → ``parent_from_child``;
    a zero or non-finite quaternion or a non-finite position raises :class:`ConversionError`."""
    qv = np.array([orientation.w, orientation.x, orientation.y, orientation.z], dtype=np.float64)
    n = float(np.linalg.norm(qv))
    if not np.isfinite(n) or n < 1e-6:
        raise ConversionError("pose", "pose orientation is not a valid quaternion")
    t = np.array([position.x, position.y, position.z], dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise ConversionError("pose", "pose position is not finite")
    return Pose.from_qt(qv / n, t)


def pose_from_ros(pose_msg: Any) -> Pose:
    """``geometry_msgs/Pose`` of the camera in the map (world_from_camera) → ``cam_from_world``."""
    return parent_from_child(pose_msg.position, pose_msg.orientation).inverse()


def pose_to_ros_fields(pose: Pose) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """``cam_from_world`` → (position xyz, orientation xyzw) of the camera in the map."""
    wfc = pose.inverse()
    w, x, y, z = wfc.qvec
    return (float(wfc.t[0]), float(wfc.t[1]), float(wfc.t[2])), (float(x), float(y), float(z), float(w))


# --------------------------------------------------------------------------------------- bag reading

def bag_dir_and_storage(out: str | Path) -> tuple[Path, str]:
    """(rosbag2 directory, "mcap" | "sqlite3") for a ``bag write --out`` argument: ``NAME.mcap`` / ``NAME.db3``
    name the directory ``NAME`` (which holds ``NAME.mcap`` and ``metadata.yaml``)."""
    p = Path(out).expanduser()
    if p.suffix == ".db3":
        return p.with_suffix(""), "sqlite3"
    if p.suffix == ".mcap":
        return p.with_suffix(""), "mcap"
    return p, "mcap"


def resolve_bag_path(path: str | Path) -> Path:
    """The bag as given, or — for ``NAME.mcap``/``NAME.db3`` as passed to ``semcond bag write`` — the
    rosbag2 directory ``NAME`` that holds it."""
    p = Path(path).expanduser()
    if p.exists():
        return p
    if p.suffix in (".mcap", ".db3") and p.with_suffix("").is_dir():
        return p.with_suffix("")
    raise DatasetError(f"bag {p} does not exist (expected a rosbag2 directory or a .mcap/.db3 file)")


def _topics_by_type(reader: Any) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for conn in reader.connections:
        out.setdefault(conn.msgtype, [])
        if conn.topic not in out[conn.msgtype]:
            out[conn.msgtype].append(conn.topic)
    return out


def pick_topic(by_type: dict[str, list[str]], msgtype: str, preferred: str | None) -> str | None:
    topics = by_type.get(msgtype, [])
    if not topics:
        return None
    if preferred in topics:
        return preferred
    if len(topics) > 1:
        log.warning("bag has %d %s topics (%s); using %s", len(topics), msgtype, ", ".join(topics), topics[0])
    return topics[0]


@dataclass(frozen=True)
class BagTopics:
    """The topics of a bag that semcond uses (``None`` when absent)."""

    image: str | None
    image_type: str | None   # IMAGE_TYPE or COMPRESSED_TYPE
    camera_info: str | None
    ground_truth: str | None
    all_topics: dict[str, str]  # topic → type

    def describe(self) -> str:
        return ", ".join(f"{t} ({ty})" for t, ty in sorted(self.all_topics.items())) or "none"


def find_topics(reader: Any, image_topic: str | None = None) -> BagTopics:
    by_type = _topics_by_type(reader)
    image = pick_topic(by_type, IMAGE_TYPE, image_topic or DEFAULT_IMAGE_TOPIC)
    image_type = IMAGE_TYPE if image else None
    if image is None:
        image = pick_topic(by_type, COMPRESSED_TYPE, image_topic or DEFAULT_IMAGE_TOPIC + "/compressed")
        image_type = COMPRESSED_TYPE if image else None
    cinfo = pick_topic(by_type, CAMERA_INFO_TYPE, DEFAULT_CAMERA_INFO_TOPIC)
    gt = GT_TOPIC if GT_TOPIC in by_type.get(POSE_TYPE, []) else None
    all_topics = {c.topic: c.msgtype for c in reader.connections}
    return BagTopics(image, image_type, cinfo, gt, all_topics)


def require_image_topic(bag: Path, topics: BagTopics) -> None:
    """Raise :class:`DatasetError` naming the bag's topics when it has no image topic."""
    if topics.image is None:
        raise DatasetError(f"bag {bag} has no sensor_msgs/msg/Image or CompressedImage topic; "
                           f"its topics: {topics.describe()}")


def open_reader(path: str | Path) -> Any:
    """An opened ``rosbags`` reader; errors become :class:`DatasetError` naming the bag."""
    from rosbags.rosbag2 import Reader

    p = resolve_bag_path(path)
    if p.is_dir() and not (p / "metadata.yaml").is_file():   # rosbags: "Expected metadata file '<dir>' does not exist"
        found = sorted(q.name for q in p.iterdir() if q.suffix in (".mcap", ".db3"))
        raise DatasetError(f"{p} is not a rosbag2 bag: the folder has no metadata.yaml"
                           + (f" (it holds {', '.join(found[:3])}: copy the bag's whole folder)" if found else "")
                           + "; pass the folder `ros2 bag record` or `semcond bag write` made")
    try:
        reader = Reader(p)
        reader.open()
    except Exception as err:  # rosbags raises ReaderError, FileNotFoundError, sqlite/mcap errors...
        raise DatasetError(f"cannot open bag {p}: {err} (truncated, corrupt or not a rosbag2 bag)") from None
    return reader


def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_KILTED)


def iter_messages(reader: Any, topics: list[str], bag: Path | str) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, bag timestamp ns, raw CDR bytes) in bag order; read errors → DatasetError."""
    conns = [c for c in reader.connections if c.topic in topics]
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, ts, raw = next(it)
        except StopIteration:
            return
        except Exception as err:
            raise DatasetError(f"bag {bag} is truncated or corrupt: {type(err).__name__}: {err}") from None
        yield conn.topic, conn.msgtype, int(ts), bytes(raw)


def decode_image_message(msgtype: str, msg: Any) -> np.ndarray:
    return compressed_to_bgr8(msg) if msgtype == COMPRESSED_TYPE else image_to_bgr8(msg)


_TMP_DIRS: list[Path] = []


def _cleanup_tmp() -> None:
    for d in _TMP_DIRS:
        shutil.rmtree(d, ignore_errors=True)


atexit.register(_cleanup_tmp)


def load_bag(path: str, frames: str = "all", poses: "BagPoseSource | None" = None) -> "Dataset":
    """Load a ``bag:PATH`` dataset (see module doc). Images without ground truth get ``cam_from_world=None``;
    images before the first CameraInfo are skipped (logged). Without a CameraInfo topic, or with one that
    carries no calibration (K = 0, as uncalibrated drivers publish), every image gets a prior camera of its size
    (:func:`~semcond_core.camera_priors.prior_camera`) that ``map build`` estimates by SfM. With ``poses`` the
    images' poses come from that topic instead of ``/ground_truth/pose`` (:mod:`.bag_poses`)."""
    import cv2

    from .base import finish

    bag = resolve_bag_path(path)
    reader = open_reader(bag)
    uncalibrated = 0
    try:
        topics = find_topics(reader)
        require_image_topic(bag, topics)
        ts_store = typestore()
        has_info = any(c.topic == topics.camera_info and c.msgcount for c in reader.connections)
        seen_info = False
        gt_topic = topics.ground_truth if poses is None else None
        wanted = [t for t in (topics.image, topics.camera_info, gt_topic) if t]
        gt: dict[int, Pose] = {}
        camera: Camera | None = None
        skipped = 0
        tmp = Path(tempfile.mkdtemp(prefix="semcond-bag-"))
        _TMP_DIRS.append(tmp)
        pending: list[tuple[int, Camera | None, Path, str]] = []
        for topic, msgtype, _, raw in iter_messages(reader, wanted, bag):
            try:
                msg = ts_store.deserialize_cdr(raw, msgtype)
            except Exception as err:
                raise DatasetError(f"bag {bag}: cannot decode a {msgtype} message on {topic}: {err}") from None
            try:
                if topic == topics.camera_info:
                    seen_info = True
                    try:
                        camera = camera_from_info(msg)
                    except ConversionError as err:
                        if err.reason != "uncalibrated":
                            raise
                        uncalibrated += 1
                        camera = None
                elif topic == gt_topic:
                    gt[stamp_to_ns(msg.header.stamp)] = pose_from_ros(msg.pose)
                else:
                    if has_info and not seen_info:
                        skipped += 1
                        continue
                    img = decode_image_message(msgtype, msg)
                    ns = stamp_to_ns(msg.header.stamp)
                    cam = camera
                    if cam is not None and (img.shape[1], img.shape[0]) != (cam.width, cam.height):
                        raise DatasetError(f"bag {bag}: image at {stamp_name(ns)} is {img.shape[1]}x{img.shape[0]} "
                                           f"but camera_info says {cam.width}x{cam.height}")
                    out = tmp / f"{stamp_name(ns)}.png"
                    if not cv2.imwrite(str(out), img):
                        raise DatasetError(f"cannot write decoded image {out}")
                    pending.append((ns, cam, out, str(msg.header.frame_id)))
            except ConversionError as err:
                raise DatasetError(f"bag {bag}: {topic}: {err}") from None
        if skipped:
            log.warning("bag %s: %d images before the first camera_info were skipped", bag, skipped)
        if poses is not None:
            from .bag_poses import camera_poses_from_topic

            gt = camera_poses_from_topic(reader, bag, poses, topics.all_topics, [ns for ns, *_ in pending],
                                         {f for *_, f in pending})
    finally:
        reader.close()
    images = [_bag_image(ns, cam, gt.get(ns), p) for ns, cam, p, _ in pending]
    estimated = sum(im.camera_prior is not None for im in images)
    if estimated:
        why = (f"{topics.camera_info} carries no calibration (K = 0)" if uncalibrated else
               f"no {CAMERA_INFO_TYPE} message" if topics.camera_info else f"no {CAMERA_INFO_TYPE} topic")
        log.warning("bag %s: %d of %d images have no intrinsics (%s): their cameras start from f = 1.2·max(W, H), "
                    "which `map build` estimates by SfM; pass `--intrinsics FILE` to fix them instead",
                    bag, estimated, len(images), why)
    missing = sum(im.cam_from_world is None for im in images)
    if missing and topics.ground_truth and poses is None:
        log.warning("bag %s: %d of %d images have no ground-truth pose with the same stamp", bag, missing, len(images))
    return finish("bag", bag, images, frames)


def _bag_image(ns: int, camera: Camera | None, pose: Pose | None, path: Path):
    """One frame; an image without calibration gets the default prior camera of its size."""
    from ..camera_priors import prior_camera
    from .base import PosedImage, image_size

    if camera is not None:
        return PosedImage(stamp_name(ns), camera, pose, path)
    w, h = image_size(path)
    prior = prior_camera(None, w, h)
    return PosedImage(stamp_name(ns), prior.camera, pose, path, camera_prior=prior)
