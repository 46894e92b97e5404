"""End-to-end latency of the ROS 2 localizer node: image published → pose received.

``semcond bench latency --json OUT [--quick]``: 640×480 frames, 1024 and 2048 keypoints, fp32 and bf16
(node parameter ``precision``). Everything is real:

* **map**: the train frames of ``synthetic:small`` (20 frames, 640×480), method ``conditioned`` with
  the packaged reasoning checkpoint when ``semcond_core/weights/`` has one, else without reasoning
  (``--no-reasoning``; the JSON says which), one map per keypoint count (query and map alike), built
  once and cached under ``$SEMCOND_BENCH_CACHE`` (default ``<tmp>/semcond-bench-cache-<uid>``);
* **node**: ``python -m semcond_ros.localizer_node`` started through
  :class:`semcond_ros.harness.LocalizerProcess` (loopback DDS, own namespace, ``num_threads`` 2,
  reliable QoS). One node per configuration, all started before measuring; the frames go to them
  round-robin (frame k to every node, then frame k+1), so that a noisy neighbour on the machine slows
  every configuration alike;
* **pacing**: ack — the next image goes out only after the node answered the previous one (its
  ``~/frame_status``), so latency is processing, never queueing;
* **latency**: from just before ``publish(image)`` to the receipt of the ``pose`` (of the frame status
  when the frame was not localized), in this process, ``time.monotonic``;
* **stages** (``stages_ms``, medians): what the node reports per frame in ``~/frame_status``
  (``time_<stage>_ms``: ``extract``, ``retrieval``, ``matching``, ``pnp``, and ``total`` = the
  localization after extraction); ``outside_node_ms``: end-to-end minus the node's own receipt →
  answer latency (DDS transport, message conversion, callbacks); ``node_unaccounted_ms_p50``: per frame, the
  node's latency minus its ``extract`` and ``total`` (median; the difference of the medians is not it).
  ``stages_ms_inprocess``: the first timed frames also go through
  :class:`~semcond_core.localization.Localizer` in this process, each right after the node answered it (so
  under the same machine load), with the extraction split into ``texture`` / ``semantic`` / ``reasoning``;
  ``stages_ms_node_same_frames``: the node's stages on those same frames (compare these, not ``stages_ms``);
* **memory**: the node's peak RSS (``VmHWM`` of ``/proc/PID/status``) at the end of the run;
* **accuracy**: per configuration the median camera-centre / rotation error against the ground truth
  (an unlocalized frame counts as infinite), and fp32 vs bf16 on the same frames (``precision``).

Without a reasoning checkpoint, ``reasoning_ms_estimate`` times a randomly initialised reasoning module
(5 layers, 256-d) on the in-process frames' raw descriptors under the config's precision — not part of
the measured pipeline — so that the cost the trained module will add is visible.
"""
from __future__ import annotations

import argparse
import gc
import hashlib
import json
import logging
import math
import os
import random
import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from benchmarks.common import (load_average, machine_info, passive_omp_wait, save_figure, set_threads, summarize,
                               write_json)

log = logging.getLogger(__name__)

KEYPOINTS = (1024, 2048)
PRECISIONS = ("fp32", "bf16")
SCENE = "synthetic:small"
THREADS = 2
TARGET = {"keypoints": 1024, "p50_ms_max": 150.0, "p95_ms_max": 250.0, "ratio_to_lighterglue_max": 0.25}
TARGET_2048 = {"keypoints": 2048, "p50_ms_max": 300.0}
BASELINE_METHOD = "lighterglue"
T0_NS = 1_760_000_000 * 1_000_000_000
#: bf16 "loses nothing" when it localizes the same frames and its median errors are within these of fp32's
BF16_TOLERANCE = {"median_error_m": 0.005, "median_error_deg": 0.1, "relative": 0.1}


@dataclass(frozen=True)
class LatencyConfig:
    keypoints: tuple[int, ...] = KEYPOINTS
    precisions: tuple[str, ...] = PRECISIONS
    scene: str = SCENE
    passes: int = 3                  # times the test frames are sent (each time with new stamps)
    max_frames: int | None = None    # use only the first test frames
    warmup_frames: int = 2           # sent first and not counted
    inprocess_frames: int = 5        # frames for the in-process stage breakdown (0 = skip)
    timeout_s: float = 60.0          # per answer
    startup_timeout_s: float = 600.0
    threads: int = THREADS
    cache_dir: str | None = None
    progress: bool = True
    verify_baseline: bool = True     # also fp32 nodes with verification off (the pre-#11 localizer), same run
    baseline_precisions: tuple[str, ...] = ("fp32",)  # XFeat+LighterGlue nodes (empty = no baseline)
    device: str = "cpu"              # the nodes' and in-process localizers' device (cpu | cuda[:N])
    ablation_repeats: int = 5        # in-process before/after timing of each stage (0 = skip)


@dataclass(frozen=True)
class NodeConfig:
    keypoints: int
    precision: str
    map_dir: str
    verify: bool = True              # node parameter ``verify`` (pose verification before publishing)
    method: str = "conditioned"

    @property
    def label(self) -> str:
        base = f"{self.keypoints}kp-{self.precision}"
        base = base if self.method == "conditioned" else f"{base}-{self.method}"
        return base + ("" if self.verify else "-noverify")


# ----------------------------------------------------------------------------------------------
# map
# ----------------------------------------------------------------------------------------------
def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    if cache_dir is None:
        cache_dir = os.environ.get("SEMCOND_BENCH_CACHE") or (
            Path(tempfile.gettempdir()) / f"semcond-bench-cache-{os.getuid() if hasattr(os, 'getuid') else 'user'}")
    p = Path(cache_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p


def reasoning_checkpoint() -> Path | None:
    from semcond_core.conditioned import default_checkpoint

    return default_checkpoint("xfeat", "efficientnet_lite0")


def ensure_map(scene: str, max_keypoints: int, cache_dir: str | os.PathLike | None = None,
               progress: bool = True, method: str = "conditioned") -> Path:
    """A map of ``scene``'s train frames with ``method`` (conditioned: the packaged checkpoint, else
    without reasoning) at ``max_keypoints`` (cached)."""
    from semcond_core.checkpoint import file_sha256
    from semcond_core.datasets import load_dataset
    from semcond_core.errors import MapError
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    ckpt = reasoning_checkpoint() if method == "conditioned" else None
    settings = MethodSettings(name=method, max_keypoints=int(max_keypoints), reasoning=ckpt is not None)
    train = load_dataset(scene, "train")
    key = json.dumps({"scene": scene, "frames": [im.name for im in train.images], "settings": settings.to_dict(),
                      "checkpoint": file_sha256(ckpt) if ckpt is not None else None,
                      "identity": _identity_key(settings)}, sort_keys=True)
    out = cache_root(cache_dir) / f"map-{hashlib.sha1(key.encode()).hexdigest()[:10]}"
    stamp = out / ".semcond-bench-key"
    if (out / "map.yaml").is_file() and stamp.is_file() and stamp.read_text() == key:
        try:  # readable by the current code and built with the features it extracts now?
            Localizer.from_map(out, LocalizerConfig(device="cpu")).bundle.close()
            return out
        except MapError as err:
            log.info("cached map %s is stale (%s): rebuilding", out, err)
    shutil.rmtree(out, ignore_errors=True)
    built = settings.build(device="cpu")
    build_map(train, out, built, MapBuildConfig(settings=settings, progress=progress))
    del built
    gc.collect()
    stamp.write_text(key)
    return out


def _identity_key(settings) -> str:
    """Short hash of the features a method extracts now (a changed default, e.g. the semantic input
    resolution, gives another map instead of a stale one)."""
    built = settings.build(device="cpu")
    ident = json.dumps(built.identity(), sort_keys=True, default=str)
    del built
    return hashlib.sha1(ident.encode()).hexdigest()[:12]


# ----------------------------------------------------------------------------------------------
# node runs
# ----------------------------------------------------------------------------------------------
def vm_status_mb(pid: int) -> dict[str, float]:
    """VmHWM (peak RSS) and VmRSS of a process, MiB (Linux ``/proc``; empty elsewhere)."""
    out: dict[str, float] = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            for k in ("VmHWM", "VmRSS"):
                if line.startswith(k + ":"):
                    out[k] = float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return out


def cpu_time_s(pid: int) -> float | None:
    """User + system CPU seconds of a process so far (Linux ``/proc/PID/stat``; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


@dataclass
class _NodeIO:
    config: NodeConfig
    proc: Any
    pub_image: Any = None
    pub_info: Any = None
    poses: dict = field(default_factory=dict)     # stamp → (Pose, receipt time)
    status: dict = field(default_factory=dict)    # stamp → (values dict, receipt time)
    sent: dict = field(default_factory=dict)      # stamp → publish time
    cpu_s: list = field(default_factory=list)     # node CPU seconds at the first and the last timed frame


def _frame_row(io: _NodeIO, stamps: Sequence[int], gts: dict[int, Any]) -> dict[str, Any]:
    """Latency, stages, accuracy of one configuration over the timed ``stamps``."""
    from semcond_core.evaluation import pose_error

    lat, node_lat, outside, errs, unaccounted = [], [], [], [], []
    stages: dict[str, list[float]] = {}
    answered = localized = 0
    for ns in stamps:
        st = io.status.get(ns)
        if st is None:
            errs.append((math.inf, math.inf))
            continue
        answered += 1
        vals, t_status = st
        ok = vals.get("localized") == "true" and ns in io.poses
        t_answer = io.poses[ns][1] if ok else t_status
        e2e = 1e3 * (t_answer - io.sent[ns])
        lat.append(e2e)
        try:
            nl = float(vals.get("latency_ms", "nan"))
        except ValueError:
            nl = math.nan
        if math.isfinite(nl):
            node_lat.append(nl)
            outside.append(e2e - nl)
            try:   # the node's latency that neither extraction nor localization accounts for, this frame
                unaccounted.append(nl - float(vals["time_extract_ms"]) - float(vals["time_total_ms"]))
            except (KeyError, ValueError):
                pass
        for k, v in vals.items():
            if k.startswith("time_") and k.endswith("_ms"):
                try:
                    stages.setdefault(k[5:-3], []).append(float(v))
                except ValueError:
                    pass
        if ok:
            localized += 1
            errs.append(pose_error(io.poses[ns][0], gts[ns]) if ns in gts else (math.nan, math.nan))
        else:
            errs.append((math.inf, math.inf))
    t = summarize(lat) if lat else None
    et = [e[0] for e in errs]
    er = [e[1] for e in errs]

    def med(v):
        m = float(np.median(v)) if v else math.nan
        return None if not math.isfinite(m) else round(m, 5)

    return {
        "keypoints": io.config.keypoints,
        "precision": io.config.precision,
        "verify": io.config.verify,
        "method": io.config.method,
        "p50_ms": round(t.median_ms, 2) if t else None,
        "p95_ms": round(t.p95_ms, 2) if t else None,
        "mean_ms": round(t.mean_ms, 2) if t else None,
        "min_ms": round(t.min_ms, 2) if t else None,
        "latency_ms": [round(v, 2) for v in lat],     # per answered frame, in order (verification_cost's interval)
        "stages_ms": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
        "stages_p95_ms": {k: round(float(np.percentile(v, 95)), 2) for k, v in stages.items()},
        "node_latency_p50_ms": round(float(np.median(node_lat)), 2) if node_lat else None,
        "outside_node_ms_p50": round(float(np.median(outside)), 2) if outside else None,
        "node_unaccounted_ms_p50": round(float(np.median(unaccounted)), 2) if unaccounted else None,
        "frames": len(stamps),
        "answered": answered,
        "localized": localized,
        "median_error_m": med(et),
        "median_error_deg": med(er),
        "errors_m": [None if not math.isfinite(v) else round(v, 5) for v in et],
        "errors_deg": [None if not math.isfinite(v) else round(v, 4) for v in er],
    }


def measure_nodes(configs: Sequence[NodeConfig], frames: Sequence[tuple[Any, np.ndarray]], passes: int = 3,
                  warmup_frames: int = 2, timeout_s: float = 60.0, startup_timeout_s: float = 600.0,
                  threads: int = THREADS, domain_id: int | None = None, progress: bool = True,
                  inprocess_frames: int = 0, reasoning_estimate: bool = False, device: str = "cpu") -> list[dict]:
    """Start one localizer node per config, send ``frames`` (``(PosedImage, BGR image)``) ``passes``
    times to every node round-robin with ack pacing, and return one result row per config.

    The first ``warmup_frames`` sends are not counted. Every send has a new stamp (the node's feature
    cache is keyed by it, so nothing is served from the cache).

    ``inprocess_frames`` > 0: after the node answered each of the first that many timed frames (and
    the first warm-up frame, untimed), the same frame also goes through :class:`InProcessStages` for the
    same config, so that the in-process breakdown (``stages_ms_inprocess``) is measured under the same
    machine load as the node."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from tqdm import tqdm

    from semcond_ros import conversions as conv
    from semcond_ros.harness import LocalizerProcess, RosClient, wait_until_ready

    if domain_id is None:
        domain_id = random.Random(os.getpid() ^ time.time_ns()).randint(1, 200)
    sequence = [frames[i % len(frames)] for i in range(warmup_frames)] + \
        [f for _ in range(max(1, passes)) for f in frames]
    ios: list[_NodeIO] = []
    client = None
    inproc: InProcessStages | None = None
    rows: list[dict] = []
    try:
        for c in configs:
            params = {"precision": c.precision, "max_keypoints": c.keypoints, "device": device,
                      "qos": "reliable", "num_threads": int(threads), "publish_tf": False,
                      "verify": c.verify, "gate": False}   # test frames are not a trajectory
            ios.append(_NodeIO(c, LocalizerProcess(c.map_dir, params=params, domain_id=domain_id).start()))
        client = RosClient("semcond_bench_latency", domain_id=domain_id)
        node = client.node
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        for io in ios:
            io.pub_image = node.create_publisher(Image, io.proc.topic("image"), qos)
            io.pub_info = node.create_publisher(CameraInfo, io.proc.topic("camera_info"), qos)

            def on_pose(msg, io=io):
                io.poses[conv.stamp_to_ns(msg.header.stamp)] = (conv.pose_from_ros(msg.pose), time.monotonic())

            def on_status(msg, io=io):
                if msg.status:
                    io.status[conv.stamp_to_ns(msg.header.stamp)] = (
                        {kv.key: kv.value for kv in msg.status[0].values}, time.monotonic())

            node.create_subscription(PoseStamped, io.proc.topic("pose"), on_pose, QoSProfile(depth=50))
            node.create_subscription(DiagnosticArray, f"{io.proc.node_name}/frame_status", on_status,
                                     QoSProfile(depth=50))
        t_start = time.monotonic()
        for io in ios:
            wait_until_ready(client, io.proc, io.pub_image,
                             timeout=max(1.0, startup_timeout_s - (time.monotonic() - t_start)))
        log.info("%d localizer nodes ready after %.0f s", len(ios), time.monotonic() - t_start)
        if inprocess_frames > 0:
            inproc = InProcessStages([c for c in configs if c.method == "conditioned"], reasoning_estimate, device)

        gts: dict[int, Any] = {}
        timed: list[int] = []
        inproc_stamps: list[int] = []   # the timed frames that also went through InProcessStages
        bar = tqdm(total=len(sequence) * len(ios), desc="bench latency", unit="frame", disable=not progress)
        for k, (frame, img) in enumerate(sequence):
            ns = T0_NS + k * 100_000_000
            info = conv.camera_to_info_msg(frame.camera, ns, "camera_optical")
            msg = conv.numpy_to_image_msg(img, stamp_ns=ns, frame_id="camera_optical")
            if frame.cam_from_world is not None:
                gts[ns] = frame.cam_from_world
            if k >= warmup_frames:
                timed.append(ns)
            if k == warmup_frames:
                for io in ios:
                    io.cpu_s = [cpu_time_s(io.proc.pid)]
            for io in ios:
                if not io.proc.alive:
                    raise RuntimeError(f"localizer {io.config.label} exited with code {io.proc.poll()}:\n"
                                       f"{io.proc.log_tail()}")
                io.pub_info.publish(info)
                io.sent[ns] = time.monotonic()
                io.pub_image.publish(msg)
                if not client.wait_for(lambda: ns in io.status, timeout_s, poll=0.002,
                                       abort=lambda: not io.proc.alive):
                    log.warning("%s: no answer for frame %d within %.0f s", io.config.label, k, timeout_s)
                elif io.status[ns][0].get("localized") == "true":  # the pose goes out just before the status
                    client.wait_for(lambda: ns in io.poses, 1.0, poll=0.002)
                if inproc is not None and io.config.label in inproc.locs and \
                        (k == 0 or warmup_frames <= k < warmup_frames + inprocess_frames):
                    inproc.step(io.config.label, frame, img, record=k >= warmup_frames)
                    if k >= warmup_frames and ns not in inproc_stamps:
                        inproc_stamps.append(ns)
                bar.update(1)
        bar.close()
        for io in ios:
            io.cpu_s.append(cpu_time_s(io.proc.pid))
            row = _frame_row(io, timed, gts)
            if len(io.cpu_s) == 2 and None not in io.cpu_s and timed:
                row["node_cpu_ms_per_frame"] = round(1e3 * (io.cpu_s[1] - io.cpu_s[0]) / len(timed), 1)
            mem = vm_status_mb(io.proc.pid)
            row["peak_rss_mb"] = round(mem["VmHWM"], 1) if "VmHWM" in mem else None
            row["rss_mb"] = round(mem["VmRSS"], 1) if "VmRSS" in mem else None
            row["map"] = io.config.map_dir
            if inproc is not None:
                st = inproc.summary().get(io.config.label)
                if st:
                    est = st.pop("reasoning_estimate", None)
                    row["stages_ms_inprocess"] = st
                    # the node's own stages on exactly those frames (a paired comparison; stages_ms covers all)
                    row["stages_ms_node_same_frames"] = _frame_row(io, inproc_stamps, gts)["stages_ms"]
                    if est is not None:
                        row["reasoning_ms_estimate"] = est
            rows.append(row)
    finally:
        if inproc is not None:
            inproc.close()
        if client is not None:
            client.close()
        for io in ios:
            code = io.proc.stop()
            if code not in (0, None):
                log.warning("localizer %s exited with code %s; log: %s", io.config.label, code, io.proc.log_path)
    return rows


# ----------------------------------------------------------------------------------------------
# in process
# ----------------------------------------------------------------------------------------------
class InProcessStages:
    """Stage breakdown of frames through :class:`~semcond_core.localization.Localizer` in this process,
    one localizer per config: ``extract`` split into its ConditionedExtractor stages (``extract.texture``,
    ``extract.semantic``, ``extract.reasoning``), then ``retrieval`` / ``matching`` / ``pnp``,
    ``localize`` (all after extraction) and ``total``.

    ``reasoning_estimate``: without a trained reasoning module, also time a randomly initialised one on
    the frame's own raw descriptors under the config's precision (``reasoning_estimate`` key; not part
    of ``total``)."""

    def __init__(self, configs: Sequence[NodeConfig], reasoning_estimate: bool = False, device: str = "cpu") -> None:
        from semcond_core.localization import Localizer, LocalizerConfig
        from semcond_core.verification import VerificationConfig

        self.device = device
        self.locs = {c.label: Localizer.from_map(c.map_dir, LocalizerConfig(
            device=device, precision=c.precision, max_keypoints=c.keypoints,
            verification=VerificationConfig(enabled=c.verify))) for c in configs}
        self.precision = {c.label: c.precision for c in configs}
        self.samples: dict[str, dict[str, list[float]]] = {k: {} for k in self.locs}
        self._random_reasoning = None
        if reasoning_estimate:
            import torch

            from semcond_core.reasoning import ReasoningConfig, ReasoningModule

            ext = next(iter(self.locs.values())).method.extractor
            torch.manual_seed(0)
            self._random_reasoning = ReasoningModule(ReasoningConfig(
                texture_dim=int(ext.extractor.descriptor_dim), semantic_dim=int(ext.backbone.out_dim))).eval().to(
                ext.device)

    def step(self, label: str, frame: Any, img: np.ndarray, record: bool = True) -> None:
        loc = self.locs[label]
        t0 = time.perf_counter()
        feats = loc.extract(img)
        ext = dict(loc.method.timings)
        t1 = time.perf_counter()
        res = loc.localize_features(feats, frame.camera)
        t2 = time.perf_counter()
        row = {"extract": (t1 - t0) * 1e3, **{f"extract.{k}": float(v) for k, v in ext.items()},
               **{k: float(v) for k, v in res.timings_ms.items() if k != "total"},
               "localize": (t2 - t1) * 1e3, "total": (t2 - t0) * 1e3}
        if self._random_reasoning is not None and len(feats):
            row["reasoning_estimate"] = self._time_reasoning(feats, self.precision[label])
        if record:
            for k, v in row.items():
                self.samples[label].setdefault(k, []).append(v)

    def _time_reasoning(self, feats, precision: str) -> float:
        import torch

        from semcond_core.conditioned import autocast_context

        dev = torch.device(self.device)
        dt = torch.from_numpy(np.ascontiguousarray(feats.desc_texture))[None].to(dev)
        ds = torch.from_numpy(np.ascontiguousarray(feats.desc_semantic))[None].to(dev)
        with torch.inference_mode():
            t0 = time.perf_counter()
            with autocast_context(dev, precision):
                self._random_reasoning(dt, ds)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            return (time.perf_counter() - t0) * 1e3

    def summary(self) -> dict[str, dict[str, float]]:
        return {label: {k: round(statistics.median(v), 2) for k, v in s.items()}
                for label, s in self.samples.items() if s}

    def close(self) -> None:
        for loc in self.locs.values():
            loc.bundle.close()
        self.locs.clear()
        gc.collect()


def measure_inprocess(configs: Sequence[NodeConfig], frames: Sequence[tuple[Any, np.ndarray]],
                      n_frames: int = 5, reasoning_estimate: bool = False) -> dict[str, dict]:
    """:class:`InProcessStages` alone: one untimed warm-up frame per config, then ``n_frames`` frames
    round-robin over the configs."""
    if n_frames <= 0 or not frames:
        return {}
    stages = InProcessStages(configs, reasoning_estimate)
    try:
        for i, (frame, img) in enumerate([frames[0]] + [frames[k % len(frames)] for k in range(n_frames)]):
            for label in list(stages.locs):
                stages.step(label, frame, img, record=i > 0)
        return stages.summary()
    finally:
        stages.close()


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------
VERIFY_RATIO_MAX = 1.1     # issue #11: the median latency rises by at most 10 % with verification


def median_ratio_interval(on: Sequence[float], off: Sequence[float], resamples: int = 2000, level: float = 0.9,
                          seed: int = 0) -> tuple[float, float] | None:
    """Bootstrap interval (percentile, ``level``) of median(on) / median(off): the two runs are separate node runs,
    so each is resampled on its own (frames with replacement); seeded, so a JSON is reproducible from its
    latencies. None with fewer than 5 frames in either."""
    a, b = np.asarray(on, float), np.asarray(off, float)
    if len(a) < 5 or len(b) < 5:
        return None
    rng = np.random.default_rng(seed)
    ra = np.median(a[rng.integers(0, len(a), (resamples, len(a)))], axis=1)
    rb = np.median(b[rng.integers(0, len(b), (resamples, len(b)))], axis=1)
    lo, hi = np.quantile(ra / rb, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def verification_cost(rows: Sequence[dict]) -> list[dict]:
    """Per keypoint count (fp32, the conditioned method): p50 with verification / p50 without, same run
    (issue #11: ≤ 1.1), with a 90 % bootstrap interval of that ratio over the frames (``ratio_ci90``; ``met``: the
    ratio is within the bound, ``met_robustly``: the whole interval is). Rows of the LighterGlue baseline nodes are
    not part of the pairing."""
    by = {(r["keypoints"], r.get("verify", True)): r for r in rows
          if r["precision"] == "fp32" and r.get("method", "conditioned") == "conditioned"}
    out = []
    for (kp, verify), r in sorted(by.items()):
        base = by.get((kp, False))
        if verify and base is not None and r["p50_ms"] and base["p50_ms"]:
            ratio = r["p50_ms"] / base["p50_ms"]
            ci = median_ratio_interval(r.get("latency_ms") or [], base.get("latency_ms") or [])
            out.append({"keypoints": kp, "p50_ms_verify": r["p50_ms"], "p50_ms_noverify": base["p50_ms"],
                        "ratio": round(ratio, 4),
                        "ratio_ci90": None if ci is None else [round(ci[0], 4), round(ci[1], 4)],
                        "met": bool(ratio <= VERIFY_RATIO_MAX),
                        "met_robustly": None if ci is None else bool(ci[1] <= VERIFY_RATIO_MAX),
                        "localized_verify": r["localized"], "localized_noverify": base["localized"]})
    return out


def describe_verification_cost(c: dict) -> str:
    """One line of :func:`verification_cost`: the ratio, its interval and what it says about the ≤ 1.1 bound."""
    ci = c.get("ratio_ci90")
    where = "" if ci is None else f" (90 % interval {ci[0]:.3f}-{ci[1]:.3f}: " + (
        "below the bound" if c["met_robustly"] else "straddles the bound" if ci[0] <= VERIFY_RATIO_MAX
        else "above the bound") + ")"
    return (f"{c['keypoints']} kp: p50 {c['p50_ms_verify']:.0f} ms with verification, {c['p50_ms_noverify']:.0f} ms "
            f"without: x{c['ratio']:.3f}{where}")


def compare_precisions(rows: Sequence[dict]) -> list[dict]:
    """fp32 vs bf16 at each keypoint count: latency ratio, localized frames, median errors, and the
    per-frame difference between the two estimates' errors."""
    out = []
    by = {(r["keypoints"], r["precision"]): r for r in rows if r.get("method", "conditioned") == "conditioned"}
    for kp in sorted({r["keypoints"] for r in rows}):
        a, b = by.get((kp, "fp32")), by.get((kp, "bf16"))
        if a is None or b is None:
            continue

        def diff(key):
            x, y = a[key], b[key]
            return None if x is None or y is None else round(y - x, 5)

        both = [(ea, eb) for ea, eb in zip(a["errors_m"], b["errors_m"]) if ea is not None and eb is not None]
        same_loc = a["localized"] == b["localized"] and \
            [e is None for e in a["errors_m"]] == [e is None for e in b["errors_m"]]
        tol = BF16_TOLERANCE

        def within(key, abs_tol):
            x, y = a[key], b[key]
            if x is None or y is None:
                return x is None and y is None
            return y - x <= max(abs_tol, tol["relative"] * x)

        loses_nothing = bool(same_loc and within("median_error_m", tol["median_error_m"])
                             and within("median_error_deg", tol["median_error_deg"]))
        out.append({
            "keypoints": kp,
            "fp32_p50_ms": a["p50_ms"], "bf16_p50_ms": b["p50_ms"],
            "bf16_speedup_p50": round(a["p50_ms"] / b["p50_ms"], 3) if a["p50_ms"] and b["p50_ms"] else None,
            "fp32_localized": a["localized"], "bf16_localized": b["localized"], "frames": a["frames"],
            "fp32_median_error_m": a["median_error_m"], "bf16_median_error_m": b["median_error_m"],
            "fp32_median_error_deg": a["median_error_deg"], "bf16_median_error_deg": b["median_error_deg"],
            "median_error_m_diff": diff("median_error_m"), "median_error_deg_diff": diff("median_error_deg"),
            "per_frame_error_m_abs_diff_median": round(float(np.median([abs(x - y) for x, y in both])), 5)
            if both else None,
            "same_frames_localized": bool(same_loc),
            "bf16_loses_nothing": loses_nothing,
        })
    return out


def add_baseline_ratios(rows: Sequence[dict]) -> None:
    """``ratio_to_lighterglue`` (p50 / the LighterGlue pipeline's fp32 p50 at the same keypoint count, same
    run) on every conditioned row, plus ``lighterglue_p50_ms``."""
    base = {r["keypoints"]: r for r in rows if r.get("method") == BASELINE_METHOD and r["precision"] == "fp32"}
    for r in rows:
        b = base.get(r["keypoints"])
        if r.get("method") == BASELINE_METHOD or b is None or not r["p50_ms"] or not b["p50_ms"]:
            continue
        r["lighterglue_p50_ms"] = b["p50_ms"]
        r["ratio_to_lighterglue"] = round(r["p50_ms"] / b["p50_ms"], 3)
        if r["p95_ms"] and b["p95_ms"]:
            r["ratio_to_lighterglue_p95"] = round(r["p95_ms"] / b["p95_ms"], 3)


def target_check(rows: Sequence[dict], estimates: dict[str, float] | None = None) -> dict[str, Any]:
    """The issue's targets per conditioned precision: 1024 kp p50 / p95 / ratio to LighterGlue, 2048 kp p50."""
    out: dict[str, Any] = dict(TARGET)
    out["p50_ms_max_2048"] = TARGET_2048["p50_ms_max"]
    for r in rows:
        if r.get("method", "conditioned") != "conditioned" or r["p50_ms"] is None:
            continue
        if r["keypoints"] == TARGET_2048["keypoints"]:
            out.setdefault(r["precision"], {})["2048"] = {
                "p50_ms": r["p50_ms"], "met": bool(r["p50_ms"] <= TARGET_2048["p50_ms_max"])}
            continue
        if r["keypoints"] != TARGET["keypoints"]:
            continue
        ratio = r.get("ratio_to_lighterglue")
        entry = {"p50_ms": r["p50_ms"], "p95_ms": r["p95_ms"], "ratio_to_lighterglue": ratio,
                 "p50_met": bool(r["p50_ms"] <= TARGET["p50_ms_max"]),
                 "p95_met": bool(r["p95_ms"] is not None and r["p95_ms"] <= TARGET["p95_ms_max"]),
                 "ratio_met": None if ratio is None else bool(ratio <= TARGET["ratio_to_lighterglue_max"])}
        entry["met"] = bool(entry["p50_met"] and entry["p95_met"] and entry["ratio_met"] is not False)
        est = (estimates or {}).get(f"{r['keypoints']}kp-{r['precision']}")
        if est is not None:
            entry["p50_ms_with_reasoning_estimate"] = round(r["p50_ms"] + est, 2)
            entry["met_with_reasoning_estimate"] = bool(r["p50_ms"] + est <= TARGET["p50_ms_max"])
        out.setdefault(r["precision"], {}).update(entry)
    return out


def run_benchmark(config: LatencyConfig = LatencyConfig()) -> dict[str, Any]:
    from semcond_core.datasets import load_dataset

    t_start = time.perf_counter()
    load_before = load_average()
    ckpt = reasoning_checkpoint()
    test = list(load_dataset(config.scene, "test").images)
    if config.max_frames:
        test = test[: int(config.max_frames)]
    frames = [(f, f.load_image()) for f in test]
    sizes = sorted({f"{img.shape[1]}x{img.shape[0]}" for _, img in frames})
    maps: dict[int, Path] = {}
    base_maps: dict[int, Path] = {}
    for kp in config.keypoints:
        maps[kp] = ensure_map(config.scene, kp, config.cache_dir, progress=config.progress)
        if config.baseline_precisions:
            base_maps[kp] = ensure_map(config.scene, kp, config.cache_dir, progress=config.progress,
                                       method=BASELINE_METHOD)
    configs = [NodeConfig(kp, p, str(maps[kp])) for kp in config.keypoints for p in config.precisions]
    if config.verify_baseline:
        configs += [NodeConfig(kp, "fp32", str(maps[kp]), verify=False) for kp in config.keypoints]
    configs += [NodeConfig(kp, p, str(base_maps[kp]), method=BASELINE_METHOD)
                for kp in base_maps for p in config.baseline_precisions]
    ablation = {}
    if config.ablation_repeats > 0:
        from benchmarks.stage_ablation import run_ablation

        ablation = run_ablation([(kp, str(maps[kp])) for kp in config.keypoints], frames,
                                repeats=config.ablation_repeats, device=config.device)
    t_nodes = time.perf_counter()
    rows = measure_nodes(configs, frames, passes=config.passes, warmup_frames=config.warmup_frames,
                         timeout_s=config.timeout_s, startup_timeout_s=config.startup_timeout_s,
                         threads=config.threads, progress=config.progress,
                         inprocess_frames=config.inprocess_frames, reasoning_estimate=ckpt is None,
                         device=config.device)
    node_wall = time.perf_counter() - t_nodes
    load_after_nodes = load_average()
    add_baseline_ratios(rows)
    estimates = {f"{r['keypoints']}kp-{r['precision']}": r["reasoning_ms_estimate"] for r in rows
                 if r.get("reasoning_ms_estimate") is not None}
    payload: dict[str, Any] = {
        "benchmark": "latency",
        "scene": config.scene,
        "image_size": sizes[0] if len(sizes) == 1 else sizes,
        "method": "conditioned",
        "reasoning": ckpt is not None,
        "reasoning_weights": f"{ckpt.name} (sha256 {_sha(ckpt)})" if ckpt is not None else
        "none: no packaged checkpoint in semcond_core/weights/, maps built with --no-reasoning",
        "threads": config.threads,
        "device": config.device,
        "pacing": "ack: next image after the node's frame status for the previous one",
        "latency_definition": "publish(image) → receipt of the pose (frame status when not localized), "
                              "in the publishing process",
        "frames_per_config": (len(frames) * max(1, config.passes)),
        "warmup_frames": config.warmup_frames,
        "maps": {str(kp): str(p) for kp, p in maps.items()},
        "baseline": {"method": BASELINE_METHOD, "precisions": list(config.baseline_precisions),
                     "what": "the same node pipeline (retrieval, k map images, PnP) with XFeat + LighterGlue "
                             "matching of the query against each retrieved image (hloc-style), its own map",
                     "maps": {str(kp): str(p) for kp, p in base_maps.items()}},
        "results": rows,
        "stages_before_after": ablation,
        "precision_comparison": compare_precisions([r for r in rows if r.get("verify", True)]),
        "verification_cost": verification_cost(rows),
        "target": target_check([r for r in rows if r.get("verify", True)], estimates),
        "notes": {
            "stages_ms": "medians of the node's per-frame ~/frame_status timings (total = localization after "
                         "extraction: retrieval + matching + pnp + bookkeeping)",
            "stages_ms_inprocess": "the first timed frames also through semcond_core.localization.Localizer in "
                                   "this process, each right after the node answered it (same machine load); "
                                   "extract.* = ConditionedExtractor stages; compare with "
                                   "stages_ms_node_same_frames (the node's stages on those same frames), not with "
                                   "stages_ms (all frames)",
            "node_unaccounted_ms_p50": "median over frames of node latency - extract - total (the node's time in no "
                                       "stage: queue hand-off, publishing, counters)",
            "reasoning_ms_estimate": "only without a checkpoint: a random-init reasoning module timed in this "
                                     "process on each in-process frame's raw descriptors, under the config's "
                                     "precision; NOT included in p50/p95",
            "concurrency": "all configurations' nodes run at once, frames sent round-robin (one node busy at a "
                           "time), so the machine's background load hits every configuration alike",
            "bf16_tolerance": BF16_TOLERANCE,
        },
        "load_average": {"before": load_before, "after_nodes": load_after_nodes, "end": load_average(),
                         "note": "1/5/15-min load averages of this 2-core machine (anything above ~2 means "
                                 "another process competed for the CPU during the measurement)"},
        "node_phase_wall_s": round(node_wall, 1),
        "bench_wall_s": round(time.perf_counter() - t_start, 1),
    }
    return payload


def _sha(path: Path) -> str:
    from semcond_core.checkpoint import file_sha256

    return file_sha256(path)


def run(args: argparse.Namespace) -> int:
    omp = passive_omp_wait()          # before torch is loaded (see benchmarks.common.passive_omp_wait)
    set_threads(THREADS)
    quick = bool(getattr(args, "quick", False))
    device = str(getattr(args, "device", None) or "cpu")
    precisions = ("fp32", "fp16") if device.startswith("cuda") else PRECISIONS
    config = LatencyConfig(passes=1, max_frames=5, warmup_frames=1, inprocess_frames=2, ablation_repeats=2,
                           device=device, precisions=precisions) if quick else \
        LatencyConfig(device=device, precisions=precisions)
    payload = run_benchmark(config)
    payload["quick"] = quick
    payload["openmp"] = omp
    payload["machine"] = machine_info()
    write_json(args.json, payload)
    for r in payload["results"]:
        log.info("%s %d kp %s: p50 %.0f ms, p95 %.0f ms, %d/%d localized, peak RSS %s MB, ratio to LighterGlue %s",
                 r["method"], r["keypoints"], r["precision"], r["p50_ms"] or math.nan, r["p95_ms"] or math.nan,
                 r["localized"], r["frames"], r["peak_rss_mb"], r.get("ratio_to_lighterglue"))
    for r in payload["verification_cost"]:
        log.info("%s", describe_verification_cost(r))
    if getattr(args, "plot", None):
        plot(payload, args.plot)
    return 0


def plot(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    """Stacked node stages per configuration, with the end-to-end p50 / p95 marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = payload["results"]
    labels = [f"{r['keypoints']} kp\n{r['precision']}" + ("" if r.get("method", "conditioned") == "conditioned"
                                                           else f"\n{r['method']}") for r in rows]
    fig, ax = plt.subplots(figsize=(8.0, 4.6))
    bottom = np.zeros(len(rows))
    for stage, colour in (("extract", "tab:blue"), ("retrieval", "tab:green"), ("matching", "tab:orange"),
                          ("pnp", "tab:purple")):
        v = np.array([r["stages_ms"].get(stage, 0.0) for r in rows])
        ax.bar(labels, v, bottom=bottom, color=colour, label=stage)
        bottom += v
    ax.plot(labels, [r["p50_ms"] for r in rows], "k_", ms=30, mew=2, label="end-to-end p50")
    ax.plot(labels, [r["p95_ms"] for r in rows], "r_", ms=30, mew=1.5, label="end-to-end p95")
    ax.axhline(TARGET["p50_ms_max"], color="0.5", ls=":", lw=1, label=f"target p50 ({TARGET['keypoints']} kp)")
    ax.set_ylabel("ms per frame")
    ax.set_title(f"localizer node latency, {payload['image_size']}, {payload['threads']} threads", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
