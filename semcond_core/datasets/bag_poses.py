"""Camera poses for a bag's images from a pose topic at its own rate (motion capture, odometry).

``semcond map align MAP --to bag:RUN --pose-topic /odom`` (and ``map build``) read the topic into a
:class:`~semcond_core.pose_stream.PoseStream`, interpolate it at each image's header stamp and move the pose
from the body the topic tracks to the camera:

* message types: ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``, ``TransformStamped`` and
  ``nav_msgs/Odometry`` (its ``pose``; the twist is not used);
* the body is the message's ``child_frame_id`` (``--pose-frame`` names it for the types without one);
* ``body_from_camera``: ``--body-from-camera "x y z qx qy qz qw"`` (the camera in the body, the order of
  ``static_transform_publisher``) when given; identity when the body *is* the images' ``header.frame_id``;
  else the chain of static transforms in the bag's ``/tf_static`` from the body to that frame. Without one
  the load fails and says what to pass — an unknown lever arm or mount rotation would bias every pose.
"""
from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError, InputError
from ..pose_stream import PoseStream
from ..types import Pose

log = logging.getLogger(__name__)

TF_STATIC_TOPIC = "/tf_static"
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"
#: message type → (attribute path to the geometry, whether it is a Transform (translation/rotation) not a Pose)
POSE_TOPIC_TYPES: dict[str, tuple[tuple[str, ...], bool]] = {
    "geometry_msgs/msg/PoseStamped": (("pose",), False),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (("pose", "pose"), False),
    "nav_msgs/msg/Odometry": (("pose", "pose"), False),
    "geometry_msgs/msg/TransformStamped": (("transform",), True),
}


@dataclass(frozen=True)
class BagPoseSource:
    """Where a bag's camera poses come from when they are not ``/ground_truth/pose`` at the image stamps."""

    topic: str
    time_offset_s: float = 0.0            # pose clock − image clock: the pose of an image at t is read at t + offset
    max_gap_s: float = 0.1                # no pose for an image between samples further apart than this
    pose_frame: str | None = None         # the body the poses are of, for message types that do not say
    body_from_camera: Pose | None = None  # the camera in the body (overrides /tf_static)

    def __post_init__(self) -> None:
        if not np.isfinite(self.time_offset_s):
            raise InputError(f"--pose-time-offset must be a finite number of seconds, got {self.time_offset_s}")
        if not (self.max_gap_s > 0 and np.isfinite(self.max_gap_s)):
            raise InputError(f"--max-pose-gap must be a positive number of seconds, got {self.max_gap_s}")


def parse_transform(text: str) -> Pose:
    """``"x y z qx qy qz qw"`` (``static_transform_publisher`` order: the child in the parent) → ``parent_from_child``."""
    try:
        v = [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        v = []
    if len(v) != 7 or not np.all(np.isfinite(v)):
        raise InputError(f"--body-from-camera takes seven numbers 'x y z qx qy qz qw', got {text!r}")
    q = np.array([v[6], v[3], v[4], v[5]])
    n = float(np.linalg.norm(q))
    if n < 1e-6:
        raise InputError(f"--body-from-camera: the quaternion ({v[3]} {v[4]} {v[5]} {v[6]}) has zero length")
    return Pose.from_qt(q / n, v[:3])


def pose_source_from_args(args: Any) -> BagPoseSource | None:
    """The ``--pose-topic`` options of ``map build`` / ``map align`` (None without ``--pose-topic``)."""
    topic = getattr(args, "pose_topic", None)
    extrinsic = getattr(args, "body_from_camera", None)
    if topic is None:
        given = [f for f, v in (("--pose-frame", getattr(args, "pose_frame", None)), ("--body-from-camera", extrinsic),
                                ("--pose-time-offset", getattr(args, "pose_time_offset", 0.0) or None))
                 if v is not None]
        if given:
            raise InputError(f"{', '.join(given)} needs --pose-topic (the bag topic the poses come from)")
        return None
    return BagPoseSource(topic, float(args.pose_time_offset), float(args.max_pose_gap), args.pose_frame or None,
                         parse_transform(extrinsic) if extrinsic is not None else None)


def _parent_from_child(position: Any, orientation: Any, what: str) -> Pose:
    """:func:`~.bag.parent_from_child`, its error naming the message (``what``) as a :class:`DatasetError`."""
    from .bag import ConversionError, parent_from_child

    try:
        return parent_from_child(position, orientation)
    except ConversionError as err:
        raise DatasetError(f"{what}: {err}") from None


def _geometry(msg: Any, msgtype: str) -> tuple[Any, Any]:
    path, is_transform = POSE_TOPIC_TYPES[msgtype]
    g = msg
    for attr in path:
        g = getattr(g, attr)
    return (g.translation, g.rotation) if is_transform else (g.position, g.orientation)


def read_pose_stream(reader: Any, bag: Path, source: BagPoseSource, all_topics: dict[str, str]) -> PoseStream:
    """The ``source.topic`` messages of an opened bag as a stream of ``world_from_body`` poses."""
    from .bag import iter_messages, stamp_to_ns, typestore

    msgtype = all_topics.get(source.topic)
    if msgtype is None:
        pose_like = [f"{t} ({ty})" for t, ty in sorted(all_topics.items()) if ty in POSE_TOPIC_TYPES]
        raise DatasetError(f"bag {bag} has no topic {source.topic}; its pose topics: "
                           f"{', '.join(pose_like) or 'none'}")
    if msgtype not in POSE_TOPIC_TYPES:
        raise DatasetError(f"bag {bag}: {source.topic} is {msgtype}; --pose-topic takes "
                           f"{', '.join(sorted(POSE_TOPIC_TYPES))}")
    store = typestore()
    stamps, rots, pos = [], [], []
    frames: set[str] = set()
    children: set[str] = set()
    for _, _, _, raw in iter_messages(reader, [source.topic], bag):
        try:
            msg = store.deserialize_cdr(raw, msgtype)
        except Exception as err:
            raise DatasetError(f"bag {bag}: cannot decode a {msgtype} message on {source.topic}: {err}") from None
        ns = stamp_to_ns(msg.header.stamp)
        p = _parent_from_child(*_geometry(msg, msgtype), f"bag {bag}: {source.topic} at {ns} ns")
        stamps.append(ns)
        rots.append(p.R)
        pos.append(p.t)
        frames.add(str(msg.header.frame_id))
        children.add(str(getattr(msg, "child_frame_id", "") or ""))
    if not stamps:
        raise DatasetError(f"bag {bag}: {source.topic} has no messages")
    if len(frames) > 1 or len(children) > 1:
        raise DatasetError(f"bag {bag}: {source.topic} mixes frames ({', '.join(sorted(frames))} → "
                           f"{', '.join(sorted(children))}); record one body per topic")
    child = children.pop()
    if source.pose_frame and child and source.pose_frame != child:
        raise InputError(f"--pose-frame {source.pose_frame}: {source.topic}'s messages say their child frame is "
                         f"{child}")
    return PoseStream.from_samples(stamps, rots, pos, frames.pop(), source.pose_frame or child)


def read_static_transforms(reader: Any, bag: Path) -> dict[tuple[str, str], Pose]:
    """``(parent, child) → parent_from_child`` from the bag's ``/tf_static`` (empty when it has none)."""
    from .bag import iter_messages, typestore

    conns = [c for c in reader.connections if c.topic == TF_STATIC_TOPIC and c.msgtype == TF_MESSAGE_TYPE]
    if not conns:
        return {}
    store = typestore()
    out: dict[tuple[str, str], Pose] = {}
    for _, _, _, raw in iter_messages(reader, [TF_STATIC_TOPIC], bag):
        msg = store.deserialize_cdr(raw, TF_MESSAGE_TYPE)
        for tr in msg.transforms:
            key = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
            out[key] = _parent_from_child(tr.transform.translation, tr.transform.rotation,
                                          f"bag {bag}: /tf_static {key[0]} → {key[1]}")
    return out


def chain(static: dict[tuple[str, str], Pose], a: str, b: str) -> Pose | None:
    """``a_from_b`` through the static transforms (either direction), or None when they do not connect."""
    a, b = a.lstrip("/"), b.lstrip("/")
    edges: dict[str, list[tuple[str, Pose]]] = {}
    for (parent, child), p in static.items():
        edges.setdefault(parent, []).append((child, p))
        edges.setdefault(child, []).append((parent, p.inverse()))
    seen = {a: Pose.identity()}
    todo = deque([a])
    while todo:
        f = todo.popleft()
        if f == b:
            return seen[f]
        for g, f_from_g in edges.get(f, []):
            if g not in seen:
                seen[g] = seen[f] @ f_from_g
                todo.append(g)
    return None


def body_from_camera(source: BagPoseSource, stream: PoseStream, camera_frame: str,
                     static: dict[tuple[str, str], Pose], bag: Path) -> tuple[Pose, str]:
    """The camera in the tracked body and where it came from (see the module doc)."""
    if source.body_from_camera is not None:
        return source.body_from_camera, "--body-from-camera"
    body = stream.body_frame
    if not body:
        log.warning("bag %s: %s names no child frame: its poses are taken as the camera's own (%s); pass "
                    "--pose-frame or --body-from-camera if they are of another body", bag, source.topic,
                    camera_frame or "the images' frame")
        return Pose.identity(), "the topic's poses are the camera's"
    if body.lstrip("/") == camera_frame.lstrip("/"):
        return Pose.identity(), f"the topic tracks {body}, the images' frame"
    found = chain(static, body, camera_frame) if camera_frame else None
    if found is None:
        raise DatasetError(
            f"bag {bag}: {source.topic} tracks {body} but the images are in frame {camera_frame or '(none)'}, and the "
            f"bag's {TF_STATIC_TOPIC} does not connect them: pass --body-from-camera 'x y z qx qy qz qw' (the camera "
            f"in {body}), or --pose-frame {camera_frame or 'FRAME'} if the poses are the camera's")
    return found, f"{TF_STATIC_TOPIC} {body} → {camera_frame}"


def camera_poses_from_topic(reader: Any, bag: Path, source: BagPoseSource, all_topics: dict[str, str],
                            stamps: list[int], camera_frames: set[str]) -> dict[int, Pose]:
    """Image stamp → ``cam_from_world`` from ``source.topic`` for the images at ``stamps`` (whose header frames
    are ``camera_frames``) of an opened bag; images without one are counted in a warning, none at all is an error."""
    from ..pose_stream import describe_missing

    stream = read_pose_stream(reader, bag, source, all_topics)
    frames = {f.lstrip("/") for f in camera_frames}
    if len(frames) > 1:
        raise DatasetError(f"bag {bag}: the images name {len(frames)} frames ({', '.join(sorted(frames))})")
    camera_frame = frames.pop() if frames else ""
    extrinsic, how = body_from_camera(source, stream, camera_frame, read_static_transforms(reader, bag), bag)
    poses, missing = stream.camera_poses(stamps, extrinsic, int(round(source.time_offset_s * 1e9)),
                                         int(round(source.max_gap_s * 1e9)))
    found = {ns: p for ns, p in zip(stamps, poses) if p is not None}
    span = float(stream.stamps_ns[-1] - stream.stamps_ns[0])
    rate = (len(stream) - 1) / span * 1e9 if span > 0 else 0.0
    log.info("bag %s: poses of %d/%d images from %s (%d samples, %.1f Hz, in %s; camera in the body: %s)", bag,
             len(found), len(stamps), source.topic, len(stream), rate, stream.frame_id or "?", how)
    if missing:
        log.warning("bag %s: no pose from %s for %s (--max-pose-gap %.3g s, --pose-time-offset %.3g s)", bag,
                    source.topic, describe_missing(missing, len(stamps)), source.max_gap_s, source.time_offset_s)
    if stamps and not found:
        raise DatasetError(f"bag {bag}: {source.topic} gives no image a pose ({describe_missing(missing, len(stamps))});"
                           " check --pose-time-offset and --max-pose-gap")
    return found
