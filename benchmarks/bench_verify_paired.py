"""Paired in-process A/B of the verify stage's cost: today's code against a git commit's, verification on and off.

``python -m benchmarks.bench_verify_paired --before-ref REF --json OUT [--keypoints 1024,2048] [--passes 3]`` loads
``semcond_core`` at ``REF`` next to today's (``git archive`` into a temporary directory, imported as the package
``semcond_core_before``: its relative imports stay inside it), builds one localizer per (code, verification on/off)
on the latency bench's cached map (:func:`benchmarks.bench_latency.ensure_map`, ``synthetic:small``; ``--scene`` for
another, from :mod:`benchmarks.bench_verification`'s map cache), and, frame by
frame as the node does — extract, then localize — runs the four on the same extracted features in a rotating order,
so the machine's load hits them alike. Per variant: median ``localize_features`` ms; per code: the paired overhead
(on minus off, per frame, median) and the node-like ratio ``(extract + on) / (extract + off)`` of the medians.
Every frame's result of today's code with verification on is compared with the old code's: published / refused,
reason, inliers, pose and covariance bit for bit (``identical``).
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import logging
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .common import load_average, passive_omp_wait, peak_rss_mb, set_threads, write_json

log = logging.getLogger(__name__)

BEFORE_PACKAGE = "semcond_core_before"


def import_before(ref: str, root: Path) -> Any:
    """``semcond_core`` of git ``ref`` as the package ``semcond_core_before`` (a fresh copy under a temp dir)."""
    out = Path(tempfile.mkdtemp(prefix="semcond-before-"))
    tar = subprocess.run(["git", "-C", str(root), "archive", ref, "semcond_core"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=tar, check=True)
    (out / "semcond_core").rename(out / BEFORE_PACKAGE)
    sys.path.insert(0, str(out))
    return importlib.import_module(BEFORE_PACKAGE)


def convert(obj: Any, cls: type) -> Any:
    """A frozen dataclass of today's package as the same-named class of the other package (same fields)."""
    return cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})


def same(a, b) -> bool:
    if (a.success, a.reason, a.num_inliers) != (b.success, b.reason, b.num_inliers):
        return False
    if not a.success:
        return True
    return bool(np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t) and
                (a.covariance is None and b.covariance is None or np.array_equal(a.covariance, b.covariance)))


def run_size(kp: int, frames: list, before: Any, passes: int, map_dir: Path) -> dict:
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.verification import VerificationConfig

    old_loc = importlib.import_module(f"{BEFORE_PACKAGE}.localization")
    old_ver = importlib.import_module(f"{BEFORE_PACKAGE}.verification")
    old_types = importlib.import_module(f"{BEFORE_PACKAGE}.types")
    cfg = LocalizerConfig(max_keypoints=kp, device="cpu")
    new_on = Localizer.from_map(map_dir, cfg)
    locs = {"now-on": new_on,
            "now-off": Localizer(new_on.bundle, new_on.method,
                                 dataclasses.replace(cfg, verification=VerificationConfig(enabled=False)))}
    ocfg = old_loc.LocalizerConfig(max_keypoints=kp, device="cpu")
    old_on = old_loc.Localizer.from_map(map_dir, ocfg)
    locs["before-on"] = old_on
    locs["before-off"] = old_loc.Localizer(old_on.bundle, old_on.method, dataclasses.replace(
        ocfg, verification=old_ver.VerificationConfig(enabled=False)))
    for loc in locs.values():
        loc.map_points()
        loc.prepare_matching()
    imgs = [f.load_image() for f in frames]

    def inputs(k: str, feats, camera):
        if k.startswith("before"):
            return convert(feats, old_types.Features), convert(camera, old_types.Camera)
        return feats, camera
    for f, img in zip(frames[:2], imgs[:2]):          # warm-up
        feats = new_on.extract(img)
        for k, loc in locs.items():
            loc.localize_features(*inputs(k, feats, f.camera))
    ms: dict[str, list[float]] = {k: [] for k in locs}
    cpu: dict[str, list[float]] = {k: [] for k in locs}      # process CPU (all threads) per localization
    extract: list[float] = []
    differing: list[str] = []
    order = list(locs)
    n = 0
    for _ in range(passes):
        for f, img in zip(frames, imgs):
            t = time.perf_counter()
            feats = new_on.extract(img)
            extract.append((time.perf_counter() - t) * 1e3)
            res = {}
            for k in order[n % 4:] + order[:n % 4]:      # rotate which variant runs first
                a = inputs(k, feats, f.camera)
                t, c = time.perf_counter(), time.process_time()
                res[k] = locs[k].localize_features(*a)
                ms[k].append((time.perf_counter() - t) * 1e3)
                cpu[k].append((time.process_time() - c) * 1e3)
            n += 1
            if not same(res["before-on"], res["now-on"]):
                differing.append(f.name)
    med = {k: statistics.median(v) for k, v in ms.items()}
    e = statistics.median(extract)
    out: dict[str, Any] = {"keypoints": kp, "frames": n, "extract_ms_median": e,
                           "localize_ms_median": med, "identical_to_before": not differing,
                           "localize_cpu_ms_median": {k: statistics.median(v) for k, v in cpu.items()},
                           "differing_frames": differing}
    for code in ("now", "before"):
        over = [a - b for a, b in zip(ms[f"{code}-on"], ms[f"{code}-off"])]
        out[f"{code}_overhead_ms_median"] = statistics.median(over)
        out[f"{code}_ratio_extract_plus_localize"] = (e + med[f"{code}-on"]) / (e + med[f"{code}-off"])
    for loc in (new_on, old_on):
        loc.bundle.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before-ref", required=True)
    p.add_argument("--json", required=True)
    p.add_argument("--keypoints", default="1024,2048")
    p.add_argument("--passes", type=int, default=3)
    p.add_argument("--scene", help="NAME=DATASET@MAP_FRAMES@QUERY_FRAMES instead of the latency bench's scene (map in "
                                   "--work, benchmarks.bench_verification's cache)")
    p.add_argument("--work", default="out/bench_verification")
    args = p.parse_args(argv)
    passive_omp_wait()
    set_threads(2)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import semcond_core
    from semcond_core.datasets import load_dataset

    from .bench_latency import SCENE, ensure_map
    from .bench_verification import _build_map

    root = Path(semcond_core.__file__).resolve().parent.parent
    before = import_before(args.before_ref, root)
    scene, map_frames, query_frames = (args.scene.split("=", 1)[1].split("@") if args.scene else (SCENE, "train", "test"))
    frames = list(load_dataset(scene, query_frames).images)
    payload: dict[str, Any] = {"benchmark": "verify_paired", "scene": scene, "before_ref": args.before_ref,
                               "load_average_start": load_average(), "sizes": []}
    for kp in [int(k) for k in args.keypoints.split(",")]:
        if args.scene:
            slug = "".join(c if c.isalnum() else "_" for c in f"{scene}@{map_frames}")[-60:]
            map_dir = Path(args.work) / f"{slug}-conditioned-{kp}"
            _build_map(scene, map_frames, map_dir, "conditioned", kp)
        else:
            map_dir = ensure_map(SCENE, kp, progress=False)
        r = run_size(kp, frames, before, args.passes, map_dir)
        r["load_average_after"] = load_average()
        payload["sizes"].append(r)
        log.info("%d kp: overhead now %.1f ms (x%.3f) vs before %.1f ms (x%.3f); localize (wall, CPU) %s; extract %.0f ms; "
                 "identical %s; load %s", kp, r["now_overhead_ms_median"], r["now_ratio_extract_plus_localize"],
                 r["before_overhead_ms_median"], r["before_ratio_extract_plus_localize"],
                 {k: (round(v, 1), round(r["localize_cpu_ms_median"][k], 1)) for k, v in r["localize_ms_median"].items()},
                 r["extract_ms_median"],
                 r["identical_to_before"], r["load_average_after"])
        write_json(args.json, payload)
    payload["load_average_end"] = load_average()
    payload["peak_rss_mb"] = peak_rss_mb()
    write_json(args.json, payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
