"""ROS 2 bags of a dataset: ``semcond bag write`` and the bag summary used by the replay.

A bag written here holds, per frame, at one stamp ``t0 + i / rate``:

* ``/camera/camera_info`` — sensor_msgs/CameraInfo (plumb_bob or no distortion),
* ``/camera/image_raw`` — sensor_msgs/Image, ``bgr8``,
* ``/ground_truth/pose`` — geometry_msgs/PoseStamped of the camera in frame ``map``
  (world_from_camera), when the frame has a ground-truth pose.

Bags are rosbag2 directories written with ``rosbags`` (no ROS install needed): ``--out NAME`` or
``NAME.mcap`` writes MCAP, ``NAME.db3`` writes sqlite3; in both cases the bag directory is ``NAME``
(holding ``NAME.mcap``/``NAME.db3`` and ``metadata.yaml``), and every semcond command accepts
either spelling.
"""
from __future__ import annotations

import glob
import logging
import os
import shutil
import socket
import struct
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from semcond_core.datasets.bag import (
    CAMERA_INFO_TYPE,
    COMPRESSED_TYPE,
    DEFAULT_CAMERA_INFO_TOPIC,
    DEFAULT_IMAGE_TOPIC,
    ENCODINGS,
    GT_TOPIC,
    IMAGE_TYPE,
    POSE_TYPE,
    BagTopics,
    bag_dir_and_storage,
    find_topics,
    iter_messages,
    open_reader,
    pose_from_ros,
    pose_to_ros_fields,
    require_image_topic,
    resolve_bag_path,
    stamp_to_ns,
    typestore,
)
from semcond_core.errors import DatasetError, InputError
from semcond_core.types import Camera, Pose

log = logging.getLogger(__name__)

#: first stamp of a written bag (fixed, so that writing the same dataset twice gives the same bag)
T0_NS = 1_700_000_000 * 1_000_000_000
CAMERA_FRAME = "camera"
MAP_FRAME = "map"


def frame_stamps(n: int, rate_hz: float, t0_ns: int = T0_NS) -> list[int]:
    if not rate_hz > 0:
        raise InputError(f"--rate must be a positive number of frames per second, got {rate_hz}")
    return [t0_ns + int(round(i * 1e9 / rate_hz)) for i in range(n)]


class _Msgs:
    """rosbags message constructors for the kilted type store."""

    def __init__(self) -> None:
        self.store = typestore()
        t = self.store.types
        self.Time = t["builtin_interfaces/msg/Time"]
        self.Header = t["std_msgs/msg/Header"]
        self.Image = t[IMAGE_TYPE]
        self.CameraInfo = t[CAMERA_INFO_TYPE]
        self.RegionOfInterest = t["sensor_msgs/msg/RegionOfInterest"]
        self.PoseStamped = t[POSE_TYPE]
        self.Pose = t["geometry_msgs/msg/Pose"]
        self.Point = t["geometry_msgs/msg/Point"]
        self.Quaternion = t["geometry_msgs/msg/Quaternion"]

    def header(self, ns: int, frame_id: str):
        return self.Header(stamp=self.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame_id)

    def image(self, img: np.ndarray, ns: int, frame_id: str = CAMERA_FRAME):
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise InputError(f"bag write expects uint8 BGR (H, W, 3) images, got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        return self.Image(header=self.header(ns, frame_id), height=h, width=w, encoding="bgr8", is_bigendian=0,
                          step=w * 3, data=np.ascontiguousarray(img).reshape(-1))

    def camera_info(self, cam: Camera, ns: int, frame_id: str = CAMERA_FRAME):
        K = cam.K
        d = np.array([*cam.dist.tolist(), 0.0]) if cam.has_distortion else np.zeros(0)
        P = np.zeros((3, 4))
        P[:3, :3] = K
        return self.CameraInfo(header=self.header(ns, frame_id), height=cam.height, width=cam.width,
                               distortion_model="plumb_bob" if d.size else "", d=d.astype(np.float64),
                               k=K.reshape(-1).astype(np.float64), r=np.eye(3).reshape(-1), p=P.reshape(-1),
                               binning_x=0, binning_y=0,
                               roi=self.RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

    def pose_stamped(self, pose: Pose, ns: int, frame_id: str = MAP_FRAME):
        (x, y, z), (qx, qy, qz, qw) = pose_to_ros_fields(pose)
        return self.PoseStamped(header=self.header(ns, frame_id),
                                pose=self.Pose(position=self.Point(x=x, y=y, z=z),
                                               orientation=self.Quaternion(x=qx, y=qy, z=qz, w=qw)))

    def serialize(self, msg) -> bytes:
        return bytes(self.store.serialize_cdr(msg, msg.__msgtype__))


#: bytes of the bag's name kept in its staging folder's name: NAME_MAX 255 less "." + ".partial-" + a pid (≤ 7 digits,
#: Linux's pid_max ≤ 2²²) + "@" + a host name (≤ 64, HOST_NAME_MAX) + "." + mkdtemp's 8 characters = 91
STAGING_NAME_BYTES = 255 - 91


def _staging_head(name: str) -> str:
    return f".{name.encode()[:STAGING_NAME_BYTES].decode(errors='ignore')}.partial-"


def staging_prefix(name: str, pid: int | None = None, host: str | None = None) -> str:
    """The name of a bag's staging folder before ``mkdtemp``'s random part: ``.NAME.partial-PID@HOST.`` — the
    writing process and its host, so that a later write can tell a folder left by a killed write from a live one
    (NAME cut to :data:`STAGING_NAME_BYTES`, so that a long bag name with a long host name still fits a file name)."""
    return f"{_staging_head(name)}{os.getpid() if pid is None else pid}@{host or socket.gethostname()}."


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):   # gone, or a number no process can have
        return False
    except PermissionError:      # another user's process
        return True
    return True


def remove_stale_staging(bag_dir: Path) -> list[Path]:
    """Remove the staging folders of ``bag_dir`` that a write on this host left when it was killed (SIGKILL, power
    loss: no cleanup ran) and whose process is gone; a live write's folder, another host's (a shared disk) and a
    folder of the older, pid-less name are left alone. Returns what was removed."""
    head, host = _staging_head(bag_dir.name), socket.gethostname()
    removed = []
    for p in bag_dir.parent.glob(f"{glob.escape(head)}*@*"):
        pid, _, rest = p.name[len(head):].partition("@")
        if not (pid.isascii() and pid.isdecimal() and p.is_dir() and rest.rpartition(".")[0] == host) \
                or _alive(int(pid)):
            continue
        try:
            shutil.rmtree(p)
        except OSError as err:   # another user's folder, an immutable file: say so, do not claim it was removed
            if os.path.lexists(p):   # (gone anyway: a concurrent write removed it first)
                log.warning("could not remove %s, the staging folder of a bag write (pid %s) that was killed before "
                            "it finished (%s): remove it by hand", p, pid, err)
            continue
        log.warning("removed %s: the staging folder of a bag write (pid %s) that was killed before it finished",
                    p, pid)
        removed.append(p)
    return removed


def write_bag(dataset, out: str | Path, rate_hz: float = 10.0, progress: bool = True,
              image_topic: str = DEFAULT_IMAGE_TOPIC, camera_info_topic: str = DEFAULT_CAMERA_INFO_TOPIC) -> Path:
    """Write ``dataset`` (a :class:`~semcond_core.datasets.Dataset`) to a bag; returns the bag directory.

    Refuses to overwrite an existing bag. Frames keep the dataset's order. The bag is written in a hidden
    staging folder next to it and moved in place only when complete: a write that fails (an unreadable frame)
    or is interrupted leaves no bag behind (before, a valid-looking bag of the frames written so far, which
    ``bag eval`` scored as if complete and which made the rerun refuse with "exists already"). A staging folder
    left by a killed write (no cleanup runs on SIGKILL) is removed by the next write of the same bag
    (:func:`remove_stale_staging`).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from tqdm import tqdm

    bag_dir, storage = bag_dir_and_storage(out)
    if bag_dir.exists():
        raise InputError(f"bag {bag_dir} exists already; remove it or choose another --out")
    if len(dataset) == 0:
        raise DatasetError("the dataset has no frames to write")
    stamps = frame_stamps(len(dataset), rate_hz)
    m = _Msgs()
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    bag_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(bag_dir)
    staging = Path(tempfile.mkdtemp(prefix=staging_prefix(bag_dir.name), dir=bag_dir.parent))
    n_gt = 0
    writer = None
    try:   # a writer that cannot be made or opened (a path too long, a full disk) leaves no staging folder either
        writer = Writer(staging / bag_dir.name, version=Writer.VERSION_LATEST, storage_plugin=plugin)
        writer.open()
        c_info = writer.add_connection(camera_info_topic, CAMERA_INFO_TYPE, typestore=m.store)
        c_img = writer.add_connection(image_topic, IMAGE_TYPE, typestore=m.store)
        c_gt = writer.add_connection(GT_TOPIC, POSE_TYPE, typestore=m.store)
        for frame, ns in tqdm(list(zip(dataset, stamps)), desc="bag write", unit="frame", disable=not progress):
            img = frame.load_image()
            if (img.shape[1], img.shape[0]) != (frame.camera.width, frame.camera.height):
                raise DatasetError(f"frame {frame.name}: image is {img.shape[1]}x{img.shape[0]} but its camera is "
                                   f"{frame.camera.width}x{frame.camera.height}")
            writer.write(c_info, ns, m.serialize(m.camera_info(frame.camera, ns)))
            writer.write(c_img, ns, m.serialize(m.image(img, ns)))
            if frame.cam_from_world is not None:
                writer.write(c_gt, ns, m.serialize(m.pose_stamped(frame.cam_from_world, ns)))
                n_gt += 1
        writer.set_custom_data("semcond.rate_hz", f"{rate_hz:g}")
    except BaseException:
        try:
            if writer is not None and writer.storage is not None:   # opened: close its files before removing them
                writer.close()
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        raise
    writer.close()
    (staging / bag_dir.name).rename(bag_dir)
    staging.rmdir()
    log.info("wrote %d frames (%d with ground truth) at %g Hz to %s (%s)", len(dataset), n_gt, rate_hz,
             bag_dir, storage)
    return bag_dir


def cli_bag_write(args) -> int:
    """``semcond bag write DATASET --out BAG [--frames SEL] [--rate HZ]``."""
    from semcond_core.datasets import load_dataset

    ds = load_dataset(args.dataset, args.frames)
    bag = write_bag(ds, args.out, rate_hz=float(args.rate))
    print(f"bag: {bag} ({len(ds)} frames)")
    return 0


# --------------------------------------------------------------------------------------- reading

@dataclass
class BagSummary:
    """What the replay needs to know before it starts: topics, counts, ground truth, encoding."""

    path: Path
    topics: BagTopics
    num_images: int
    encoding: str                       # of the first image ("jpeg"/"png" format string for compressed)
    ground_truth: dict[int, Pose] = field(repr=False)  # image stamp ns → cam_from_world
    image_stamps: list[int] = field(repr=False, default_factory=list)

    @property
    def compressed(self) -> bool:
        return self.topics.image_type == COMPRESSED_TYPE


def summarize_bag(path: str | Path, require_ground_truth: bool = True, poses: Any = None) -> BagSummary:
    """Scan a bag completely (detects truncation up front), check its topics and image encoding and
    collect the ground truth: ``/ground_truth/pose`` at the image stamps, or with ``poses`` (a
    :class:`~semcond_core.datasets.bag_poses.BagPoseSource`) a motion-capture / odometry topic interpolated
    at them. Raises :class:`DatasetError` with a clear message on bad input."""
    bag = resolve_bag_path(path)
    reader = open_reader(bag)
    try:
        topics = find_topics(reader)
        require_image_topic(bag, topics)
        if poses is not None:
            topics = replace(topics, ground_truth=None)
        elif require_ground_truth and topics.ground_truth is None:
            raise DatasetError(f"bag {bag} has no ground truth ({GT_TOPIC}, geometry_msgs/msg/PoseStamped) to score "
                               f"against; its topics: {topics.describe()} (write one with `semcond bag write`)")
        store = typestore()
        gt: dict[int, Pose] = {}
        stamps: list[int] = []
        encoding = ""
        wanted = [t for t in (topics.image, topics.ground_truth) if t]
        for topic, msgtype, _, raw in iter_messages(reader, wanted, bag):
            try:
                if topic == topics.ground_truth:
                    msg = store.deserialize_cdr(raw, msgtype)
                    gt[stamp_to_ns(msg.header.stamp)] = pose_from_ros(msg.pose)
                    continue
                if not encoding:
                    msg = store.deserialize_cdr(raw, msgtype)
                    encoding = str(msg.format if msgtype == COMPRESSED_TYPE else msg.encoding)
                    camera_frame = str(msg.header.frame_id)
                    if msgtype == IMAGE_TYPE and encoding not in ENCODINGS:
                        raise DatasetError(f"bag {bag}: images on {topic} have encoding {encoding!r}, which the "
                                           f"localizer does not support; supported: {', '.join(ENCODINGS)}")
                stamps.append(header_stamp_ns(raw))
            except DatasetError:
                raise
            except Exception as err:
                raise DatasetError(f"bag {bag}: cannot decode a {msgtype} message on {topic}: {err} "
                                   "(truncated or corrupt)") from None
        if not stamps:
            raise DatasetError(f"bag {bag}: topic {topics.image} has no messages")
        if poses is not None:
            from semcond_core.datasets.bag_poses import camera_poses_from_topic

            gt = camera_poses_from_topic(reader, bag, poses, topics.all_topics, stamps, {camera_frame})
    finally:
        reader.close()
    return BagSummary(bag, topics, len(stamps), encoding, gt, stamps)


def header_stamp_ns(raw: bytes) -> int:
    """Header stamp of a serialized message whose first field is a std_msgs/Header (CDR, either endianness)."""
    if len(raw) < 12:
        raise DatasetError(f"serialized message of {len(raw)} bytes is too short to hold a header")
    little = raw[1] in (1, 3)  # encapsulation kind: CDR_LE = 0x0001, PL_CDR_LE = 0x0003
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def stream_bag(summary: BagSummary) -> Iterator[tuple[str, int, bytes]]:
    """("camera_info" | "image", header stamp ns, raw CDR bytes) in bag order, for publishing as is."""
    reader = open_reader(summary.path)
    try:
        wanted = [t for t in (summary.topics.image, summary.topics.camera_info) if t]
        for topic, _, _, raw in iter_messages(reader, wanted, summary.path):
            kind = "image" if topic == summary.topics.image else "camera_info"
            yield kind, header_stamp_ns(raw), raw
    finally:
        reader.close()


def read_bag_messages(path: str | Path, topic: str) -> list[tuple[int, Any]]:
    """All messages of one topic as (bag timestamp ns, rosbags message) — a small helper for tests/tools."""
    bag = resolve_bag_path(path)
    reader = open_reader(bag)
    try:
        store = typestore()
        return [(ts, store.deserialize_cdr(raw, msgtype)) for _, msgtype, ts, raw in iter_messages(reader, [topic], bag)]
    finally:
        reader.close()
