"""The ``localizer`` ROS 2 node: camera images in, camera pose in the map frame out.

Run it as ``ros2 run semcond_ros localizer --ros-args -p map:=DIR`` (or the ``localizer`` console
script, or ``python -m semcond_ros.localizer_node``); ``localizer --help`` lists the parameters.

Data flow: the image subscription takes the serialized bytes (``raw_image``; :mod:`semcond_ros.raw_image` reads
the fields, the pixels stay a view of the bytes, no deserialization copy), the callback only converts them
(zero-copy for bgr8/mono8) and stores the frame as the latest frame (a bounded queue that drops the oldest
frame, counted); a worker thread extracts
features (recent frames' features stay in a small LRU cache), localizes against the map, verifies the
pose (``semcond_core.verification``; a refusal is a failure with its reason), lets the last published pose
— the tracking prior — pick the place of an ambiguous frame (weighing the place it predicts too,
``semcond_core.prior_hypothesis``, parameter ``prior_hypotheses``), and gates the pose against that prior and the
time elapsed (``semcond_core.gating``: an implausible jump is held back until ``confirm_frames`` consistent
frames confirm it; ``semcond_core.tracking`` runs these steps), and publishes. The ``relocalize`` service (std_srvs/Trigger) forgets the prior. With
``overlap`` the worker only extracts and a second thread localizes and publishes, handing frames over
through a one-slot :class:`~semcond_ros.handoff.Handoff` (extraction of frame t+1 overlaps matching of t).

Topics (relative names, so namespaces and remaps work):

* in: ``image`` (sensor_msgs/Image), ``camera_info`` (sensor_msgs/CameraInfo), optionally
  ``compressed_topic`` (sensor_msgs/CompressedImage);
* out: ``pose`` (geometry_msgs/PoseStamped) and ``pose_with_covariance``
  (PoseWithCovarianceStamped) in ``map_frame``, stamped with the image's stamp, only when the frame
  was localized; ``~/frame_status`` (diagnostic_msgs/DiagnosticArray, one per processed frame,
  stamped with the image stamp: level OK = localized, WARN = not, with reason, inliers and timings);
  ``/diagnostics`` once per second; TF map → camera when ``tf2_ros`` is importable.

Exit codes: 0 after SIGINT/SIGTERM, 2 when the map is missing or unusable (one line on stderr), also for
an unexpected exception at start-up (one line; ``--ros-args --log-level debug`` adds the traceback).

Hostile inputs: frames are shrunk to the processing size before extraction and frames above the hard
bound refused unread (:mod:`semcond_core.frame_policy`); CameraInfo is checked against the images
(:mod:`semcond_core.camera_check`); problems are logged per input and reason
(:mod:`semcond_core.log_throttle`).
"""
from __future__ import annotations

import signal
import sys
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

NODE_NAME = "localizer"

#: name → (default, description). Integers use 0 for "not set", strings "".
PARAMETERS: dict[str, tuple[Any, str]] = {
    "map": ("", "map bundle directory (semcond map build); required"),
    "device": ("auto", "cpu | cuda | auto"),
    "precision": ("fp32", "fp32 | bf16 | fp16"),
    "max_keypoints": (0, "keypoints per query image; 0 = the map's setting"),
    "retrieval_k": (10, "map images retrieved per query"),
    "matching": ("segments", "2D-3D matching: segments (per-image MNN against the retrieved images' keypoints "
                             "with 3D points, one GEMM) | union (one MNN over them) | points (one descriptor per "
                             "map point) | per_image (all keypoints)"),
    "runtime": ("auto", "CNN runtime on the CPU: auto (OpenVINO when installed, else torch) | torch | openvino"),
    "semantic_precision": ("auto", "semantic backbone on OpenVINO: auto (bf16 on native-bf16 CPUs) | fp32 | bf16"),
    "ransac_max_error": (12.0, "PnP RANSAC inlier threshold in pixels"),
    "min_inliers": (30, "PnP inliers needed to report a pose"),
    "max_rate_hz": (0.0, "process at most this many frames per second; 0 = as fast as possible"),
    "image_topic": ("image", "sensor_msgs/Image input"),
    "camera_info_topic": ("camera_info", "sensor_msgs/CameraInfo input; without it the map's camera is used"),
    "compressed_topic": ("", "sensor_msgs/CompressedImage input; empty = off"),
    "qos": ("sensor_data", "input QoS: sensor_data (best effort, matches any publisher) | reliable"),
    "map_frame": ("map", "frame_id of the published poses"),
    "camera_frame": ("", "child frame of the TF map→camera; empty = the image header's frame_id"),
    "queue_size": (1, "frames waiting for the worker; when full the oldest is dropped (counted)"),
    "overlap": (False, "extract frame t+1 in one thread while frame t is matched and solved in another "
                       "(raises throughput when frames arrive faster than they are processed; bench overlap)"),
    "feature_cache_size": (16, "recent frames whose features are kept (LRU)"),
    "publish_tf": (True, "broadcast TF map→camera when tf2_ros is available"),
    "warmup": (True, "at start-up: one extraction + localization of a noise image, map features read "
                     "(first-call overhead out of the first frames)"),
    "num_threads": (0, "torch CPU threads; 0 = torch's default"),
    "max_image_side": (0, "frames with a longer side are shrunk to it before extraction (intrinsics scaled "
                          "exactly); 0 = the map images' long side"),
    "max_principal_point_offset": (0.25, "camera_info whose principal point is farther than this fraction of "
                                         "the image side from the centre is refused (0.5 = anywhere inside)"),
    "verify": (True, "verify every pose before publishing (competing hypotheses; refusals are failures)"),
    "gate": (True, "hold back poses inconsistent with the last published one and the time elapsed"),
    "max_speed_mps": (2.0, "gate: fastest plausible camera motion, metres per second"),
    "max_angular_dps": (120.0, "gate: fastest plausible camera rotation, degrees per second"),
    "confirm_frames": (3, "gate: consecutive mutually consistent held poses that confirm a relocation"),
    "disambiguate": (True, "gate: publish the one place of an ambiguous frame that is consistent with the prior"),
    "max_prior_age_s": (3.0, "gate: disambiguate only while the last pose accepted on its own evidence is this "
                             "recent (image stamps, seconds)"),
    "prior_hypotheses": (True, "for a frame refused as ambiguous while the prior is recent, weigh the place the prior "
                               "predicts too (whole-map points matched around the constant-velocity prediction)"),
    "raw_image": (True, "read sensor_msgs/Image from its serialized bytes (pixels a view of them, no deserialization "
                        "copy: semcond_ros.raw_image); false = rclpy's deserialization"),
    "profile": (False, "debug: per-frame timestamps of the frame path in ~/frame_status (prof_* keys, "
                       "semcond_ros.frame_clock; benchmarks/node_profile.py)"),
    "prior_retrieval": (False, "retrieve the map images near the last published pose instead of by appearance "
                               "(unsafe with repeated structure: the other places go unseen by the verification)"),
}

#: the executor's wait when nothing arrives: each idle turn of rclpy's executor costs ~0.8 ms of CPU (10 turns a
#: second took 8 ms/s of an idle node, competing with other nodes' extraction); a stop request (SIGINT/SIGTERM) is
#: seen within this time
SPIN_TIMEOUT_S = 0.5

#: map images whose features the warm-up reads into memory (the bundle's LRU keeps up to 64 by default)
WARMUP_PRELOAD_MAX = 64

USAGE = f"""usage: localizer [--help] --ros-args -p map:=MAP_DIR [-p NAME:=VALUE ...]

ROS 2 visual localizer (semcond): subscribes to `image` + `camera_info`, publishes `pose`,
`pose_with_covariance` (frame `map`), `~/frame_status`, `/diagnostics`; service `relocalize`.

parameters:
""" + "\n".join(f"  {k:<20} {v[1]} (default: {v[0]!r})" for k, v in PARAMETERS.items()) + """

exit codes: 0 on SIGINT/SIGTERM, 2 when the map is missing or unusable.
"""


class StartupError(Exception):
    """A problem that stops the node before it runs (exit code 2, one line on stderr)."""


@dataclass
class Frame:
    stamp: Any                 # builtin_interfaces/Time of the image
    stamp_ns: int
    frame_id: str
    image: np.ndarray          # uint8 BGR or grey, at the processing size (frame_policy)
    received: float            # time.monotonic() at receipt
    key: tuple                 # feature-cache key
    original_size: tuple[int, int] = (0, 0)  # (width, height) as received, before shrinking
    clock: Any = None                        # FrameClock with the ``profile`` parameter (frame_clock.py)


@dataclass
class Stats:
    """Counters and rolling windows for /diagnostics (guarded by ``lock``)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    received: int = 0
    processed: int = 0
    localized: int = 0
    failed: int = 0
    dropped: int = 0
    rate_skipped: int = 0
    errors: int = 0
    malformed: int = 0
    malformed_by_reason: dict[str, int] = field(default_factory=dict)
    camera_info_malformed: int = 0
    latencies_ms: deque = field(default_factory=lambda: deque(maxlen=200))
    inliers: deque = field(default_factory=lambda: deque(maxlen=50))
    stage_ms: dict[str, deque] = field(default_factory=dict)
    last_reason: str = ""
    last_success: bool = False
    refused_by_kind: dict[str, int] = field(default_factory=dict)   # verification refusals (verification.py)
    gate_held: int = 0
    gate_relocated: int = 0
    disambiguated_by_prior: int = 0
    prior_hypothesis: int = 0          # of those, published once the prior-guided hypothesis was weighed

    def count_malformed(self, reason: str) -> None:
        with self.lock:
            self.malformed += 1
            self.malformed_by_reason[reason] = self.malformed_by_reason.get(reason, 0) + 1


def refusal_kind(reason: str) -> str:
    """The verification refusal kind a failure reason starts with (``ambiguous``, …), or ''."""
    from semcond_core.verification import REFUSAL_KINDS

    head = (reason or "").split(":", 1)[0].strip()
    return head if head in REFUSAL_KINDS else ""


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else float("nan")


class LRU:
    def __init__(self, size: int) -> None:
        self.size = max(0, int(size))
        self._d: OrderedDict = OrderedDict()

    def get(self, key):
        if key in self._d:
            self._d.move_to_end(key)
            return self._d[key]
        return None

    def put(self, key, value) -> None:
        if self.size == 0:
            return
        self._d[key] = value
        self._d.move_to_end(key)
        while len(self._d) > self.size:
            self._d.popitem(last=False)

    def __len__(self) -> int:
        return len(self._d)


def _map_camera(localizer: Any):
    """The map's first camera (fallback intrinsics), whatever attribute the localizer keeps it in."""
    for attr in ("map", "bundle", "map_bundle"):
        bundle = getattr(localizer, attr, None)
        cams = getattr(bundle, "cameras", None)
        if cams:
            return cams[0]
    cam = getattr(localizer, "camera", None)
    return cam


def _map_consistency(localizer: Any) -> dict:
    """The map's own consistency (:meth:`semcond_core.mapbundle.MapBundle.consistency`), computed now when the
    localizer's verification adds it to the covariance: ``{}`` otherwise, else what the diagnostics report."""
    vcfg = getattr(getattr(localizer, "config", None), "verification", None)
    bundle = _bundle(localizer)
    if not getattr(vcfg, "enabled", False) or getattr(vcfg, "consistency", None) is None or \
            not hasattr(bundle, "consistency"):
        return {}
    from semcond_core.map_consistency import describe, floor_warns

    s = bundle.consistency(vcfg.consistency).summary()
    median = s["rotation_deg_median"]
    return {"images_checked": s["images_checked"],
            "map_consistency_deg": "n/a" if median is None else f"{median:.3f}",
            "covariance_floor_deg": f"{s['floor_rotation_deg']:.3f}",
            "line": describe(s) + ("; the published covariance carries it as a floor" if s["images_checked"] else
                                   "; the published covariance has no map floor"),
            "warn": floor_warns(s)}


def _map_frame(localizer: Any) -> str:
    """What frame/units the map's poses are in (``up to scale ...`` for an SfM map that was not aligned)."""
    from semcond_core.alignment import describe_frame

    for attr in ("map", "bundle", "map_bundle"):
        meta = getattr(getattr(localizer, attr, None), "meta", None)
        if isinstance(meta, dict):
            return describe_frame(meta)
    return "unknown"


def publish_pose(pub_pose: Any, pub_pose_cov: Any, result: Any, frame_id: str, stamp: Any, clock: Any = None) -> bool:
    """Publish a localized ``result`` on ``pose`` and, when it has a covariance, on ``pose_with_covariance``;
    True when the latter went out. A localizer configured with ``covariance="none"`` has none: the topic then
    stays silent rather than claim a made-up certainty, and the profile ``clock`` (``~/frame_status``
    ``prof_*``) gets ``pose_cov_published`` only for a message that was sent (before, for every pose)."""
    from . import conversions as conv

    pub_pose.publish(conv.pose_stamped_msg(result.pose, frame_id, stamp))
    if clock is not None:
        clock.mark("pose_published")
    if result.covariance is None:
        return False
    pub_pose_cov.publish(conv.pose_with_covariance_msg(result.pose, result.covariance, frame_id, stamp))
    if clock is not None:
        clock.mark("pose_cov_published")
    return True


def _make_node_class():
    """Build the Node subclass (imports rclpy only when the node is actually run)."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy, qos_profile_sensor_data
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image
    from std_srvs.srv import Trigger

    from semcond_core import frame_policy
    from semcond_core.camera_check import CameraCheckConfig, CameraSelector
    from semcond_core.errors import MapError, SemcondError
    from semcond_core.log_throttle import KeyedThrottle, message_kind
    from semcond_core.prior_hypothesis import helped as prior_helped

    from . import conversions as conv
    from . import raw_image
    from .frame_clock import FrameClock, GcMeter
    from .handoff import Handoff

    class LocalizerNode(Node):
        def __init__(self) -> None:
            super().__init__(NODE_NAME)
            for name, (default, desc) in PARAMETERS.items():
                self.declare_parameter(name, default, ParameterDescriptor(description=desc))
            p = {name: self.get_parameter(name).value for name in PARAMETERS}
            self.params = p
            if not p["map"]:
                raise StartupError("no map given: pass --ros-args -p map:=MAP_DIR (build one with `semcond map build`)")
            if p["qos"] not in ("sensor_data", "reliable"):
                raise StartupError(f"parameter qos must be sensor_data or reliable, got {p['qos']!r}")
            if int(p["queue_size"]) < 1:
                raise StartupError(f"parameter queue_size must be ≥ 1, got {p['queue_size']}")
            if int(p["num_threads"]) > 0:
                import torch

                torch.set_num_threads(int(p["num_threads"]))
            try:
                from semcond_core.gating import GateConfig, PoseGate
                from semcond_core.localization import Localizer, LocalizerConfig
                from semcond_core.verification import VerificationConfig

                cfg = LocalizerConfig(retrieval_k=int(p["retrieval_k"]), ransac_max_error=float(p["ransac_max_error"]),
                                      min_inliers=int(p["min_inliers"]),
                                      max_keypoints=int(p["max_keypoints"]) or None,
                                      device=str(p["device"]), precision=str(p["precision"]),
                                      verification=VerificationConfig(enabled=bool(p["verify"])),
                                      matching=str(p["matching"]), runtime=str(p["runtime"]),
                                      semantic_precision=str(p["semantic_precision"]))
                self.gate = PoseGate(GateConfig(enabled=bool(p["gate"]), max_speed_mps=float(p["max_speed_mps"]),
                                                max_angular_dps=float(p["max_angular_dps"]),
                                                confirm_frames=int(p["confirm_frames"]),
                                                disambiguate=bool(p["disambiguate"]),
                                                max_prior_age_s=float(p["max_prior_age_s"])))
                self.localizer = Localizer.from_map(p["map"], cfg)
            except ValueError as err:
                raise StartupError(f"invalid gating parameter: {err}") from None
            except MapError as err:
                raise StartupError(str(err)) from None
            except SemcondError as err:
                raise StartupError(f"cannot start the localizer with map {p['map']}: {err}") from None
            self.map_camera = _map_camera(self.localizer)
            if int(p["max_image_side"]) < 0:
                raise StartupError(f"parameter max_image_side must be ≥ 0, got {p['max_image_side']}")
            self.max_side = frame_policy.processing_side(getattr(_bundle(self.localizer), "cameras", None) or
                                                         ([self.map_camera] if self.map_camera else []),
                                                         int(p["max_image_side"]))
            self.cameras = CameraSelector(self.map_camera, CameraCheckConfig(
                max_principal_offset=float(p["max_principal_point_offset"])))
            self.throttle = KeyedThrottle(5.0)  # per (input, reason): every kind is logged at least once
            self.map_frame = _map_frame(self.localizer)
            if self.map_frame.startswith("up to scale"):
                self.get_logger().warning(f"map {p['map']} is {self.map_frame}; `semcond map align` gives it a frame")
            elif "MAY BE WRONG" in self.map_frame or "PARTIAL" in self.map_frame:
                self.get_logger().warning(f"map {p['map']}: {self.map_frame}")
            self.map_consistency = _map_consistency(self.localizer)     # the covariance floor, before any frame
            if self.map_consistency:     # the median is over the images checked (the floor drops gross ones)
                log_line = self.get_logger().warning if self.map_consistency["warn"] else self.get_logger().info
                log_line(self.map_consistency["line"])
            self.stats = Stats()
            self.queue: deque[Frame] = deque(maxlen=int(p["queue_size"]))
            self.cond = threading.Condition()
            self.stop_event = threading.Event()
            self.features = LRU(int(p["feature_cache_size"]))
            self.prior_lock = threading.Lock()
            from semcond_core.tracking import Tracker

            from semcond_core.prior_hypothesis import PriorSourceConfig

            self.tracker = Tracker(self.localizer, self.gate, self.prior_lock,  # prior: the gate's
                                   prior_retrieval=bool(p["prior_retrieval"]),
                                   prior_hypotheses=PriorSourceConfig() if p["prior_hypotheses"] else None)
            self._warned_map_camera = False
            self._agreement_checked = None   # the last CameraInfo camera compared with the map's estimate
            self._last_accept = 0.0
            self._last_diag = (time.monotonic(), 0, 0)
            self.gc_meter = GcMeter() if p["profile"] else None

            if p["warmup"]:
                self._warmup()

            # outputs
            out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
            self.pub_pose = self.create_publisher(PoseStamped, "pose", out_qos)
            self.pub_pose_cov = self.create_publisher(PoseWithCovarianceStamped, "pose_with_covariance", out_qos)
            self.pub_status = self.create_publisher(DiagnosticArray, "~/frame_status", QoSProfile(depth=50))
            self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(depth=10))
            self.tf = None
            if p["publish_tf"]:
                try:
                    from tf2_ros import TransformBroadcaster  # type: ignore[import-not-found]

                    self.tf = TransformBroadcaster(self)
                except ImportError:
                    self.get_logger().info("tf2_ros is not installed: no TF broadcast (poses are still published)")
            self._msgs = (DiagnosticArray, DiagnosticStatus, KeyValue)
            self._stamp_msg = lambda sec, nanosec: Time(sec=sec, nanosec=nanosec)
            self._conv = conv

            # inputs
            in_qos = qos_profile_sensor_data if p["qos"] == "sensor_data" else \
                QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
            self.create_subscription(CameraInfo, p["camera_info_topic"], self._on_camera_info, in_qos)
            if p["raw_image"]:   # the serialized bytes; parsed in _on_image_raw (semcond_ros/raw_image.py)
                self.create_subscription(Image, p["image_topic"], self._on_image_raw, in_qos, raw=True)
            else:
                self.create_subscription(Image, p["image_topic"], self._on_image_msg, in_qos)
            if p["compressed_topic"]:
                self.create_subscription(CompressedImage, p["compressed_topic"], self._on_compressed, in_qos)
            self.create_service(Trigger, "relocalize", self._on_relocalize)
            self.create_timer(1.0, self._publish_diagnostics)
            self.handoff = Handoff() if p["overlap"] else None
            self.worker = threading.Thread(target=self._work, name="localizer-worker", daemon=True)
            self.worker.start()
            self.match_worker = None
            if self.handoff is not None:   # second stage: matching, PnP, publishing (semcond_ros/handoff.py)
                self.match_worker = threading.Thread(target=self._work_localize, name="localizer-match",
                                                     daemon=True)
                self.match_worker.start()
            self.get_logger().info(
                f"ready: map {p['map']} ({len(getattr(_bundle(self.localizer), 'names', ()) or ())} images), "
                f"listening on {self.resolve_topic_name(p['image_topic'])}")

        # ---------------------------------------------------------------- start-up helpers
        def _warmup(self) -> None:
            extract = getattr(self.localizer, "extract", None)
            cam = self.map_camera
            if extract is None:
                return
            w, h = (cam.width, cam.height) if cam is not None else (640, 480)
            try:
                rng = np.random.default_rng(0)
                img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
                feats = extract(img)
                bundle = _bundle(self.localizer)
                for i in range(min(len(getattr(bundle, "names", ()) or ()), WARMUP_PRELOAD_MAX)):
                    bundle.features(i)  # read the map's features now, not during the first frames
                if hasattr(self.localizer, "prepare_matching"):
                    self.localizer.prepare_matching(WARMUP_PRELOAD_MAX)  # the matcher's per-image state
                if self.params["verify"] and hasattr(self.localizer, "map_points"):
                    self.localizer.map_points()  # the whole-map index of the verification, once
                if self.params["verify"] and hasattr(bundle, "parallax_deg"):
                    bundle.parallax_deg(np.zeros(0, np.int64))  # the map points' parallax (low_parallax), once
                if cam is not None and hasattr(self.localizer, "localize_features"):
                    self.localizer.localize_features(feats, cam)  # first-call costs of matching and PnP
            except Exception as err:  # a warm-up failure is not fatal; real frames will report it
                self.get_logger().warning(f"warm-up failed: {err}")

        # ---------------------------------------------------------------- callbacks (executor thread)
        def _malformed(self, what: str, err: Exception, action: str = "dropping") -> None:
            reason = getattr(err, "reason", type(err).__name__)
            self.stats.count_malformed(reason)
            suppressed = self.throttle.allow((what, reason, message_kind(str(err))))
            if suppressed is not None:
                self.get_logger().warning(f"{action} malformed {what} ({reason}): {err}"
                                          f"{KeyedThrottle.suffix(suppressed)}")

        def _on_camera_info(self, msg) -> None:
            try:
                self.cameras.offer(self._conv.camera_from_info(msg))
            except Exception as err:
                with self.stats.lock:
                    self.stats.camera_info_malformed += 1
                self._malformed("camera_info", err)

        def _on_image_raw(self, buf: bytes, info) -> None:   # two parameters: rclpy passes the MessageInfo
            t_ns = time.time_ns()
            try:
                msg = raw_image.parse_image(buf, self._stamp_msg)
            except raw_image.RawFormatError:   # not a layout read there: rclpy's deserialization decides
                try:
                    msg = deserialize_message(buf, Image)
                except Exception as err:
                    with self.stats.lock:
                        self.stats.received += 1
                    self._malformed("image", conv.ConversionError("serialization", f"cannot deserialize: {err}"))
                    return
            self._on_image(msg, info, t_ns)

        def _on_image_msg(self, msg, info) -> None:
            self._on_image(msg, info, time.time_ns())

        def _on_image(self, msg, info=None, t_ns: int = 0) -> None:
            """``info``: the rclpy MessageInfo (DDS timestamps), ``t_ns``: ``time.time_ns()`` at the callback's entry
            (with ``profile``: how long the frame took from the publisher to here)."""
            self._accept(msg, lambda m: frame_policy.prepare_image_message(m, self.max_side, conv.image_msg_to_bgr),
                         "image", info, t_ns)

        def _on_compressed(self, msg) -> None:
            self._accept(msg, lambda m: frame_policy.prepare_compressed(m, self.max_side), "compressed image")

        def _accept(self, msg, convert, what: str, info=None, t_ns: int = 0) -> None:
            clock = FrameClock() if self.gc_meter is not None else None
            if clock is not None and info:   # DDS write (publisher) and receipt → the callback (system clock)
                clock.before = {"source_to_callback": (t_ns - int(info["source_timestamp"])) * 1e-6,
                                "receipt_to_callback": (t_ns - int(info["received_timestamp"])) * 1e-6}
            now = time.monotonic()
            with self.stats.lock:
                self.stats.received += 1
            rate = float(self.params["max_rate_hz"])
            if rate > 0 and now - self._last_accept < 1.0 / rate:
                with self.stats.lock:
                    self.stats.rate_skipped += 1
                return
            try:
                prepared = convert(msg)  # shrunk to the processing size; huge frames refused unread
            except Exception as err:
                self._malformed(what, err)
                return
            self._last_accept = now
            stamp_ns = self._conv.stamp_to_ns(msg.header.stamp)
            image = prepared.image
            frame = Frame(msg.header.stamp, stamp_ns, msg.header.frame_id, image, now,
                          (stamp_ns, msg.header.frame_id, image.shape, prepared.original_size),
                          prepared.original_size, clock)
            if clock is not None:
                clock.mark("converted")
            with self.cond:
                if len(self.queue) == self.queue.maxlen:
                    with self.stats.lock:
                        self.stats.dropped += 1
                self.queue.append(frame)
                self.cond.notify()
            if clock is not None:
                clock.mark("queued")

        def _on_relocalize(self, request, response):
            with self.prior_lock:
                had = self.gate.prior is not None
                self.gate.reset()
            response.success = True
            response.message = "tracking prior cleared" if had else "no tracking prior was set"
            self.get_logger().info(f"relocalize: {response.message}")
            return response

        # ---------------------------------------------------------------- worker thread
        def _camera_for(self, frame: Frame):
            """(camera at the frame's processing size, note): the CameraInfo checked against the image as
            received (refusals counted), then scaled exactly like the frame was shrunk."""
            w, h = frame.original_size if frame.original_size[0] > 0 else frame.image.shape[1::-1]
            choice = self.cameras.select(int(w), int(h))
            if choice.refused is not None:
                with self.stats.lock:
                    self.stats.camera_info_malformed += 1
                self._malformed("camera_info", choice.refused, action="refusing")
            if choice.source == "map" and self.cameras.current is None and not self._warned_map_camera:
                self._warned_map_camera = True
                self.get_logger().info("no camera_info received yet: using the map's camera intrinsics")
            if choice.source == "camera_info" and choice.camera != self._agreement_checked:
                self._check_estimated_map_camera(choice.camera)
            camera = frame_policy.PreparedFrame(frame.image, (int(w), int(h))).camera(choice.camera)
            return camera, choice.note

        def _check_estimated_map_camera(self, camera) -> None:
            """Once per new CameraInfo camera: warn (throttled) when it differs from a map camera estimated by
            SfM (:mod:`semcond_core.camera_agreement`)."""
            from semcond_core.camera_agreement import estimated_camera_mismatch

            self._agreement_checked = camera
            meta = getattr(_bundle(self.localizer), "meta", None)
            line = estimated_camera_mismatch(meta, self.map_camera, camera) \
                if isinstance(meta, dict) and self.map_camera is not None else None
            if line is not None:
                suppressed = self.throttle.allow(("camera_info", "estimated_map_camera", ""))
                if suppressed is not None:
                    self.get_logger().warning(f"{line}{KeyedThrottle.suffix(suppressed)}")

        def _work(self) -> None:
            while not self.stop_event.is_set():
                with self.cond:
                    while not self.queue and not self.stop_event.is_set():
                        self.cond.wait(timeout=1.0)   # shutdown() notifies
                    if self.stop_event.is_set():
                        return
                    frame = self.queue.popleft()
                if frame.clock is not None:
                    frame.clock.mark("dequeued")
                if self.handoff is None:
                    self._guarded(frame, lambda: self._process(frame))
                    continue
                staged = self._guarded(frame, lambda: self._prepare(frame))
                if staged is not None and not self.handoff.put((frame, staged)):
                    return

        def _work_localize(self) -> None:
            """Second stage with ``overlap``: localize and publish what the worker extracted."""
            while not self.stop_event.is_set():
                item = self.handoff.get()
                if item is None:
                    return
                frame, staged = item
                if frame.clock is not None:
                    frame.clock.mark("handed_over")
                self._guarded(frame, lambda: self._finish(frame, *staged))

        def _guarded(self, frame: Frame, fn):
            try:
                return fn()
            except Exception as err:  # never let one frame kill the worker
                with self.stats.lock:
                    self.stats.errors += 1
                    self.stats.last_reason = f"error: {err}"
                suppressed = self.throttle.allow(("worker", type(err).__name__))
                if suppressed is not None:
                    self.get_logger().error(f"localization failed with an exception: {type(err).__name__}: "
                                            f"{err}{KeyedThrottle.suffix(suppressed)}")
                self._publish_status(frame, None, f"error: {type(err).__name__}: {err}", {}, float("nan"))
                return None

        def _process(self, frame: Frame) -> None:
            staged = self._prepare(frame)
            if staged is not None:
                self._finish(frame, *staged)

        def _prepare(self, frame: Frame):
            """Extraction stage: (camera, camera note, features or None, timings), None when refused."""
            try:
                camera, camera_note = self._camera_for(frame)
            except conv.ConversionError as err:
                self._malformed("image", err)
                self._publish_status(frame, None, f"malformed: {err}", {}, float("nan"))
                return None
            loc = self.localizer
            timings: dict[str, float] = {}
            if frame.clock is not None:
                frame.clock.mark("camera")
            extract = getattr(loc, "extract", None) or getattr(getattr(loc, "method", None), "extract", None)
            feats = None
            if extract is not None and hasattr(loc, "localize_features"):
                feats = self.features.get(frame.key)
                if feats is None:
                    t0 = time.perf_counter()
                    feats = extract(frame.image)
                    timings["extract"] = 1e3 * (time.perf_counter() - t0)
                    self.features.put(frame.key, feats)
                else:
                    timings["extract"] = 0.0
                if frame.clock is not None:
                    frame.clock.mark("extracted")
                    frame.clock.parts = dict(getattr(getattr(loc, "method", None), "timings", None) or {})
            return camera, camera_note, feats, timings

        def _finish(self, frame: Frame, camera, camera_note: str, feats, timings: dict) -> None:
            """Localization stage: match, PnP, gate, publish, count."""
            stamp_s = frame.stamp_ns * 1e-9
            if feats is not None:   # prior, disambiguation, gate (semcond_core.tracking)
                tracked = self.tracker.step(feats, camera, stamp_s)
            else:
                with self.prior_lock:
                    prior = self.gate.prior if self.tracker.prior_retrieval else None
                tracked = self.tracker.gated(self.localizer.localize(frame.image, camera, prior), stamp_s)
            result, gate_state = tracked.result, tracked.gate_state
            clock = frame.clock
            if clock is not None:
                clock.mark("localized")
            for k, v in (result.timings_ms or {}).items():
                timings.setdefault(k, float(v))
            if result.success and result.pose is not None:
                frame_id = self.params["map_frame"]
                publish_pose(self.pub_pose, self.pub_pose_cov, result, frame_id, frame.stamp, clock)
                if self.tf is not None:
                    child = self.params["camera_frame"] or frame.frame_id or "camera"
                    self.tf.sendTransform(conv.transform_msg(result.pose, frame_id, child, frame.stamp))
            latency = 1e3 * (time.monotonic() - frame.received)
            with self.stats.lock:
                s = self.stats
                s.processed += 1
                s.last_success = bool(result.success)
                s.last_reason = result.reason or ("localized" if result.success else "not localized")
                if camera_note:
                    s.last_reason = f"{camera_note}; {s.last_reason}"
                if result.success:
                    s.localized += 1
                else:
                    s.failed += 1
                    kind = refusal_kind(result.reason)
                    if kind:
                        s.refused_by_kind[kind] = s.refused_by_kind.get(kind, 0) + 1
                s.gate_held += gate_state == "held"
                s.gate_relocated += gate_state == "relocated"
                s.disambiguated_by_prior += tracked.disambiguated
                s.prior_hypothesis += tracked.disambiguated and prior_helped(result.disambiguated)
                s.latencies_ms.append(latency)
                s.inliers.append(int(result.num_inliers))
                for k, v in timings.items():
                    s.stage_ms.setdefault(k, deque(maxlen=50)).append(v)
            if clock is not None:
                clock.mark("counted")
            self._publish_status(frame, result, s.last_reason, timings, latency, gate_state)

        def _publish_status(self, frame: Frame, result, reason: str, timings: dict, latency_ms: float,
                            gate_state: str = "") -> None:
            DiagnosticArray, DiagnosticStatus, KeyValue = self._msgs
            ok = bool(result is not None and result.success)
            values = [KeyValue(key="localized", value=str(ok).lower()),
                      KeyValue(key="latency_ms", value=f"{latency_ms:.2f}")]
            if result is not None:
                values += [KeyValue(key="num_inliers", value=str(int(result.num_inliers))),
                           KeyValue(key="num_matches", value=str(int(result.num_matches)))]
            if gate_state:
                values.append(KeyValue(key="gate", value=gate_state))
            if ok and result.disambiguated:
                values.append(KeyValue(key="disambiguated", value="prior"))
                if prior_helped(result.disambiguated):
                    values.append(KeyValue(key="prior_hypothesis", value="true"))
            kind = refusal_kind(reason) if not ok else ""
            if kind:
                values.append(KeyValue(key="refusal", value=kind))
            values += [KeyValue(key=f"time_{k}_ms", value=f"{v:.2f}") for k, v in timings.items()]
            if frame.clock is not None:
                values += self._profile_values(frame.clock)
            status = DiagnosticStatus(level=DiagnosticStatus.OK if ok else DiagnosticStatus.WARN,
                                      name=f"{self.get_fully_qualified_name()}: frame", message=reason[:200],
                                      hardware_id=frame.frame_id, values=values)
            msg = DiagnosticArray(status=[status])
            msg.header.stamp = frame.stamp
            msg.header.frame_id = frame.frame_id
            self.pub_status.publish(msg)

        def _profile_values(self, clock) -> list:
            """``prof_*`` values of a frame (parameter ``profile``): its marks, the extraction's own stages, GC."""
            KeyValue = self._msgs[2]
            vals = clock.values()
            for k, v in clock.parts.items():
                vals[f"prof_dur_{k}_ms"] = f"{float(v):.3f}"
            for k, v in clock.before.items():
                vals[f"prof_before_{k}_ms"] = f"{float(v):.3f}"
            gc_ms, gc_n = self.gc_meter.take()
            vals.update({"prof_gc_ms": f"{gc_ms:.3f}", "prof_gc_collections": str(gc_n),
                         "prof_thread": str(threading.get_native_id())})
            return [KeyValue(key=k, value=v) for k, v in vals.items()]

        # ---------------------------------------------------------------- diagnostics (timer)
        def _publish_diagnostics(self) -> None:
            DiagnosticArray, DiagnosticStatus, KeyValue = self._msgs
            now = time.monotonic()
            with self.stats.lock:
                s = self.stats
                t_prev, rx_prev, out_prev = self._last_diag
                dt = max(now - t_prev, 1e-6)
                in_rate = (s.received - rx_prev) / dt
                out_rate = (s.localized - out_prev) / dt
                self._last_diag = (now, s.received, s.localized)
                lat = list(s.latencies_ms)
                vals = {
                    "input_rate_hz": f"{in_rate:.2f}", "output_rate_hz": f"{out_rate:.2f}",
                    "latency_ms_p50": f"{percentile(lat, 50):.1f}", "latency_ms_p95": f"{percentile(lat, 95):.1f}",
                    "received": s.received, "processed": s.processed, "localized": s.localized,
                    "failed": s.failed, "dropped": s.dropped, "rate_skipped": s.rate_skipped,
                    "errors": s.errors, "malformed": s.malformed,
                    "camera_info_malformed": s.camera_info_malformed,
                    "inliers_mean": f"{np.mean(s.inliers):.1f}" if s.inliers else "nan",
                    "feature_cache": len(self.features),
                    "map_frame": self.map_frame,
                    "map_consistency_deg": self.map_consistency.get("map_consistency_deg", "n/a"),
                    "covariance_floor_deg": self.map_consistency.get("covariance_floor_deg", "n/a"),
                }
                vals.update({f"malformed_{k}": v for k, v in sorted(s.malformed_by_reason.items())})
                vals.update({"gate_held": s.gate_held, "gate_relocated": s.gate_relocated,
                             "disambiguated_by_prior": s.disambiguated_by_prior,
                             "prior_hypothesis": s.prior_hypothesis})
                vals.update({f"refused_{k}": v for k, v in sorted(s.refused_by_kind.items())})
                vals.update({f"time_{k}_ms": f"{np.mean(v):.2f}" for k, v in sorted(s.stage_ms.items())})
                if s.errors and not s.last_success:
                    level, message = DiagnosticStatus.ERROR, f"localization raised errors: {s.last_reason}"
                elif s.processed == 0:
                    level, message = DiagnosticStatus.OK, "ready, waiting for images"
                elif s.last_success:
                    level, message = DiagnosticStatus.OK, "localized"
                else:
                    level, message = DiagnosticStatus.WARN, f"not localized: {s.last_reason}"
            status = DiagnosticStatus(level=level, name=f"{self.get_fully_qualified_name()}: localization",
                                      message=message[:200], hardware_id="semcond",
                                      values=[KeyValue(key=k, value=str(v)) for k, v in vals.items()])
            msg = DiagnosticArray(status=[status])
            msg.header.stamp = self.get_clock().now().to_msg()
            self.pub_diag.publish(msg)

        def shutdown(self) -> None:
            self.stop_event.set()
            with self.cond:
                self.cond.notify_all()
            if self.handoff is not None:
                self.handoff.close()
            for t in (self.worker, self.match_worker):
                if t is not None and t.is_alive():
                    t.join(timeout=10.0)

    return LocalizerNode


def _bundle(localizer: Any):
    for attr in ("map", "bundle", "map_bundle"):
        if getattr(localizer, attr, None) is not None:
            return getattr(localizer, attr)
    return None


def _startup_error(message: str) -> int:
    one_line = " ".join(message.split())  # e.g. YAML parser errors span several lines
    print(f"localizer: error: {one_line}", file=sys.stderr, flush=True)
    return 2


DEBUG_HINT = "run with --ros-args --log-level debug for the traceback"


def _debug_requested(argv: Sequence[str]) -> bool:
    """``--ros-args --log-level debug`` (or ``NAME:=debug``) among the arguments."""
    args = list(argv)
    return any(a == "--log-level" and i + 1 < len(args) and args[i + 1].lower().split(":=")[-1] == "debug"
               for i, a in enumerate(args))


def _unexpected(err: BaseException, argv: Sequence[str], what: str) -> str:
    """One line for an exception nothing else handled (the traceback on stderr only when debug is on)."""
    if _debug_requested(argv):
        import traceback

        traceback.print_exception(err, file=sys.stderr)
    detail = " ".join(str(err).split()) or "(no message)"
    return f"unexpected {type(err).__name__} {what}: {detail[:500]} ({DEBUG_HINT})"


def _wants_help(argv: Sequence[str]) -> bool:
    user = list(argv[1:])
    if "--ros-args" in user:
        user = user[:user.index("--ros-args")]
    return any(a in ("-h", "--help") for a in user)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``localizer`` executable. Returns the exit code (also via sys.exit)."""
    argv = list(sys.argv if argv is None else argv)
    if _wants_help(argv):
        print(USAGE)
        return 0
    from semcond_core.omp_wait import prefer_passive_wait

    prefer_passive_wait()              # before pycolmap / torch / numba load libgomp (semcond_core.omp_wait)

    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        stop.set()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    def install() -> dict:
        # pycolmap's glog installs a failure handler for SIGTERM when it is imported: put ours back
        return {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    # pycolmap's glog installs a SIGTERM "failure" handler (it kills the process) when it is imported: import it
    # before ours is installed the first time, so that ours is never replaced once in place. SIGINT/SIGTERM stay
    # blocked through the heavy imports (pycolmap, rclpy, torch, numba, OpenVINO): a signal that comes meanwhile
    # waits and reaches our handler after them. They stay blocked until the node is built, too: building it
    # imports more extensions lazily (OpenVINO, cv2, kornia, h5py, the XFeat package) and compiles kernels, and
    # an exception raised by a handler inside one of those aborted the node (-6, seen under load in session 10);
    # so a signal during start-up stops the node as soon as the map is loaded (the handler only sets ``stop``).
    # Before, it killed the node with glog's handler (-15), or an exception raised inside an extension's import
    # aborted it (-6) or left CPython's unhandled-interrupt flag set (-2).
    deferred = {signal.SIGINT, signal.SIGTERM}
    signal.pthread_sigmask(signal.SIG_BLOCK, deferred)
    try:
        import pycolmap  # noqa: F401
    except ImportError:  # pragma: no cover - a core dependency
        pass
    old = install()
    node = None
    code = 0
    try:
        from rclpy.exceptions import NameValidationException, ParameterException


        try:
            rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as err:  # malformed --ros-args
            return _startup_error(f"cannot parse the ROS arguments: {err}")
        import semcond_core.localization  # noqa: F401  (heavy imports first, then re-install handlers)

        install()
        try:
            node = _make_node_class()()
        except StartupError as err:
            return _startup_error(str(err))
        except (ParameterException, NameValidationException) as err:
            return _startup_error(f"invalid parameter or topic name: {type(err).__name__}: {err}")
        except Exception as err:  # last resort: one line, never a traceback (unless debug logging is on)
            return _startup_error(_unexpected(err, argv, "while starting"))
        install()
        signal.pthread_sigmask(signal.SIG_UNBLOCK, deferred)   # a deferred signal is handled from here on
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            try:
                executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            except Exception as err:  # a callback raised: one line (throttled per kind), keep running
                with node.stats.lock:
                    node.stats.errors += 1
                if node.throttle.allow(("callback", type(err).__name__)) is not None:
                    node.get_logger().error(_unexpected(err, argv, "in a callback"))
            if not node.worker.is_alive():
                node.get_logger().error("the localization worker stopped unexpectedly; exiting")
                code = 1
                break
    except KeyboardInterrupt:
        pass
    except Exception as err:  # last resort (e.g. a broken install failing an import): one line, exit 2
        code = _startup_error(_unexpected(err, argv, "in the localizer"))
    finally:
        if node is not None:
            try:
                node.shutdown()
                node.destroy_node()
            except Exception:
                pass
        try:
            rclpy.try_shutdown()
        except Exception:
            pass
        for s, h in old.items():
            signal.signal(s, h)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, deferred)   # also after an early return
    return code


if __name__ == "__main__":
    sys.exit(main())
