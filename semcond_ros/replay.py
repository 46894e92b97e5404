"""``semcond bag eval``: replay a bag through the localizer node and score its poses.

The node runs as a subprocess (its own namespace, loopback DDS); this process publishes the bag's
CameraInfo and Image (or CompressedImage) messages exactly as recorded (raw CDR bytes, no
re-serialization) and listens to ``pose`` and ``~/frame_status``. Pacing:

* ``ack`` — the next frame goes out when the node has answered the previous one (its frame status,
  published whether or not it localized) or after ``--timeout`` seconds (counted as timed out);
* ``recorded`` — the bag's own timing; ``HZ`` — a fixed rate. Frames the node drops (it keeps only
  the newest) are counted as dropped.

Poses are associated with the ground truth (``/ground_truth/pose``, or a motion-capture / odometry topic
interpolated at the image stamps: ``ReplayConfig.poses``, ``bag eval --pose-topic``) by header stamp and scored like
7-Scenes (:func:`~semcond_core.evaluation.evaluate_localization`; an unanswered frame counts as not
localized). Latency is measured here, from publishing the image to receiving the answer.
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from semcond_core.errors import InputError, SemcondError
from semcond_core.types import Pose

from .bag import BagSummary, stream_bag, summarize_bag

log = logging.getLogger(__name__)


def parse_rate(rate: str | float) -> str | float:
    """``"ack"`` | ``"recorded"`` | a positive rate in Hz."""
    r = str(rate).strip().lower()
    if r in ("ack", "recorded"):
        return r
    try:
        hz = float(r)
    except ValueError:
        raise InputError(f"--rate must be ack, recorded or a frame rate in Hz, got {rate!r}") from None
    if not (hz > 0 and math.isfinite(hz)):
        raise InputError(f"--rate in Hz must be positive, got {rate!r}")
    return hz


@dataclass(frozen=True)
class ReplayConfig:
    bag: str
    map_dir: str
    rate: str | float = "ack"
    timeout: float = 30.0                 # s to wait for one answer (ack) / for the stragglers at the end
    startup_timeout: float = 300.0        # s for the node to load the map and warm up
    max_keypoints: int | None = None
    node_params: dict = field(default_factory=dict)
    domain_id: int | None = None
    node_log: str | None = None
    progress: bool = True
    #: the bag's first image is sent this many times first (with stamps outside the bag) and answered, then
    #: left out of every figure: the node's first frames pay one-off costs that are not its latency
    warmup_frames: int = 2
    #: called as ``on_frame(index, process)`` after each image was sent (and, with ack, answered)
    on_frame: Callable[[int, Any], None] | None = field(default=None, compare=False, repr=False)
    #: score against this pose topic (motion capture, odometry; interpolated) instead of /ground_truth/pose
    poses: Any = None                     # semcond_core.datasets.bag_poses.BagPoseSource | None


#: added to the failure line when the motion gate held frames: what a user with a bag of unrelated views needs
GATE_HINT = ("held = the motion gate refused poses that jump from the track; if the bag is not one continuous "
             "trajectory, rerun with --no-gate")


def reason_kind(reason: str) -> str:
    """What groups failure reasons: the word before a ``:`` (``held``, ``ambiguous``, ``malformed``, ``error``), else
    the reason with its numbers as ``N`` (``only N 2D-3D matches (< N)``)."""
    head, sep, _ = reason.partition(":")
    if sep and head.strip() and " " not in head.strip():
        return head.strip()
    return re.sub(r"(?<![\w.])[-+]?\d+(\.\d+)?(?![\w.])", "N", " ".join(reason.split()))[:80]


def describe_failures(reasons: Mapping[int, str]) -> str | None:
    """One line: how many answered frames were not localized and why (most frequent kind first); None when all were."""
    if not reasons:
        return None
    kinds = Counter(reason_kind(r) for r in reasons.values())
    line = f"not localized: {len(reasons)} answered frames — " + ", ".join(f"{n}× {k}"
                                                                       for k, n in kinds.most_common())
    return line + (f" ({GATE_HINT})" if "held" in kinds else "")


@dataclass
class ReplayResult:
    bag: str
    map_dir: str
    rate: str
    frames_sent: int = 0
    frames_answered: int = 0
    frames_localized: int = 0
    frames_timed_out: int = 0
    poses_received: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    node_latencies_ms: list[float] = field(default_factory=list)
    sent_stamps: list[int] = field(default_factory=list)
    estimates: dict[int, Pose] = field(default_factory=dict)
    covariances: dict[int, np.ndarray] = field(default_factory=dict)   # published 6×6 (pose_with_covariance)
    reasons: dict[int, str] = field(default_factory=dict)              # frame status message of unlocalized frames
    ground_truth: dict[int, Pose] = field(default_factory=dict)
    metrics: Any = None                   # LocalizationMetrics | None
    error: str | None = None
    node_exit_code: int | None = None
    node_log: str | None = None
    wall_s: float = 0.0
    warmup_frames: int = 0
    load_average: dict = field(default_factory=dict)   # 1-min load average before / after the replay

    @property
    def frames_dropped(self) -> int:
        return self.frames_sent - self.frames_answered

    @property
    def ok(self) -> bool:
        return self.error is None

    def score(self) -> None:
        from semcond_core.evaluation import evaluate_localization

        from .conversions import stamp_name

        gt = {stamp_name(ns): self.ground_truth[ns] for ns in self.sent_stamps if ns in self.ground_truth}
        if not gt:
            self.metrics = None
            return
        est = {stamp_name(ns): p for ns, p in self.estimates.items()}
        cov = {stamp_name(ns): c for ns, c in self.covariances.items()}
        why = {stamp_name(ns): r for ns, r in self.reasons.items()}
        self.metrics = evaluate_localization(est, gt, cov, why)

    def to_json(self) -> dict:
        def pct(v, q):
            return float(np.percentile(v, q)) if v else None

        out = dict(self.metrics.to_json()) if self.metrics is not None else {}
        out.update({
            "latency_ms_p50": pct(self.latencies_ms, 50),
            "latency_ms_p95": pct(self.latencies_ms, 95),
            "node_latency_ms_p50": pct(self.node_latencies_ms, 50),
            "node_latency_ms_p95": pct(self.node_latencies_ms, 95),
            "frames_sent": self.frames_sent,
            "frames_answered": self.frames_answered,
            "frames_localized": self.frames_localized,
            "frames_dropped": self.frames_dropped,
            "frames_timed_out": self.frames_timed_out,
            "poses_received": self.poses_received,
            "rate": self.rate,
            "bag": self.bag,
            "map": self.map_dir,
            "complete": self.ok,
            "error": self.error,
            "node_exit_code": self.node_exit_code,
            "node_log": self.node_log,
            "wall_s": self.wall_s,
            "warmup_frames": self.warmup_frames,
            "load_average": dict(self.load_average),
        })
        return out

    def format_summary(self) -> str:
        def ms(v, q):
            return f"{np.percentile(v, q):.0f} ms" if v else "n/a"

        lines = [self.metrics.format_table()] if self.metrics is not None else []
        lines += [
            f"frames sent {self.frames_sent}, answered {self.frames_answered}, localized {self.frames_localized}, "
            f"dropped {self.frames_dropped}" + (f" (timed out {self.frames_timed_out})" if self.frames_timed_out else ""),
        ]
        failures = describe_failures(self.reasons)   # before, only the JSON said why: 25 % localized, no clue
        lines += [failures] if failures else []
        lines += [
            f"latency image → answer: p50 {ms(self.latencies_ms, 50)}, p95 {ms(self.latencies_ms, 95)} "
            f"(in the node: p50 {ms(self.node_latencies_ms, 50)}, p95 {ms(self.node_latencies_ms, 95)}; "
            f"{self.warmup_frames} warm-up frames not counted)",
        ]
        if self.load_average:
            la, cores = self.load_average, self.load_average.get("cores")
            busy = max(la.get("before", 0.0), la.get("after", 0.0)) > (cores or 1) * 0.75
            lines.append(f"machine load average (1 min) {la.get('before', float('nan')):.1f} before / "
                         f"{la.get('after', float('nan')):.1f} after, {cores} cores"
                         + (": other processes shared the CPU, so these latencies are inflated" if busy else ""))
        return "\n".join(lines)


def _check_map(map_dir: str) -> None:
    from semcond_core.mapbundle import check_map_dir, read_map_yaml

    p = Path(map_dir).expanduser()
    check_map_dir(p)
    read_map_yaml(p)


def run_replay(config: ReplayConfig) -> ReplayResult:
    """Replay ``config.bag`` through a fresh localizer node. Bad input (bag, map, rate) raises
    :class:`SemcondError` before the node starts; a node that dies mid-replay ends the replay with
    ``result.error`` set and what was measured so far kept."""
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image
    from tqdm import tqdm

    from .conversions import pose_from_ros, stamp_to_ns
    from .harness import LocalizerProcess, RosClient, wait_until_ready

    pacing = parse_rate(config.rate)
    summary: BagSummary = summarize_bag(config.bag, poses=config.poses)
    _check_map(config.map_dir)
    if summary.topics.camera_info is None:
        log.warning("bag %s has no CameraInfo topic: the node will use the map's intrinsics", summary.path)
    result = ReplayResult(str(summary.path), str(config.map_dir), str(pacing), ground_truth=summary.ground_truth)

    params: dict[str, Any] = {"qos": "reliable" if pacing == "ack" else "sensor_data"}
    if summary.compressed:
        params["compressed_topic"] = "image/compressed"
    if config.max_keypoints:
        params["max_keypoints"] = int(config.max_keypoints)
    params.update(config.node_params)
    proc = LocalizerProcess(config.map_dir, params=params, domain_id=config.domain_id, log_path=config.node_log)
    result.node_log = str(proc.log_path)
    t_wall = time.monotonic()
    client = None
    poses: dict[int, tuple[Pose, float]] = {}
    status: dict[int, tuple[bool, float, float]] = {}  # stamp → (localized, node latency ms, receipt time)
    covs: dict[int, np.ndarray] = {}
    reasons: dict[int, str] = {}
    sent: dict[int, float] = {}                          # stamp → publish time

    def on_pose(msg) -> None:
        try:
            poses[stamp_to_ns(msg.header.stamp)] = (pose_from_ros(msg.pose), time.monotonic())
        except Exception as err:  # a broken pose message is the node's bug; count it as not localized
            log.warning("ignoring an invalid pose message: %s", err)

    def on_pose_cov(msg) -> None:
        covs[stamp_to_ns(msg.header.stamp)] = np.asarray(msg.pose.covariance, np.float64).reshape(6, 6)

    def on_status(msg) -> None:
        if not msg.status:
            return
        st = msg.status[0]
        vals = {kv.key: kv.value for kv in st.values}
        if vals.get("localized") != "true":
            reasons[stamp_to_ns(msg.header.stamp)] = st.message
        try:
            lat = float(vals.get("latency_ms", "nan"))
        except ValueError:
            lat = float("nan")
        status[stamp_to_ns(msg.header.stamp)] = (vals.get("localized") == "true", lat, time.monotonic())

    try:
        proc.start()
        client = RosClient("semcond_replay", domain_id=config.domain_id)
        node = client.node
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        if summary.compressed:
            pub_img = node.create_publisher(CompressedImage, proc.topic("image/compressed"), qos)
        else:
            pub_img = node.create_publisher(Image, proc.topic("image"), qos)
        pub_info = node.create_publisher(CameraInfo, proc.topic("camera_info"), qos)
        node.create_subscription(PoseStamped, proc.topic("pose"), on_pose, QoSProfile(depth=50))
        node.create_subscription(PoseWithCovarianceStamped, proc.topic("pose_with_covariance"), on_pose_cov,
                                 QoSProfile(depth=50))
        node.create_subscription(DiagnosticArray, f"{proc.node_name}/frame_status", on_status, QoSProfile(depth=50))
        try:
            wait_until_ready(client, proc, pub_img, timeout=config.startup_timeout)
        except RuntimeError as err:
            code = proc.poll()
            raise SemcondError(f"{err}".strip() if code is None else
                               f"the localizer node exited with code {code} during start-up: "
                               f"{proc.log_tail(3).strip()}") from None

        result.load_average = {"before": _load1(), "cores": os.cpu_count()}
        result.warmup_frames = _send_warmup(summary, client, proc, pub_img, pub_info, status, config)
        bar = tqdm(total=summary.num_images, desc="bag eval", unit="frame", disable=not config.progress)
        t_start = time.monotonic()
        ns0 = summary.image_stamps[0] if summary.image_stamps else 0
        for kind, ns, raw in stream_bag(summary):
            if not proc.alive:
                break
            if kind == "camera_info":
                pub_info.publish(raw)
                continue
            if pacing == "recorded":
                _sleep_until(t_start + (ns - ns0) / 1e9)
            elif isinstance(pacing, float):
                _sleep_until(t_start + len(sent) / pacing)
            sent[ns] = time.monotonic()
            result.sent_stamps.append(ns)
            pub_img.publish(raw)
            bar.update(1)
            if pacing == "ack":
                answered = client.wait_for(lambda: ns in status, config.timeout, poll=0.005,
                                           abort=lambda: not proc.alive)
                if not answered and proc.alive:
                    result.frames_timed_out += 1
                    log.warning("no answer for the frame at %d ns within %.0f s", ns, config.timeout)
            if config.on_frame is not None:
                config.on_frame(len(sent) - 1, proc)
        bar.close()
        if proc.alive and result.sent_stamps:
            # the node keeps the newest frame, so the last one sent is answered last; then a short grace
            # for poses published just before their status
            last = result.sent_stamps[-1]
            client.wait_for(lambda: last in status, config.timeout, abort=lambda: not proc.alive)
            time.sleep(0.3)
        if not proc.alive:
            result.node_exit_code = proc.poll()
            result.error = (f"the localizer node died (exit code {result.node_exit_code}) after "
                            f"{len(sent)} of {summary.num_images} frames; log: {proc.log_path}\n{proc.log_tail(8)}")
    finally:
        if client is not None:
            client.close()
        code = proc.stop()
        if result.node_exit_code is None:
            result.node_exit_code = code
        result.node_log = str(proc.log_path) if proc.log_kept else None
        result.wall_s = time.monotonic() - t_wall
        if result.load_average:
            result.load_average["after"] = _load1()

    sent_set = set(result.sent_stamps)
    result.frames_sent = len(result.sent_stamps)
    answered = {ns: v for ns, v in status.items() if ns in sent_set}
    result.frames_answered = len(answered)
    result.estimates = {ns: p for ns, (p, _) in poses.items() if ns in sent_set}
    result.poses_received = len(result.estimates)
    result.covariances = {ns: c for ns, c in covs.items() if ns in result.estimates}
    result.reasons = {ns: r for ns, r in reasons.items() if ns in sent_set}
    result.frames_localized = sum(1 for v in answered.values() if v[0])
    for ns, (_, lat, t_status) in answered.items():
        t_answer = poses[ns][1] if ns in poses else t_status
        result.latencies_ms.append(1e3 * (t_answer - sent[ns]))
        if math.isfinite(lat):
            result.node_latencies_ms.append(lat)
    if result.error is None and result.node_exit_code not in (0, None):
        log.warning("the localizer node exited with code %s after the replay (log: %s)",
                    result.node_exit_code, proc.log_path)
    result.score()
    return result


def _load1() -> float:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover - not on Linux/macOS
        return float("nan")


def _send_warmup(summary: BagSummary, client: Any, proc: Any, pub_img: Any, pub_info: Any, status: dict,
                 config: ReplayConfig) -> int:
    """Send the bag's first image ``config.warmup_frames`` times with stamps 1 s + k ns (never a bag stamp),
    each after the previous was answered. Returns how many were answered."""
    n = int(config.warmup_frames)
    if n <= 0:
        return 0
    from builtin_interfaces.msg import Time
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    info = image = None
    for kind, _, raw in stream_bag(summary):
        if kind == "camera_info" and info is None:
            info = deserialize_message(raw, CameraInfo)
        elif kind == "image":
            image = deserialize_message(raw, CompressedImage if summary.compressed else Image)
            break
    if image is None:
        return 0
    done = 0
    for k in range(n):
        stamp = Time(sec=1, nanosec=k + 1)
        if info is not None:
            info.header.stamp = stamp
            pub_info.publish(info)
        image.header.stamp = stamp
        pub_img.publish(image)
        key = 1_000_000_000 + k + 1
        if client.wait_for(lambda: key in status, config.timeout, poll=0.005, abort=lambda: not proc.alive):
            done += 1
    return done


def _sleep_until(t: float) -> None:
    dt = t - time.monotonic()
    if dt > 0:
        time.sleep(dt)


def up_axis(poses: list[Pose]) -> int:
    """World axis most aligned with the cameras' "up" (−y of the camera, OpenCV convention)."""
    ups = np.array([-p.R[1] for p in poses])  # row 1 of R = camera y axis in world coordinates
    return int(np.argmax(np.abs(ups.mean(axis=0))))


def plot_replay(result: ReplayResult, path: str | Path) -> Path:
    """Top view (ground truth vs estimates, seen along the scene's up axis) + error CDFs, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from semcond_core.evaluation import pose_error

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stamps = [ns for ns in result.sent_stamps if ns in result.ground_truth]
    gt = [result.ground_truth[ns] for ns in stamps]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    ax = axes[0]
    if gt:
        up = up_axis(gt)
        a, b = [i for i in range(3) if i != up]
        names = "xyz"
        c_gt = np.array([p.center for p in gt])
        ax.plot(c_gt[:, a], c_gt[:, b], "-o", ms=3, color="0.3", label="ground truth")
        est = [(result.ground_truth[ns].center, result.estimates[ns].center) for ns in stamps if ns in result.estimates]
        if est:
            g, e = np.array([x[0] for x in est]), np.array([x[1] for x in est])
            for gi, ei in zip(g, e):
                ax.plot([gi[a], ei[a]], [gi[b], ei[b]], "-", color="tab:red", lw=0.6)
            ax.plot(e[:, a], e[:, b], "x", color="tab:red", label="estimate")
        ax.set_xlabel(f"{names[a]} (m)")
        ax.set_ylabel(f"{names[b]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend()
    ax.set_title("top view")
    errs = [pose_error(result.estimates[ns], result.ground_truth[ns]) if ns in result.estimates else (np.inf, np.inf)
            for ns in stamps]
    n = max(len(errs), 1)
    for ax, k, unit, scale, title in ((axes[1], 0, "cm", 100.0, "translation error"),
                                      (axes[2], 1, "deg", 1.0, "rotation error")):
        v = np.sort([e[k] * scale for e in errs if np.isfinite(e[k])])
        if v.size:
            ax.step(np.concatenate([[0], v]), np.arange(v.size + 1) / n, where="post")
            ax.set_xlim(0, max(float(np.percentile(v, 95)) * 1.2, 1e-3))
        ax.set_ylim(0, 1)
        ax.set_xlabel(unit)
        ax.set_ylabel("fraction of frames")
        ax.set_title(f"{title} CDF ({len(v)}/{len(errs)} localized)")
        ax.grid(True, alpha=0.3)
    if result.metrics is not None:
        fig.suptitle(result.metrics.honesty_line(), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_outputs(result: ReplayResult, json_path: str | None, plot_path: str | None) -> None:
    if json_path:
        p = Path(json_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    if plot_path:
        plot_replay(result, plot_path)


def cli_bag_eval(args) -> int:
    """``semcond bag eval BAG --map MAP [--json OUT] [--plot PNG] [--rate ack|recorded|HZ]``."""
    node_log = str(Path(args.json).with_suffix(".node.log")) if args.json else None
    from semcond_core.datasets.bag_poses import pose_source_from_args

    params = {"gate": False} if getattr(args, "no_gate", False) else {}
    cfg = ReplayConfig(bag=args.bag, map_dir=args.map, rate=args.rate, timeout=float(args.timeout),
                       max_keypoints=args.max_keypoints, node_log=node_log, node_params=params,
                       poses=pose_source_from_args(args))
    result = run_replay(cfg)
    write_outputs(result, args.json, args.plot)
    print(result.format_summary())
    if args.json:
        print(f"json: {args.json}")
    if args.plot:
        print(f"plot: {args.plot}")
    if not result.ok:
        import sys

        print(f"semcond: error: {result.error}", file=sys.stderr)
        return 1
    return 0
