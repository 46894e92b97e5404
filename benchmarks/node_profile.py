"""Where a localizer-node frame's milliseconds go, and a paired A/B of two code trees (issue #12).

``python -m benchmarks.node_profile --json OUT [--tree A=PATH --tree B=PATH] [--keypoints 1024 2048]``

Settings of ``semcond bench latency`` (``synthetic:small`` map, 640×480, fp32, verification on, ``num_threads``
2, reliable QoS, ack pacing, gate off): one node per (tree, keypoint count), all started before measuring,
frames sent round-robin (frame k to every node, then k+1; the profiled nodes' order rotates by one each frame, so
none always follows the same node), so host drift hits every node alike. Each tree is
a directory put first on the node's ``PYTHONPATH`` (e.g. an export of another commit); nodes get the
``profile`` parameter (ignored by trees without it), so a tree that has it reports per-frame marks
(``prof_*``, :mod:`semcond_ros.frame_clock`).

Per node: end-to-end p50 (publish → pose, this process), the node's own latency, its stages, the marks
(medians, and the step between consecutive marks), GC, and from ``/proc`` over the timed frames: CPU ms,
minor page faults, voluntary / involuntary context switches per frame, threads, and the busiest threads.
``--inprocess``: after the nodes answered a frame, the same frame is also extracted by a
:class:`~semcond_core.localization.Localizer` in this process (per keypoint count; page faults and context
switches of this process around it), as ``bench latency``'s ``stages_ms_inprocess`` does.

Paired: per frame, the end-to-end ratio of every tree to the first one (each the mean over the tree's ``--copies``
nodes: identical code in separate processes spread by ~5 % in p50, so a tree is best measured in several), the ratio
of their p50s, and whether every node published the same poses (and inlier counts). ``--companion`` nodes get the
frames too (the other configurations of ``bench latency``) and are not reported. Writes JSON; asserts nothing.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from benchmarks.common import load_average, passive_omp_wait, set_threads, write_json

log = logging.getLogger(__name__)

T0_NS = 1_770_000_000 * 1_000_000_000
#: ``-P``: the working directory is not put first on sys.path, so each node imports its tree's code
NODE_COMMAND = [sys.executable, "-P", "-m", "semcond_ros.localizer_node"]


def proc_counters(pid: int | str = "self") -> dict[str, float]:
    """CPU seconds (user+system), minor/major page faults, voluntary/involuntary context switches, threads."""
    out: dict[str, float] = {}
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        tck = os.sysconf("SC_CLK_TCK")
        out.update(cpu_s=(int(f[11]) + int(f[12])) / tck, minflt=int(f[7]), majflt=int(f[9]), threads=int(f[17]))
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                out["vcsw"] = int(line.split()[1])
            elif line.startswith("nonvoluntary_ctxt_switches:"):
                out["ivcsw"] = int(line.split()[1])
    except (OSError, IndexError, ValueError):
        pass
    return out


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """tid → (comm, CPU seconds) of every thread of ``pid``."""
    out: dict[int, tuple[str, float]] = {}
    tck = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            raw = (task / "stat").read_text()
            comm = raw[raw.index("(") + 1: raw.rindex(")")]
            f = raw.rsplit(")", 1)[1].split()
            out[int(task.name)] = (comm, (int(f[11]) + int(f[12])) / tck)
        except (OSError, ValueError, IndexError):
            continue
    return out


def _delta(a: dict[str, float], b: dict[str, float], n: int) -> dict[str, float]:
    d = {k: (b[k] - a[k]) / max(1, n) for k in ("minflt", "majflt", "vcsw", "ivcsw") if k in a and k in b}
    if "cpu_s" in a and "cpu_s" in b:
        d["cpu_ms"] = 1e3 * (b["cpu_s"] - a["cpu_s"]) / max(1, n)
    return {k: round(v, 2) for k, v in d.items()}


@dataclass
class _Node:
    tree: str
    keypoints: int
    proc: Any
    pub_image: Any = None
    pub_info: Any = None
    poses: dict = field(default_factory=dict)     # stamp → ((position, orientation), receipt time)
    status: dict = field(default_factory=dict)    # stamp → (values, receipt time)
    sent: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.tree}-{self.keypoints}kp"


def _med(v: Sequence[float]) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return round(float(statistics.median(v)), 3) if v else None


def _node_row(n: _Node, stamps: Sequence[int], counters: dict, threads: list) -> dict[str, Any]:
    e2e, node_lat, keys, detail = [], [], {}, []
    for ns in stamps:
        st = n.status.get(ns)
        if st is None:
            continue
        vals, t_status = st
        t_ans = n.poses[ns][1] if ns in n.poses else t_status
        e2e.append(1e3 * (t_ans - n.sent[ns]))
        node_lat.append(float(vals.get("latency_ms", "nan")))
        detail.append({k: float(v) for k, v in vals.items() if k.startswith(("time_", "prof_")) and k != "prof_thread"})
        for k, v in vals.items():
            if k.startswith(("time_", "prof_")) and k.endswith("_ms"):
                keys.setdefault(k, []).append(float(v))
    marks = {k[5:-3]: _med(v) for k, v in keys.items() if k.startswith("prof_")
             and not k.startswith(("prof_dur_", "prof_before_")) and k != "prof_gc_ms"}
    order = sorted((k for k, v in marks.items() if v is not None), key=lambda k: marks[k])
    steps, prev = {}, ("callback", 0.0)
    for k in order:
        steps[f"{prev[0]}→{k}"] = round(marks[k] - prev[1], 3)
        prev = (k, marks[k])
    return {
        "tree": n.tree, "keypoints": n.keypoints, "frames": len(stamps), "answered": len(e2e),
        "localized": sum(ns in n.poses for ns in stamps),
        "p50_ms": _med(e2e), "p95_ms": round(float(np.percentile(e2e, 95)), 2) if e2e else None,
        "node_latency_p50_ms": _med(node_lat),
        "outside_node_ms_p50": _med([a - b for a, b in zip(e2e, node_lat)]),
        "stages_ms": {k[5:-3]: _med(v) for k, v in keys.items() if k.startswith("time_")},
        "extract_parts_ms": {k[9:-3]: _med(v) for k, v in keys.items() if k.startswith("prof_dur_")},
        "before_callback_ms": {k[12:-3]: _med(v) for k, v in keys.items() if k.startswith("prof_before_")},
        "marks_ms": {k: marks[k] for k in order}, "steps_ms": steps,
        "gc_ms_per_frame_mean": round(float(np.mean(keys["prof_gc_ms"])), 3) if "prof_gc_ms" in keys else None,
        "gc_ms_max": round(float(np.max(keys["prof_gc_ms"])), 3) if "prof_gc_ms" in keys else None,
        "per_frame": counters, "busiest_threads": threads,
        "e2e_ms": [round(x, 2) for x in e2e],
        "extract_ms": [round(x, 2) for x in keys.get("time_extract_ms", [])],
        "frames_detail": detail,
    }


def _e2e(n: _Node, ns: int) -> float | None:
    st = n.status.get(ns)
    if st is None:
        return None
    return 1e3 * ((n.poses[ns][1] if ns in n.poses else st[1]) - n.sent[ns])


def _paired(nodes: Sequence[_Node], stamps: Sequence[int]) -> list[dict[str, Any]]:
    """Per keypoint count, every tree against the first: per frame the ratio of the trees' end-to-end latencies
    (each the mean over the tree's copies), the ratio of their p50s over all their copies' frames, and whether
    every copy published the same poses and inlier counts as the first tree's first copy."""
    out = []
    for kp in sorted({n.keypoints for n in nodes}):
        by: dict[str, list[_Node]] = {}
        for n in nodes:
            if n.keypoints == kp:
                by.setdefault(n.tree.split("#")[0], []).append(n)
        (base_name, base), *others = by.items()
        ref = base[0]
        for name, group in others:
            ratios, p50s = [], {base_name: [], name: []}
            same_pose = same_inl = frames = 0
            for ns in stamps:
                a = [_e2e(n, ns) for n in base]
                b = [_e2e(n, ns) for n in group]
                if None in a or None in b:
                    continue
                frames += 1
                ratios.append(float(np.mean(b)) / float(np.mean(a)))
                p50s[base_name] += a
                p50s[name] += b
                same_pose += all(n.poses.get(ns, (None,))[0] == ref.poses.get(ns, (None,))[0] for n in base + group)
                same_inl += all(n.status[ns][0].get("num_inliers") == ref.status[ns][0].get("num_inliers")
                                for n in base + group)
            out.append({"keypoints": kp, "base": base_name, "tree": name, "copies": [len(base), len(group)],
                        "frames": frames, "ratio_per_frame_median": _med(ratios),
                        "p50_ms": {k: _med(v) for k, v in p50s.items()},
                        "ratio_of_p50": round(_med(p50s[name]) / _med(p50s[base_name]), 4) if frames else None,
                        "frames_faster": sum(r < 1 for r in ratios),
                        "identical_poses": same_pose, "identical_inliers": same_inl})
    return out


def run(trees: dict[str, str], keypoints: Sequence[int], passes: int, warmup: int, inprocess: bool,
        domain_id: int, timeout_s: float = 60.0, companions: Sequence[str] = (), profile: bool = True,
        copies: int = 1, idle_s: float = 0.0) -> dict[str, Any]:
    """``idle_s`` > 0: every other timed frame waits that long before it is sent (all nodes idle meanwhile, as
    the conditioned nodes of ``bench latency`` do while its LighterGlue nodes work); ``after_idle`` compares the two
    kinds of frame, with each node's page faults around them. ``companions``: ``KP:PRECISION[:METHOD]`` nodes of
    the first tree that get every frame too (after the profiled ones, like the other configurations of
    ``bench latency``), not reported."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    from benchmarks.bench_latency import NodeConfig, InProcessStages, ensure_map
    from semcond_core.datasets import load_dataset
    from semcond_ros import conversions as conv
    from semcond_ros.harness import LocalizerProcess, RosClient, wait_until_ready

    load_before = load_average()
    frames = [(f, f.load_image()) for f in load_dataset("synthetic:small", "test").images]
    maps = {kp: str(ensure_map("synthetic:small", kp, progress=False)) for kp in keypoints}
    extra = []
    for c in companions:
        kp, prec, *method = c.split(":")
        m = method[0] if method else "conditioned"
        extra.append((int(kp), prec, m, str(ensure_map("synthetic:small", int(kp), progress=False, method=m))))
    nodes: list[_Node] = []
    client = None
    inproc = None
    try:
        for kp in keypoints:
            for (tree, spec), copy in [(t, c) for c in range(copies) for t in trees.items()]:
                path, *extra_params = spec.split(",")
                tree = f"{tree}#{copy}" if copies > 1 else tree
                env = dict(os.environ)
                env["PYTHONPATH"] = os.pathsep.join([path] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                                             if p and p != path])
                params = {"precision": "fp32", "max_keypoints": kp, "device": "cpu", "qos": "reliable",
                          "num_threads": 2, "publish_tf": False, "verify": True, "gate": False, "profile": profile}
                params.update(dict(kv.split("=", 1) for kv in extra_params))
                nodes.append(_Node(tree, kp, LocalizerProcess(maps[kp], params=params, env=env, domain_id=domain_id,
                                                              command=NODE_COMMAND).start()))
        first = next(iter(trees.values())).split(",")[0]
        for kp, prec, m, mdir in extra:
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join([first, env.get("PYTHONPATH", "")])
            params = {"precision": prec, "max_keypoints": kp, "device": "cpu", "qos": "reliable", "num_threads": 2,
                      "publish_tf": False, "verify": True, "gate": False}
            nodes.append(_Node(f"companion-{prec}-{m}", kp, LocalizerProcess(mdir, params=params, env=env,
                                                                             domain_id=domain_id,
                                                                             command=NODE_COMMAND).start()))
        client = RosClient("semcond_node_profile", domain_id=domain_id)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        for n in nodes:
            n.pub_image = client.node.create_publisher(Image, n.proc.topic("image"), qos)
            n.pub_info = client.node.create_publisher(CameraInfo, n.proc.topic("camera_info"), qos)

            def on_pose(msg, n=n):
                p, q = msg.pose.position, msg.pose.orientation
                n.poses[conv.stamp_to_ns(msg.header.stamp)] = ((p.x, p.y, p.z, q.x, q.y, q.z, q.w), time.monotonic())

            def on_status(msg, n=n):
                if msg.status:
                    n.status[conv.stamp_to_ns(msg.header.stamp)] = (
                        {kv.key: kv.value for kv in msg.status[0].values}, time.monotonic())

            client.node.create_subscription(PoseStamped, n.proc.topic("pose"), on_pose, QoSProfile(depth=50))
            client.node.create_subscription(DiagnosticArray, f"{n.proc.node_name}/frame_status", on_status,
                                            QoSProfile(depth=50))
        for n in nodes:
            wait_until_ready(client, n.proc, n.pub_image, timeout=900.0)
        if inprocess:
            inproc = InProcessStages([NodeConfig(kp, "fp32", maps[kp]) for kp in keypoints])
        sequence = [frames[i % len(frames)] for i in range(warmup)] + [f for _ in range(passes) for f in frames]
        timed: list[int] = []
        idle_stamps: set[int] = set()
        faults: dict[tuple[str, int], tuple[float, float]] = {}   # (node, stamp) → (minor, major) faults
        before: dict[str, dict] = {}
        inproc_counts: dict[int, list[dict]] = {kp: [] for kp in keypoints}
        for k, (frame, img) in enumerate(sequence):
            ns = T0_NS + k * 100_000_000
            info = conv.camera_to_info_msg(frame.camera, ns, "camera_optical")
            msg = conv.numpy_to_image_msg(img, stamp_ns=ns, frame_id="camera_optical")
            if k == warmup:
                before = {n.label: (proc_counters(n.proc.pid), thread_cpu(n.proc.pid)) for n in nodes}
            if k >= warmup:
                timed.append(ns)
                if idle_s > 0 and k % 2 == 0:
                    idle_stamps.add(ns)
                    time.sleep(idle_s)
            profiled = len(trees) * len(keypoints) * copies
            shift = k % profiled   # rotate the profiled nodes' order: none always follows the same one
            for n in nodes[shift:profiled] + nodes[:shift] + nodes[profiled:]:
                c0 = proc_counters(n.proc.pid) if idle_s > 0 else {}
                n.pub_info.publish(info)
                n.sent[ns] = time.monotonic()
                n.pub_image.publish(msg)
                if client.wait_for(lambda: ns in n.status, timeout_s, poll=0.002, abort=lambda: not n.proc.alive) \
                        and n.status[ns][0].get("localized") == "true":
                    client.wait_for(lambda: ns in n.poses, 1.0, poll=0.002)
                if c0:
                    c1 = proc_counters(n.proc.pid)
                    faults[(n.label, ns)] = (c1["minflt"] - c0["minflt"], c1["majflt"] - c0["majflt"])
                if inproc is not None and n is nodes[(shift - 1) % profiled]:   # the last profiled one
                    for kp in keypoints:
                        label = NodeConfig(kp, "fp32", maps[kp]).label
                        c0 = proc_counters()
                        inproc.step(label, frame, img, record=k >= warmup)
                        if k >= warmup:
                            inproc_counts[kp].append(_delta(c0, proc_counters(), 1))
            log.info("frame %d/%d", k + 1, len(sequence))
        rows = []
        profiled_nodes = nodes[: len(trees) * len(keypoints) * copies]   # the companions are not reported
        for n in profiled_nodes:
            c0, t0 = before[n.label]
            t1 = thread_cpu(n.proc.pid)
            busy = sorted(((tid, t1[tid][0], 1e3 * (t1[tid][1] - (t0.get(tid, ("", 0.0))[1])) / len(timed))
                           for tid in t1), key=lambda r: -r[2])[:8]
            threads = [{"tid": tid, "comm": comm, "cpu_ms_per_frame": round(ms, 2), "main": tid == n.proc.pid}
                       for tid, comm, ms in busy if ms > 0]
            rows.append(_node_row(n, timed, {**_delta(c0, proc_counters(n.proc.pid), len(timed)),
                                             "threads": proc_counters(n.proc.pid).get("threads")}, threads))
        after_idle = {}
        if idle_s > 0:
            for n in profiled_nodes:
                split = {}
                for kind, group in (("after_idle", [ns for ns in timed if ns in idle_stamps]),
                                    ("no_idle", [ns for ns in timed if ns not in idle_stamps])):
                    r = _node_row(n, group, {}, [])
                    got = [faults[(n.label, ns)] for ns in group if (n.label, ns) in faults]
                    split[kind] = {"p50_ms": r["p50_ms"], "stages_ms": r["stages_ms"],
                                   "minflt": _med([f[0] for f in got]), "majflt": _med([f[1] for f in got])}
                after_idle[n.label] = split
        inproc_summary = {}
        if inproc is not None:
            for kp in keypoints:
                label = NodeConfig(kp, "fp32", maps[kp]).label
                counts = inproc_counts[kp]
                inproc_summary[str(kp)] = {
                    "stages_ms": inproc.summary().get(label),
                    "extract_ms": [round(x, 2) for x in inproc.samples[label].get("extract", [])],
                    "per_extract_and_localize": {k: _med([c[k] for c in counts if k in c])
                                                 for k in ("minflt", "vcsw", "ivcsw", "cpu_ms")}}
        return {"benchmark": "node_profile", "trees": trees, "keypoints": list(keypoints),
                "frames_per_node": len(timed), "warmup_frames": warmup,
                "settings": "synthetic:small, 640x480, fp32, verify on, num_threads 2, reliable QoS, ack pacing, "
                            "gate off, round-robin over all nodes",
                "profile": profile, "nodes": rows, "paired": _paired(profiled_nodes, timed),
                "inprocess": inproc_summary, "idle_s": idle_s, "after_idle": after_idle,
                "load_average": {"before": load_before, "end": load_average()}}
    finally:
        if inproc is not None:
            inproc.close()
        if client is not None:
            client.close()
        for n in nodes:
            n.proc.stop()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--tree", action="append", default=[], help="NAME=PATH[,PARAM=VALUE...] (first = the base of "
                                                               "the ratios; node parameters); default: this tree")
    ap.add_argument("--keypoints", type=int, nargs="+", default=[1024])
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--inprocess", action="store_true")
    ap.add_argument("--copies", type=int, default=1, help="nodes per tree and keypoint count (process-to-process "
                                                              "spread is ~5%%: pair trees over several processes)")
    ap.add_argument("--idle-s", type=float, default=0.0, help="every other frame waits this long before it is sent")
    ap.add_argument("--no-profile", action="store_true", help="nodes without the profile parameter (no prof_* marks)")
    ap.add_argument("--companion", action="append", default=[], help="KP:PRECISION[:METHOD] node that gets the "
                                                                     "frames too (not reported)")
    ap.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0") or 0) or None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    passive_omp_wait()
    set_threads(2)
    here = str(Path(__file__).resolve().parents[1])
    trees = dict(t.split("=", 1) for t in args.tree) or {"this": here}
    out = run(trees, args.keypoints, args.passes, args.warmup, args.inprocess, args.domain_id,
              companions=args.companion, profile=not args.no_profile, copies=args.copies,
              idle_s=args.idle_s)
    write_json(args.json, out)
    for r in out["nodes"]:
        log.info("%s %d kp: p50 %s ms (node %s, outside %s), stages %s", r["tree"], r["keypoints"], r["p50_ms"],
                 r["node_latency_p50_ms"], r["outside_node_ms_p50"], r["stages_ms"])
    for p in out["paired"]:
        log.info("paired %s", p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
