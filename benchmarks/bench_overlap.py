"""Node ``overlap`` on vs off (issue #12): throughput and latency of the localizer node, same run.

``semcond bench overlap --json OUT [--quick]``: the map and test frames of ``bench latency`` (synthetic:small,
640×480, conditioned without reasoning, 1024 keypoints), two nodes started side by side (``overlap`` false /
true, otherwise the same parameters, ``queue_size`` 1), driven one after the other in alternating blocks so
that machine load hits both alike:

* **stream**: a block of ``frames`` images published every ``period_s`` (faster than either node answers),
  then wait for the last one; ``throughput_fps`` = frames answered / (last answer − first publish),
  ``latency_ms`` = publish → answer of the answered frames (queueing included: what a user sees);
* **ack**: frames sent one at a time, the next only after the answer (no queueing; overlap cannot help
  here, so this shows what it costs a lone frame).

``keep_overlap`` in the JSON: overlap raises stream throughput by ≥ 5 % without raising the ack p50 by more
than 5 % (the node default follows it). Latency/throughput are loaded figures on a shared machine: compare
the two columns, not absolute numbers.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import random
import statistics
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.common import load_average, machine_info, passive_omp_wait, set_threads, write_json

log = logging.getLogger(__name__)

KEEP_THROUGHPUT_GAIN = 1.05
KEEP_LATENCY_COST = 1.05


@dataclass(frozen=True)
class OverlapConfig:
    keypoints: int = 1024
    frames: int = 10            # per stream block
    period_s: float = 0.05      # 20 Hz: faster than the node answers on this CPU
    blocks: int = 2             # stream blocks per node, alternating
    ack_frames: int = 6         # ack-paced frames per node, alternating frame by frame
    threads: int = 2
    timeout_s: float = 120.0


class _Io:
    def __init__(self, label: str, proc: Any) -> None:
        self.label, self.proc = label, proc
        self.sent: dict[int, float] = {}
        self.answer: dict[int, float] = {}
        self.localized: dict[int, bool] = {}


def _p50(v: list[float]) -> float | None:
    return round(statistics.median(v), 1) if v else None


def run_overlap(cfg: OverlapConfig = OverlapConfig()) -> dict[str, Any]:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    from benchmarks.bench_latency import SCENE, ensure_map
    from semcond_core.datasets import load_dataset
    from semcond_ros import conversions as conv
    from semcond_ros.harness import LocalizerProcess, RosClient, wait_until_ready

    map_dir = ensure_map(SCENE, cfg.keypoints, progress=False)
    frames = [(f, f.load_image()) for f in load_dataset(SCENE, "test").images]
    domain = random.Random(os.getpid() ^ time.time_ns()).randint(1, 200)
    load_before = load_average()
    ios: dict[bool, _Io] = {}
    client = None
    try:
        for overlap in (False, True):
            params = {"max_keypoints": cfg.keypoints, "qos": "reliable", "num_threads": cfg.threads,
                      "publish_tf": False, "gate": False, "overlap": overlap, "queue_size": 1}
            ios[overlap] = _Io("on" if overlap else "off",
                               LocalizerProcess(map_dir, params=params, domain_id=domain).start())
        client = RosClient("semcond_bench_overlap", domain_id=domain)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {}
        for key, io in ios.items():
            pubs[key] = (client.node.create_publisher(Image, io.proc.topic("image"), qos),
                         client.node.create_publisher(CameraInfo, io.proc.topic("camera_info"), qos))

            def on_status(msg, io=io):
                if msg.status:
                    ns = conv.stamp_to_ns(msg.header.stamp)
                    io.answer[ns] = time.monotonic()
                    io.localized[ns] = any(kv.key == "localized" and kv.value == "true" for kv in msg.status[0].values)

            client.node.create_subscription(DiagnosticArray, f"{io.proc.node_name}/frame_status", on_status,
                                            QoSProfile(depth=100))
        for key, io in ios.items():
            wait_until_ready(client, io.proc, pubs[key][0], timeout=600)
        counter = iter(range(1, 10 ** 9))

        def send(key: bool, frame, img) -> int:
            ns = 1_780_000_000 * 10 ** 9 + next(counter) * 50_000_000
            pub_img, pub_info = pubs[key]
            pub_info.publish(conv.camera_to_info_msg(frame.camera, ns, "camera_optical"))
            ios[key].sent[ns] = time.monotonic()
            pub_img.publish(conv.numpy_to_image_msg(img, stamp_ns=ns, frame_id="camera_optical"))
            return ns

        for key in ios:                                   # warm-up: one ack-paced frame each
            ns = send(key, *frames[0])
            client.wait_for(lambda: ns in ios[key].answer, cfg.timeout_s)
        stream: dict[bool, list[dict]] = {k: [] for k in ios}
        for b in range(cfg.blocks):
            for key in (ios if b % 2 == 0 else list(ios)[::-1]):
                io = ios[key]
                stamps = []
                t_next = time.monotonic()
                for k in range(cfg.frames):
                    stamps.append(send(key, *frames[(b * cfg.frames + k) % len(frames)]))
                    t_next += cfg.period_s
                    client.wait_for(lambda: False, max(0.0, t_next - time.monotonic()), poll=0.002)
                client.wait_for(lambda: stamps[-1] in io.answer, cfg.timeout_s)
                client.wait_for(lambda: False, 0.5)       # late answers of dropped-but-running frames
                done = [ns for ns in stamps if ns in io.answer]
                span = max(io.answer[ns] for ns in done) - io.sent[stamps[0]] if done else math.nan
                stream[key].append({"answered": len(done), "sent": len(stamps), "span_s": round(span, 3),
                                    "localized": sum(io.localized[ns] for ns in done),
                                    "latency_ms": [round(1e3 * (io.answer[ns] - io.sent[ns]), 1) for ns in done]})
        ack: dict[bool, list[float]] = {k: [] for k in ios}
        for k in range(cfg.ack_frames):
            for key in (ios if k % 2 == 0 else list(ios)[::-1]):
                ns = send(key, *frames[k % len(frames)])
                if client.wait_for(lambda: ns in ios[key].answer, cfg.timeout_s):
                    ack[key].append(1e3 * (ios[key].answer[ns] - ios[key].sent[ns]))
    finally:
        if client is not None:
            client.close()
        for io in ios.values():
            io.proc.stop()
    rows = {}
    for key, io in ios.items():
        answered = sum(s["answered"] for s in stream[key])
        span = sum(s["span_s"] for s in stream[key])
        lat = [v for s in stream[key] for v in s["latency_ms"]]
        rows[io.label] = {"overlap": key, "throughput_fps": round(answered / span, 3) if span > 0 else None,
                          "stream_latency_p50_ms": _p50(lat),
                          "stream_latency_p95_ms": round(float(np.percentile(lat, 95)), 1) if lat else None,
                          "answered": answered, "sent": sum(s["sent"] for s in stream[key]),
                          "localized": sum(s["localized"] for s in stream[key]),
                          "ack_p50_ms": _p50(ack[key]), "ack_frames": len(ack[key]), "blocks": stream[key]}
    on, off = rows["on"], rows["off"]
    gain = on["throughput_fps"] / off["throughput_fps"] if on["throughput_fps"] and off["throughput_fps"] else None
    cost = on["ack_p50_ms"] / off["ack_p50_ms"] if on["ack_p50_ms"] and off["ack_p50_ms"] else None
    return {"config": cfg.__dict__, "map": str(map_dir), "results": rows,
            "throughput_ratio_on_off": round(gain, 3) if gain else None,
            "ack_p50_ratio_on_off": round(cost, 3) if cost else None,
            "stream_p50_ratio_on_off": round(on["stream_latency_p50_ms"] / off["stream_latency_p50_ms"], 3)
            if on["stream_latency_p50_ms"] and off["stream_latency_p50_ms"] else None,
            "keep_overlap": bool(gain and cost and gain >= KEEP_THROUGHPUT_GAIN and cost <= KEEP_LATENCY_COST),
            "keep_rule": f"throughput on/off >= {KEEP_THROUGHPUT_GAIN} and ack p50 on/off <= {KEEP_LATENCY_COST}",
            "load_average_before": load_before, "load_average_after": load_average()}


def run(args: argparse.Namespace) -> int:
    omp = passive_omp_wait()
    set_threads(2)
    quick = bool(getattr(args, "quick", False))
    cfg = OverlapConfig(frames=6, blocks=2, ack_frames=2) if quick else OverlapConfig()
    payload = run_overlap(cfg)
    payload["quick"], payload["openmp"], payload["machine"] = quick, omp, machine_info()
    write_json(args.json, payload)
    for label, r in payload["results"].items():
        log.info("overlap %s: %.2f frames/s, stream p50 %s ms, ack p50 %s ms", label, r["throughput_fps"] or math.nan,
                 r["stream_latency_p50_ms"], r["ack_p50_ms"])
    return 0
