"""Known-pose check (semcond_core/known_pose_check.py) on the dev scenes and on poses turned on purpose.

``python -m benchmarks.bench_pose_check --json OUT [--work DIR] [--scenes a,b] [--sigmas 0,0.25,0.5,1]``

For every scene a map is built with its ground-truth poses (conditioned features without reasoning, 1024
keypoints, ``pairs=auto``), as ``map build`` does, and the map's ``consistency`` record (``checked: known_poses``)
is kept with the map's leave-one-out consistency (:mod:`semcond_core.map_consistency`). Then llff-fern (all 20
frames) is built again with every pose turned by a random rotation of σ degrees per axis (seeded): a clock offset or
an uncorrected mount in miniature. Maps in ``--work`` are reused (features and verified pairs are cached there).
"""
from __future__ import annotations

import argparse
import logging
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.bench_sfm import shared_data
from benchmarks.common import load_average, machine_info, passive_omp_wait, set_threads, write_json

log = logging.getLogger(__name__)

#: name → (dataset spec relative to the shared data, frames), the maps of bench_verification
SCENES: dict[str, tuple[str, str]] = {
    "fountain": ("strecha:strecha/fountain-P11", "even"),
    "herzjesus": ("strecha:strecha/Herz-Jesus-P25", "even"),
    "fern": ("colmap:scenes/llff-fern", "even"),
    "kermit": ("colmap:scenes/bundler-kermit", "even"),
    "kangaroo": ("colmap:scenes/ngp-kangaroo", "even"),
    "bird": ("colmap:scenes/nerf-bird", "every=4"),
    "beer": ("colmap:scenes/nerf-beer", "even"),
    "statue": ("colmap:scenes/statue-of-liberty", "every=3"),
    "repeated": ("synthetic:repeated", "train"),
}
NOISE_SCENE = ("colmap:scenes/llff-fern", "all")


def _dataset(spec: str, frames: str, root: Path):
    from semcond_core.datasets import load_dataset

    kind, _, rel = spec.partition(":")
    return load_dataset(spec if kind == "synthetic" else f"{kind}:{root / rel}", frames)


def _turned(dataset, sigma_deg: float, seed: int = 0):
    """Every pose turned in its camera frame (``cam_from_world`` R → Exp(ε) R, t kept) by ε ~ N(0, σ²) per axis."""
    from semcond_core.motion import so3_exp
    from semcond_core.types import Pose

    rng = np.random.default_rng(seed)
    images = []
    for im in dataset.images:
        p = im.cam_from_world
        images.append(replace(im, cam_from_world=Pose(so3_exp(rng.normal(0, np.radians(sigma_deg), 3)) @ p.R, p.t)))
    return replace(dataset, images=tuple(images))


def _check(dataset, out: Path, method, settings) -> dict:
    from semcond_core.mapbundle import MapBundle
    from semcond_core.mapping import MapBuildConfig, build_map

    t0 = time.perf_counter()
    report = build_map(dataset, out, method, MapBuildConfig(settings=settings, progress=False))
    with MapBundle.load(out) as bundle:
        loo = bundle.consistency().summary()
    c = report.consistency or {}
    res = {"pairs_checked": c.get("pairs_checked"), "pairs_contradicted": c.get("pairs_contradicted"),
           "contradicted_fraction": c.get("contradicted_fraction"), "warns": not c.get("agrees", True),
           "leave_one_out": loo, "points": report.num_points, "mean_track_length": report.mean_track_length,
           "verified_pairs": report.num_verified_pairs, "pairs": report.num_pairs,
           "pose_check_s": report.timings_s.get("pose_check"), "build_s": time.perf_counter() - t0,
           "load_avg": load_average()}
    log.info("%s: contradicted %s/%s (%.2f)%s; leave-one-out floor %.3f deg (%d images)", out.name,
             res["pairs_contradicted"], res["pairs_checked"], res["contradicted_fraction"] or 0.0,
             " WARNS" if res["warns"] else "", loo["floor_rotation_deg"], loo["images_checked"])
    return res


def run(args: argparse.Namespace) -> int:
    from semcond_core.mapbundle import MethodSettings

    passive_omp_wait()
    set_threads(2)
    root = shared_data()
    settings = MethodSettings(name="conditioned", max_keypoints=1024, reasoning=False)
    method = settings.build(device="cpu")
    wanted = args.scenes.split(",") if args.scenes else list(SCENES)
    sigmas = [float(s) for s in args.sigmas.split(",")] if args.sigmas else []
    result: dict = {"benchmark": "pose-check", "method": "conditioned, no reasoning, 1024 keypoints",
                    "rule": "pair contradicted when fewer matches fit the known poses (4 px Sampson) than half the "
                            "inliers of its pose-free geometry; pairs that do not beat chance are not counted; warn "
                            "above 25 %", "scenes": {}, "turned": {}, "machine": machine_info()}
    with tempfile.TemporaryDirectory(prefix="pose_check_") as tmp:
        work = Path(args.work or tmp)
        for name in wanted:
            spec, frames = SCENES[name]
            result["scenes"][name] = {"dataset": spec, "frames": frames,
                                      **_check(_dataset(spec, frames, root), work / name, method, settings)}
            write_json(args.json, result)
        for sigma in sigmas:
            ds = _turned(_dataset(*NOISE_SCENE, root), sigma)
            result["turned"][f"{sigma:g}"] = {"dataset": NOISE_SCENE[0], "frames": NOISE_SCENE[1], "sigma_deg": sigma,
                                              **_check(ds, work / f"fern_turned_{sigma:g}", method, settings)}
            write_json(args.json, result)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", required=True)
    p.add_argument("--work", default=None, help="folder for the maps (kept, reused)")
    p.add_argument("--scenes", default=None, help=f"comma-separated, default all: {', '.join(SCENES)}")
    p.add_argument("--sigmas", default="0,0.25,0.5,1", help="rotation noise per axis (deg) for llff-fern; '' for none")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    return run(p.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
