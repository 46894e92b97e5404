"""Bounded time and memory on hostile inputs (issue #15): huge frames through the node, corrupt maps.

``semcond bench hostile --json OUT [--plot PNG] [--quick]``. Everything is real:

* **frames**: one node (``python -m semcond_ros.localizer_node``, loopback DDS, reliable QoS,
  ``num_threads`` 2) on the 640×480 ``synthetic:small`` map (1024 keypoints, cached like ``bench
  latency``); a test frame is upscaled to each size in :data:`FRAME_SIZES` (up to the 50 MP hard
  bound; raw Image, and CompressedImage JPEG) with its CameraInfo scaled to match, and sent with ack pacing, sizes round-robin so machine
  load hits every size alike. Per size: end-to-end latency (publish → answer), the node's own latency
  (receipt → answer, its ``~/frame_status``), localized count, pose error; ratios to the map-sized
  (640×480) frame of the same run; the node's peak RSS (``VmHWM``) at the end. A frame above the bound
  is refused from its header fields: its refusal is timed in this process.
* **maps**: each corrupt map of the issue (copies of the same map, damaged) is given to the node and to
  ``semcond localize``; wall time to exit and peak RSS of the process (``VmHWM``, polled), exit code and the
  number of stderr lines. Baseline of the same run: the node loading the intact map up to "ready".
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import load_average, machine_info, passive_omp_wait, save_figure, write_json

log = logging.getLogger(__name__)

#: (width, height, encoding): the map's size first (the baseline), then larger, up to the hard bound
FRAME_SIZES: tuple[tuple[int, int, str], ...] = (
    (640, 480, "bgr8"), (1280, 960, "bgr8"), (4000, 3000, "bgr8"), (4000, 3000, "mono8"),
    (8000, 6000, "mono8"), (8160, 6120, "mono8"), (4000, 3000, "jpeg"), (8000, 6000, "jpeg"),
)
SCENE = "synthetic:small"
KEYPOINTS = 1024


def _wait_peak_rss(proc: subprocess.Popen, timeout: float) -> tuple[int, float]:
    """(exit code, peak RSS MiB) of a child: its ``VmHWM`` polled every 5 ms until it exits (``wait4``'s
    ``ru_maxrss`` would report the parent's RSS copied at fork), killed after ``timeout`` s."""
    from benchmarks.bench_latency import vm_status_mb

    deadline, peak = time.monotonic() + timeout, 0.0
    while proc.poll() is None:
        peak = max(peak, vm_status_mb(proc.pid).get("VmHWM", 0.0))
        if time.monotonic() > deadline:
            proc.kill()
        time.sleep(0.005)
    return int(proc.returncode), peak


def _run_measured(argv: list[str], env: dict[str, str], timeout: float = 120.0) -> dict[str, Any]:
    t0 = time.monotonic()
    with tempfile.TemporaryFile("w+") as err_file:
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=err_file, text=True)
        code, rss = _wait_peak_rss(proc, timeout)
        seconds = time.monotonic() - t0
        err_file.seek(0)
        err = err_file.read()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return {"exit_code": code, "seconds": round(seconds, 3), "peak_rss_mb": round(rss, 1),
            "stderr_lines": len(lines), "traceback": "Traceback" in err, "message": lines[-1] if lines else ""}


def _damages() -> dict[str, Any]:
    def garbage(p: Path) -> None:
        p.write_bytes(np.random.default_rng(0).integers(0, 256, p.stat().st_size, dtype=np.uint8).tobytes())

    def edit(d: Path, fn) -> None:
        import yaml

        meta = yaml.safe_load((d / "map.yaml").read_text())
        fn(meta)
        (d / "map.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))

    return {
        "points3D.bin same-size garbage": lambda d: (garbage(d / "sfm" / "points3D.bin"), d)[1],
        "features.h5 same-size garbage": lambda d: (garbage(d / "features.h5"), d)[1],
        "database.db random bytes": lambda d: (garbage(d / "database.db"), d)[1],
        "map.yaml Latin-1 byte": lambda d: (open(d / "map.yaml", "ab").write(b"# \xe9\n"), d)[1],
        "map.yaml binary garbage": lambda d: (garbage(d / "map.yaml"), d)[1],
        "map path is a file": lambda d: d / "map.yaml",
        "map without hashes (old)": lambda d: (edit(d, lambda m: m.pop("files")), d)[1],
        "settings of the wrong type":
            lambda d: (edit(d, lambda m: m["settings"].__setitem__("max_keypoints", "many")), d)[1],
    }


def measure_maps(map_dir: Path, domain_id: int) -> dict[str, Any]:
    from semcond_ros.dds import dds_env

    env = dds_env(domain_id=domain_id)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="semcond-hostile-") as tmp:
        for name, damage in _damages().items():
            d = Path(tmp) / name.replace(" ", "_")
            shutil.copytree(map_dir, d)
            target = damage(d)
            rows[name] = {
                "node": _run_measured([sys.executable, "-m", "semcond_ros.localizer_node", "--ros-args", "-p",
                                       f"map:={target}"], env),
                "cli": _run_measured([sys.executable, "-m", "semcond_core.cli", "localize", str(target),
                                      "synthetic:x", "--results", str(Path(tmp) / "r.txt")], env),
            }
            log.info("%s: node %s", name, rows[name]["node"])
    return rows


def _node_ready_baseline(map_dir: Path, domain_id: int) -> dict[str, Any]:
    """The node loading the intact map: seconds until its "ready" line, and its peak RSS then."""
    from semcond_ros.harness import LocalizerProcess

    from benchmarks.bench_latency import vm_status_mb

    t0 = time.monotonic()
    proc = LocalizerProcess(map_dir, params={"num_threads": 2}, domain_id=domain_id).start()
    try:
        while proc.alive and "ready:" not in proc.log_text() and time.monotonic() - t0 < 300:
            time.sleep(0.05)
        return {"seconds": round(time.monotonic() - t0, 3),
                "peak_rss_mb": round(vm_status_mb(proc.pid).get("VmHWM", math.nan), 1)}
    finally:
        proc.stop()


def _frame(image: np.ndarray, width: int, height: int, encoding: str) -> np.ndarray:
    import cv2

    big = cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
    return cv2.cvtColor(big, cv2.COLOR_BGR2GRAY) if encoding == "mono8" else big


def _message(image: np.ndarray, encoding: str, ns: int):
    """sensor_msgs/Image, or CompressedImage (JPEG, quality 90) for ``jpeg``."""
    from semcond_ros import conversions as conv

    if encoding != "jpeg":
        return conv.numpy_to_image_msg(image, stamp_ns=ns, frame_id="camera")
    import cv2
    from sensor_msgs.msg import CompressedImage

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    msg = CompressedImage(format="jpeg", data=buf.tobytes())
    msg.header.stamp.sec, msg.header.stamp.nanosec = conv.ns_to_stamp_fields(ns)
    msg.header.frame_id = "camera"
    return msg


def measure_frames(map_dir: Path, frames: list, passes: int, domain_id: int) -> dict[str, Any]:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    from semcond_core.evaluation import pose_error
    from semcond_ros import conversions as conv
    from semcond_ros.harness import LocalizerProcess, RosClient, wait_until_ready

    from benchmarks.bench_latency import vm_status_mb

    client = RosClient("bench_hostile", domain_id=domain_id)
    proc = LocalizerProcess(map_dir, params={"qos": "reliable", "num_threads": 2,
                                             "compressed_topic": "image/compressed"}, domain_id=domain_id).start()
    qos = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
    pub_image = client.node.create_publisher(Image, proc.topic("image"), qos)
    pub_jpeg = client.node.create_publisher(CompressedImage, proc.topic("image/compressed"), qos)
    pub_info = client.node.create_publisher(CameraInfo, proc.topic("camera_info"), qos)
    status: dict[int, tuple[dict, float]] = {}
    poses: dict[int, Any] = {}
    key = lambda m: conv.stamp_to_ns(m.header.stamp)  # noqa: E731
    client.node.create_subscription(DiagnosticArray, f"{proc.node_name}/frame_status", lambda m: status.__setitem__(
        key(m), ({kv.key: kv.value for kv in m.status[0].values}, time.monotonic())), 50)
    client.node.create_subscription(PoseStamped, proc.topic("pose"), lambda m: poses.__setitem__(key(m), m), 50)
    rss_map_sized = math.nan
    rows: dict[str, dict[str, list]] = {f"{w}x{h} {e}": {"e2e": [], "node": [], "err_m": [], "ok": []}
                                        for w, h, e in FRAME_SIZES}
    ns = 1_770_000_000 * 10**9
    try:
        wait_until_ready(client, proc, pub_image, timeout=600)
        for p in range(passes + 1):  # pass 0 warms every size up (not timed)
            for k, (frame, image) in enumerate(frames):
                for w, h, enc in FRAME_SIZES:
                    ns += 50_000_000
                    big = _frame(image, w, h, enc)
                    cam = frame.camera.scaled(w / frame.camera.width, h / frame.camera.height)
                    msg = _message(big, enc, ns)
                    del big
                    pub_info.publish(conv.camera_to_info_msg(cam, ns, "camera"))
                    t0 = time.monotonic()
                    (pub_jpeg if enc == "jpeg" else pub_image).publish(msg)
                    del msg
                    ok = client.wait_for(lambda: ns in status, 120, abort=lambda: not proc.alive)
                    if p == 0:
                        if k == 0 and (w, h, enc) == FRAME_SIZES[0]:
                            rss_map_sized = vm_status_mb(proc.pid).get("VmHWM", math.nan)
                        continue
                    row = rows[f"{w}x{h} {enc}"]
                    if not ok:
                        row["ok"].append(False)
                        continue
                    vals, t_status = status[ns]
                    row["e2e"].append(1e3 * (t_status - t0))
                    row["node"].append(float(vals.get("latency_ms", "nan")))
                    loc = vals.get("localized") == "true" and client.wait_for(lambda: ns in poses, 5)
                    row["ok"].append(bool(loc))
                    row["err_m"].append(pose_error(conv.pose_from_ros(poses[ns].pose), frame.cam_from_world)[0]
                                        if loc else math.inf)
                    log.info("%dx%d %s: %.0f ms e2e, %.0f ms in node, localized %s", w, h, enc, row["e2e"][-1],
                             row["node"][-1], loc)
        mem = vm_status_mb(proc.pid)
        text = proc.log_text()
    finally:
        code = proc.stop()
        client.close()
    base = rows[f"{FRAME_SIZES[0][0]}x{FRAME_SIZES[0][1]} {FRAME_SIZES[0][2]}"]
    b_e2e, b_node = float(np.median(base["e2e"])), float(np.median(base["node"]))
    out = {}
    for name, r in rows.items():
        e2e, node = float(np.median(r["e2e"])), float(np.median(r["node"]))
        out[name] = {"frames": len(r["ok"]), "localized": int(sum(r["ok"])),
                     "e2e_p50_ms": round(e2e, 1), "node_p50_ms": round(node, 1),
                     "e2e_ratio": round(e2e / b_e2e, 2), "node_ratio": round(node / b_node, 2),
                     "median_error_m": round(float(np.median(r["err_m"])), 5) if r["err_m"] else None}
    return {"sizes": out, "node_peak_rss_mb": round(mem.get("VmHWM", math.nan), 1),
            "node_peak_rss_mb_after_first_map_sized_frame": round(rss_map_sized, 1), "node_exit_code": code,
            "tracebacks_in_node_log": text.count("Traceback")}


def time_refusal_above_bound(repeats: int = 200) -> dict[str, Any]:
    """Refusing a frame that declares more than MAX_PIXELS (8000×7000 bgr8): µs, from its header fields."""
    from types import SimpleNamespace

    from semcond_core import frame_policy
    from semcond_core.datasets.bag import ConversionError

    msg = SimpleNamespace(encoding="bgr8", width=8000, height=7000, step=24000, data=b"", is_bigendian=0)
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        try:
            frame_policy.prepare_image_message(msg, 640, None)
        except ConversionError:
            pass
        t.append(time.perf_counter() - t0)
    return {"median_us": round(1e6 * float(np.median(t)), 2), "max_pixels": frame_policy.MAX_PIXELS}


def run(args: argparse.Namespace) -> int:
    omp = passive_omp_wait()
    from semcond_core.datasets import load_dataset

    from benchmarks.bench_latency import ensure_map

    quick = bool(getattr(args, "quick", False))
    domain_id = int(os.environ.get("ROS_DOMAIN_ID") or 0) or 77
    load_before = load_average()
    map_dir = ensure_map(SCENE, KEYPOINTS, progress=False)
    test = load_dataset(SCENE, "test")
    frames = [(im, im.load_image()) for im in test.images[: (1 if quick else 3)]]
    payload: dict[str, Any] = {"scene": SCENE, "keypoints": KEYPOINTS, "quick": quick, "openmp": omp}
    payload["refusal_above_bound"] = time_refusal_above_bound()
    payload["maps_baseline_intact_node_ready"] = _node_ready_baseline(map_dir, domain_id)
    payload["maps"] = measure_maps(map_dir, domain_id)
    payload["frames"] = measure_frames(map_dir, frames, passes=1 if quick else 2, domain_id=domain_id)
    maps = payload["maps"].values()
    payload["targets"] = {
        "corrupt_map_max_seconds": max(r[k]["seconds"] for r in maps for k in ("node", "cli")),
        "corrupt_map_max_peak_rss_mb": max(r[k]["peak_rss_mb"] for r in maps for k in ("node", "cli")),
        "corrupt_map_all_exit_2_one_line": all(r[k]["exit_code"] == 2 and r[k]["stderr_lines"] == 1
                                               and not r[k]["traceback"] for r in maps for k in ("node", "cli")),
        "frame_max_node_ratio": max(r["node_ratio"] for r in payload["frames"]["sizes"].values()),
        "frame_max_e2e_ratio": max(r["e2e_ratio"] for r in payload["frames"]["sizes"].values()),
        "node_peak_rss_mb": payload["frames"]["node_peak_rss_mb"],
    }
    payload["load_average"] = {"before": load_before, "after": load_average()}
    payload["machine"] = machine_info()
    write_json(args.json, payload)
    if getattr(args, "plot", None):
        plot(payload, args.plot)
    return 0


def plot(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = payload["frames"]["sizes"]
    names = list(sizes)
    fig, ax = plt.subplots(figsize=(8, 4))
    x = np.arange(len(names))
    ax.bar(x - 0.2, [sizes[n]["node_p50_ms"] for n in names], 0.4, label="in the node (receipt → answer)")
    ax.bar(x + 0.2, [sizes[n]["e2e_p50_ms"] for n in names], 0.4, label="end to end (publish → answer)")
    ax.axhline(2 * sizes[names[0]]["node_p50_ms"], color="k", ls="--", lw=1, label="2× map-sized frame (node)")
    ax.set_xticks(x, names, rotation=20, fontsize=8)
    ax.set_ylabel("median latency (ms)")
    ax.set_title(f"frame size vs latency (node peak RSS {payload['frames']['node_peak_rss_mb']:.0f} MB)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
