"""Localizing against an aligned SfM map vs a map built with the ground-truth poses, on several scenes.

``python -m benchmarks.bench_sfm_localization --json OUT [--scenes a,b] [--work DIR]``. Per scene the map is
built from the *even* images and the *odd* ones are the queries (localized with their own true camera):

* ``gt_map``: triangulated with the ground-truth poses and cameras (the baseline);
* ``aligned``: SfM from the even images alone (intrinsics and poses withheld), then ``map align`` (similarity);
* ``refined``: the same map after ``map align --refine`` as in session 5 (known poses held, the map's camera
  model with focal length, principal point and distortion and the points bundle-adjusted;
  :mod:`semcond_core.pose_refinement`);
* ``refined_retriangulated``: that, then the points made again from the matches verified under the known
  poses and the refined camera (:mod:`semcond_core.known_pose_triangulation`);
* ``pinhole_pp_fixed``: ``map align --refine`` with the camera refitted as SIMPLE_PINHOLE (no distortion) and
  its principal point kept at the image centre (``PoseRefinementConfig``): what a user who knows the images
  are undistorted could ask for;
* ``pinhole_fx_fy``: refitted as PINHOLE (fx, fy and the principal point free, no distortion): do the known
  poses determine non-square pixels?
* ``aligned`` and ``refined`` again, with the queries localized with the *map's* camera instead of their own
  (``..._queries_with_map_camera``; what the node does when no CameraInfo arrives): is the map wrong, or only
  its camera different from the queries' calibration?
* the two workflows of a user whose camera is calibrated (issue #16, the queries localized with that
  calibration; the map then has the same camera, so there is no separate map's-camera column):
  ``intrinsics_refined``: SfM from the even images with the calibration given at build time and kept fixed
  (``map build --intrinsics FILE``; poses withheld), then ``map align --refine`` (the camera stays fixed);
  ``camera_refined``: the uncalibrated SfM map of ``aligned`` with ``map align --refine --camera FILE``
  (the calibration set after the fact, the points re-triangulated under the known poses,
  :mod:`semcond_core.map_calibration`). ``FILE`` is an ``intrinsics.txt`` written from the ground truth and
  read back by the CLI's parser (:mod:`semcond_core.calibration_file`);
* oracles: the refined map given the ground-truth camera (``oracle_gt_camera``; held fixed, points
  re-triangulated with the known poses: should give the GT-pose map back) and the same with square pixels
  (``oracle_gt_camera_square_pixels``: fx = fy = their mean), the best any square-pixel model could do.

The ratio of each median centre / rotation error to the GT map's is the issue-#16 measure (target ≤ 1.5×).
"""
from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.bench_sfm import shared_data
from benchmarks.bench_sfm_accuracy import MAX_KEYPOINTS, _localize_errors
from semcond_core.pose_refinement import PoseRefinementConfig
from semcond_core.types import Camera

from benchmarks.common import load_average, machine_info, measure_peak_rss, peak_rss_mb, script_setup, write_json

log = logging.getLogger(__name__)

TARGET_RATIO = 1.5
PINHOLE_PP_FIXED = PoseRefinementConfig(refine_principal_point=False, camera_model="SIMPLE_PINHOLE")
PINHOLE_FX_FY = PoseRefinementConfig(camera_model="PINHOLE")
REFINEMENTS = {"pinhole_pp_fixed": PINHOLE_PP_FIXED, "pinhole_fx_fy": PINHOLE_FX_FY}


@dataclass(frozen=True)
class LocScene:
    name: str
    spec: str          # KIND:relative path under the shared data
    pairs: str = "auto"


SCENES: tuple[LocScene, ...] = (
    LocScene("fountain-P11", "strecha:strecha/fountain-P11"),
    LocScene("Herz-Jesus-P25", "strecha:strecha/Herz-Jesus-P25"),
    LocScene("llff-fern", "colmap:scenes/llff-fern"),
)
VARIANTS = ("aligned", "refined", "refined_retriangulated", "pinhole_pp_fixed", "pinhole_fx_fy")
CALIBRATED = ("intrinsics_refined", "camera_refined")


def _ratio(a: float, b: float) -> float:
    return float(a / max(b, 1e-300))


def square_pixels(camera: Camera) -> Camera:
    """``camera`` (PINHOLE) with fx = fy = their mean: the best a square-pixel model can be."""
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    return Camera("SIMPLE_PINHOLE", camera.width, camera.height, (0.5 * (fx + fy), camera.K[0, 2], camera.K[1, 2]))


def with_camera(map_dir: Path, camera: Camera, mapping) -> dict:
    """Oracle: the aligned + refined map in ``map_dir`` given ``camera`` (held fixed) and re-triangulated with
    its known poses (a points-only adjustment): how far the map's *camera* alone is from the GT-pose map."""
    import pycolmap

    from semcond_core.colmap_glue import camera_to_pycolmap
    from semcond_core.known_pose_triangulation import retriangulate_known_poses, write_point3D_ids
    from semcond_core.mapbundle import DATABASE, FEATURES, MAP_YAML, FeatureStore, file_records, read_map_yaml, \
        write_map_yaml

    rec = pycolmap.Reconstruction(str(map_dir / "sfm"))
    (cid,) = list(rec.cameras.keys())
    rec.cameras[cid] = camera_to_pycolmap(camera, cid)
    new, res = retriangulate_known_poses(rec, map_dir / DATABASE, map_dir / "oracle_work")
    new.write(str(map_dir / "sfm"))
    with FeatureStore(map_dir / FEATURES, "a") as store:
        write_point3D_ids(store, new)
    meta = read_map_yaml(map_dir)
    meta["cameras"][0].update(model=camera.model, params=list(camera.params))
    meta["counts"]["points"] = res.points_after
    meta["files"] = file_records(map_dir)
    write_map_yaml(map_dir / MAP_YAML, meta)
    return res.to_dict()


def calibrated_workflows(w: Path, mapping, queries, method, cfg, source: str, reuse: bool) -> dict[str, dict]:
    """The cells of :data:`CALIBRATED` (module doc): both maps made through the CLI's own steps, in ``w``."""
    from dataclasses import replace

    from semcond_core.alignment import align_map
    from semcond_core.calibration_file import read_calibration_file, with_calibration
    from semcond_core.datasets.base import write_intrinsics_file
    from semcond_core.mapbundle import FEATURES, read_map_yaml
    from semcond_core.mapping import build_map

    intr = w / "intrinsics.txt"
    write_intrinsics_file(intr, mapping.images[0].camera)
    cal = read_calibration_file(intr)
    built = w / "sfm_intrinsics_map"
    mem: dict = {"reused_map": True}
    if not reuse or not (built / "map.yaml").is_file():
        built.mkdir(exist_ok=True)
        shutil.copyfile(w / "gt_map" / FEATURES, built / FEATURES)   # same images, same features
        unposed = replace(mapping, images=tuple(replace(im, cam_from_world=None) for im in mapping.images))
        bcfg = replace(cfg, calibration=cal.record("map build --intrinsics"))
        mem = measure_peak_rss(lambda: build_map(with_calibration(unposed, cal), built, method, bcfg))
    out = {}
    for v, base, calibration in (("intrinsics_refined", built, None), ("camera_refined", w / "sfm_map", cal)):
        d = w / v
        shutil.copytree(base, d, dirs_exist_ok=True)
        t = time.perf_counter()
        align_map(d, mapping, source=source, refine=True, calibration=calibration)
        align_s = time.perf_counter() - t
        meta = read_map_yaml(d)
        res = _localize_errors(d, queries)
        res.update(points=meta["counts"]["points"], camera=meta["cameras"][0]["params"], align_s=round(align_s, 1),
                   camera_model=meta["cameras"][0]["model"], camera_record=meta["cameras"][0].get("calibration"),
                   registered=meta["counts"]["images"])
        if v == "intrinsics_refined":
            res["build"] = mem
        for key in ("retriangulated", "refined_to_known_poses"):
            if key in meta["frame"]:
                res[key] = meta["frame"][key]
        out[v] = res
    return out


def run_scene(scene: LocScene, root: Path, work: Path, reuse: bool = False) -> dict:
    from semcond_core.alignment import align_map
    from semcond_core.camera_priors import withhold_calibration
    from semcond_core.datasets import load_dataset
    from semcond_core.mapbundle import FEATURES, MethodSettings, read_map_yaml
    from semcond_core.mapping import MapBuildConfig, build_map

    kind, _, rel = scene.spec.partition(":")
    mapping = load_dataset(f"{kind}:{root / rel}", "even")
    queries = load_dataset(f"{kind}:{root / rel}", "odd")
    settings = MethodSettings(name="conditioned", max_keypoints=MAX_KEYPOINTS, reasoning=False)
    method = settings.build(device="cpu")
    cfg = MapBuildConfig(settings=settings, pairs=scene.pairs, progress=False)
    w = work / scene.name
    w.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mem: dict = {"reused_maps": True}
    if not reuse or not (w / "sfm_map" / "map.yaml").is_file():
        build_map(mapping, w / "gt_map", method, cfg)
        (w / "sfm_map").mkdir(exist_ok=True)
        shutil.copyfile(w / "gt_map" / FEATURES, w / "sfm_map" / FEATURES)   # same images, same features
        mem = measure_peak_rss(lambda: build_map(withhold_calibration(mapping), w / "sfm_map", method, cfg))
    build_s = time.perf_counter() - t0
    source = f"{scene.spec} even (ground truth)"
    out = {"scene": scene.name, "dataset": scene.spec, "pairs": scene.pairs, "map_images": len(mapping),
           "queries": len(queries), "build_s": round(build_s, 1), **mem,
           "gt_camera": list(mapping.images[0].camera.params),
           "sfm_camera": read_map_yaml(w / "sfm_map")["cameras"][0]["params"]}
    t = time.perf_counter()
    out["gt_map"] = {**_localize_errors(w / "gt_map", queries), "points": read_map_yaml(w / "gt_map")["counts"]["points"]}
    out["gt_map"]["localize_s_per_query"] = (time.perf_counter() - t) / max(len(queries), 1)
    for v in VARIANTS:
        d = w / v
        shutil.copytree(w / "sfm_map", d, dirs_exist_ok=True)
        t = time.perf_counter()
        align_map(d, mapping, source=source, refine=v != "aligned", retriangulate=v == "refined_retriangulated",
                  refinement_config=REFINEMENTS.get(v))
        align_s = time.perf_counter() - t
        meta = read_map_yaml(d)
        res = _localize_errors(d, queries)
        res.update(points=meta["counts"]["points"], camera=meta["cameras"][0]["params"], align_s=round(align_s, 1),
                   camera_model=meta["cameras"][0]["model"],
                   centre_error_ratio=_ratio(res["centre_error_median"], out["gt_map"]["centre_error_median"]),
                   rotation_error_ratio=_ratio(res["rotation_error_median_deg"],
                                               out["gt_map"]["rotation_error_median_deg"]))
        res["target_ratio_le_1_5"] = bool(res["centre_error_ratio"] <= TARGET_RATIO
                                          and res["rotation_error_ratio"] <= TARGET_RATIO)
        for key in ("retriangulated", "refined_to_known_poses"):
            if key in meta["frame"]:
                res[key] = meta["frame"][key]
        out[v] = res
        if v in ("aligned", "refined"):
            m = _localize_errors(d, queries, map_camera=True)
            m.update(centre_error_ratio=_ratio(m["centre_error_median"], out["gt_map"]["centre_error_median"]),
                     rotation_error_ratio=_ratio(m["rotation_error_median_deg"],
                                                 out["gt_map"]["rotation_error_median_deg"]))
            out[f"{v}_queries_with_map_camera"] = m
            log.info("%s %s, queries with the map's camera: %.2f cm / %.3f deg (x%.2f / x%.2f)", scene.name, v,
                     100 * m["centre_error_median"], m["rotation_error_median_deg"], m["centre_error_ratio"],
                     m["rotation_error_ratio"])
        log.info("%s %-24s %d/%d localized, %.2f cm / %.3f deg (x%.2f / x%.2f of the GT-pose map's %.2f cm / %.3f deg)",
                 scene.name, v, res["localized"], res["queries"], 100 * res["centre_error_median"],
                 res["rotation_error_median_deg"], res["centre_error_ratio"], res["rotation_error_ratio"],
                 100 * out["gt_map"]["centre_error_median"], out["gt_map"]["rotation_error_median_deg"])
    for v, res in calibrated_workflows(w, mapping, queries, method, cfg, source, reuse).items():
        res.update(centre_error_ratio=_ratio(res["centre_error_median"], out["gt_map"]["centre_error_median"]),
                   rotation_error_ratio=_ratio(res["rotation_error_median_deg"],
                                               out["gt_map"]["rotation_error_median_deg"]))
        res["target_ratio_le_1_5"] = bool(res["centre_error_ratio"] <= TARGET_RATIO
                                          and res["rotation_error_ratio"] <= TARGET_RATIO)
        out[v] = res
        log.info("%s %-24s %d/%d localized, %.2f cm / %.3f deg (x%.2f / x%.2f)", scene.name, v, res["localized"],
                 res["queries"], 100 * res["centre_error_median"], res["rotation_error_median_deg"],
                 res["centre_error_ratio"], res["rotation_error_ratio"])
    gt_cam = mapping.images[0].camera
    for name, cam in (("oracle_gt_camera", gt_cam), ("oracle_gt_camera_square_pixels", square_pixels(gt_cam))):
        d = w / name
        shutil.copytree(w / "refined", d, dirs_exist_ok=True)
        rt = with_camera(d, cam, mapping)
        res = _localize_errors(d, queries)
        res.update(retriangulated=rt, camera=list(cam.params),
                   centre_error_ratio=_ratio(res["centre_error_median"], out["gt_map"]["centre_error_median"]),
                   rotation_error_ratio=_ratio(res["rotation_error_median_deg"],
                                               out["gt_map"]["rotation_error_median_deg"]))
        out[name] = res
        log.info("%s %-24s %.2f cm / %.3f deg (x%.2f / x%.2f)", scene.name, name, 100 * res["centre_error_median"],
                 res["rotation_error_median_deg"], res["centre_error_ratio"], res["rotation_error_ratio"])
    out["load_avg"] = load_average()
    out["process_peak_rss_mb"] = peak_rss_mb()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    ap.add_argument("--work", type=Path, default=None, help="folder for the maps (kept; maps found there are reused)")
    args = ap.parse_args(argv)
    script_setup()
    root = shared_data()
    wanted = set(args.scenes.split(",")) if args.scenes else None
    results = []
    with tempfile.TemporaryDirectory(prefix="sfm_localization_") as tmp:
        work = args.work or Path(tmp)
        for scene in (s for s in SCENES if wanted is None or s.name in wanted):
            results.append(run_scene(scene, root, work, reuse=args.work is not None))
            write_json(args.json, {"benchmark": "sfm-localization", "method": "conditioned, no reasoning",
                                   "max_keypoints": MAX_KEYPOINTS, "map_frames": "even", "query_frames": "odd",
                                   "target_ratio": TARGET_RATIO, "results": results, "machine": machine_info()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
