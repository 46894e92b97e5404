"""What the accepted poses look like, query by query: which of their features separates the wrong ones?

``python -m benchmarks.accepted_pose_features --scene NAME=MAP_DATASET@MAP_FRAMES@QUERY_FRAMES ... --json OUT
[--work DIR] [--variant default|no-parallax]``: the scenes and maps of :mod:`benchmarks.bench_verification` (same
spec, same map cache), every query localized once with the variant, and for each published pose its error against
the ground truth with the features the verifier could use: inliers / matches, the inliers' spread over a 4×4 grid,
their median reprojection residual, the published position / rotation σ (largest eigenvalue), the position NEES, the
inliers' focal-length fit (ratio and σ, :mod:`semcond_core.focal_check`) and the median parallax of the inliers' map
points (:mod:`semcond_core.parallax`). ``summary`` gives per scene the range of each feature over the correct poses
and its value at each wrong one. Session 14 found the parallax this way (README, "Parallax of the inliers' map points").
"""
from __future__ import annotations

import argparse
import logging
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from semcond_core.evaluation import is_wrong_pose, pose_error, position_nees
from semcond_core.verification import VerificationConfig, reprojection_errors, spread

from .bench_verification import query_images, scene_map
from .common import load_average, write_json

log = logging.getLogger(__name__)

#: ``no-parallax``: the parallax check computed but never refusing (a median is never below 0), so the poses it would
#: refuse are published and measured
VARIANTS = {"default": VerificationConfig(), "no-parallax": VerificationConfig(min_parallax_deg=0.0)}
FEATURES = ("inliers", "inlier_ratio", "spread", "residual_median_px", "position_sigma", "rotation_sigma_deg", "nees",
            "focal_ratio", "focal_sigma", "parallax_median_deg")


def _recording(sanity, seen: list):
    """``Verifier.sanity`` that keeps its last inputs (the published winner's inliers) in ``seen``."""
    def wrapped(pose, p2d, p3d, camera, map_dirs=None, parallax=None):
        out = sanity(pose, p2d, p3d, camera, map_dirs=map_dirs, parallax=parallax)
        seen[:] = [(pose, np.asarray(p2d), np.asarray(p3d), camera, parallax, out[1])]
        return out
    return wrapped


def scene_features(name: str, spec: str, work: Path, variant: str, max_keypoints: int = 1024) -> list[dict]:
    from semcond_core.localization import Localizer

    base, dataset, map_frames, query_frames, query_dataset = scene_map(spec, work, "conditioned", max_keypoints)
    loc = Localizer(base.bundle, base.method, replace(base.config, verification=VARIANTS[variant]))
    seen: list = []
    loc.verifier.sanity = _recording(loc.verifier.sanity, seen)
    rows = []
    for im in query_images(dataset, map_frames, query_dataset, query_frames):
        seen.clear()
        res = loc.localize_features(loc.extract(im.load_image()), im.camera)
        row: dict = {"name": im.name, "localized": res.success, "reason": res.reason.split(":", 1)[0]}
        if res.success and seen:
            pose, p2d, p3d, cam, parallax, fit = seen[0]
            et, er = pose_error(res.pose, im.cam_from_world)
            cov = res.covariance
            row.update(
                error_m=et, error_deg=er, wrong=bool(is_wrong_pose(et, er)), inliers=res.num_inliers,
                inlier_ratio=res.num_inliers / max(res.num_matches, 1),
                spread=spread(p2d, cam),
                residual_median_px=float(np.median(reprojection_errors(pose, p2d, p3d, cam))),
                position_sigma=float(np.sqrt(np.linalg.eigvalsh(cov[:3, :3]).max())),
                rotation_sigma_deg=math.degrees(math.sqrt(np.linalg.eigvalsh(cov[3:, 3:]).max())),
                nees=position_nees(res.pose, im.cam_from_world, cov),
                focal_ratio=fit.fit.ratio if fit.fit else None, focal_sigma=fit.fit.sigma if fit.fit else None,
                parallax_median_deg=float(np.nanmedian(parallax)) if parallax is not None and len(parallax) else None)
        rows.append(row)
    log.info("%s: %d queries, %d published, %d wrong", name, len(rows), sum(r["localized"] for r in rows),
             sum(r.get("wrong", False) for r in rows))
    return rows


def summarize(rows: list[dict]) -> dict:
    """Per feature: min / median / max over the correct published poses, and the value at each wrong one."""
    ok = [r for r in rows if r["localized"] and not r["wrong"]]
    bad = [r for r in rows if r["localized"] and r["wrong"]]
    out = {}
    for f in FEATURES:
        v = [r[f] for r in ok if r.get(f) is not None and math.isfinite(r[f])]
        out[f] = {"correct_min": min(v) if v else None, "correct_median": float(np.median(v)) if v else None,
                  "correct_max": max(v) if v else None, "wrong": {r["name"]: r.get(f) for r in bad}}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", action="append", required=True, help="NAME=MAP_DATASET@MAP_FRAMES@QUERY_FRAMES")
    p.add_argument("--work", default="out/bench_verification", help="map cache directory (bench_verification's)")
    p.add_argument("--variant", default="no-parallax", choices=sorted(VARIANTS))
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out: dict = {"variant": args.variant, "load_average_start": load_average(), "scenes": {}}
    for item in args.scene:
        name, spec = item.split("=", 1)
        rows = scene_features(name, spec, Path(args.work), args.variant)
        out["scenes"][name] = {"spec": spec, "summary": summarize(rows), "queries": rows}
    out["load_average_end"] = load_average()
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
