"""Why an SfM map from images alone is wrong: the same verified matches, other cameras (issue #16).

``python -m benchmarks.bench_sfm_diagnosis WORK --json OUT [--scenes a,b]`` takes the maps an
``sfm-accuracy`` run built in ``WORK`` (one folder per scene with its ``database.db``) and re-runs only the
incremental SfM on copies of each database, changing one thing at a time:

* ``as_built``: the database as the build wrote it (one shared camera, the focal length guessed);
* ``gt_focal_prior``: the ground-truth focal length (mean over images) given as a trusted prior, refined;
* ``gt_focal_fixed``: the ground-truth focal length, fixed (not refined): if this is still wrong, the focal
  length is not what breaks the map;
* ``per_image``: one camera per image (``--camera-per-image``), started from the guess;
* ``radial``: the shared camera as RADIAL (k1, k2) instead of SIMPLE_RADIAL (``--camera-model RADIAL``);
* ``principal_point``: SIMPLE_RADIAL with the principal point refined in bundle adjustment as well;
* ``shared_then_per_image``: SfM with the shared camera as built, then one copy of it per image and a
  global bundle adjustment that refines each image's focal length and distortion;
* ``gt_cameras_fixed``: the floor of this pipeline: one camera per image, set to *that image's* ground-truth
  camera (PINHOLE, the scenes are undistorted) and held fixed through SfM (registration and every bundle
  adjustment): what remains is the error of our tracks and of SfM, not of any focal estimate.

Each variant is scored as ``sfm-accuracy`` scores a map (:func:`benchmarks.bench_sfm_accuracy.sfm_accuracy`),
and the two-view self-calibration (:mod:`semcond_core.focal_estimation`) of the database's pairs is
reported beside the ground truth. With ``--consistency`` the ground truth itself, the built map and every
variant's map are scored on the same verified matches (:mod:`benchmarks.sfm_gt_consistency`: two-view and
multi-view reprojection errors): a map cannot be proved more right than its ground truth explains the matches;
``--from-gt`` runs bundle adjustments started at the ground truth (:mod:`benchmarks.sfm_gt_valley`): do the
tracks prefer the ground truth's per-image focal lengths to one shared camera? ``--focal-prior`` re-adjusts the built
map with one focal length per image pulled towards the shared one by priors of several widths
(:mod:`benchmarks.sfm_focal_prior_ba`). Features and matches are not recomputed, so the variants see exactly
the same pairs; COLMAP's RANSAC is randomly seeded, so ``as_built`` also shows the run-to-run spread.
"""
from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_sfm import shared_data
from benchmarks.bench_sfm_accuracy import SCENES, Scene, scene_dataset, sfm_accuracy, trajectory_radius
from benchmarks.common import load_average, machine_info, script_setup, write_json
from benchmarks.sfm_gt_consistency import consistency, posed_from_ground_truth, posed_from_reconstruction
from benchmarks.sfm_focal_prior_ba import focal_prior_sweep
from benchmarks.sfm_gt_valley import ba_from_ground_truth

log = logging.getLogger(__name__)

VARIANTS = ("as_built", "gt_focal_prior", "gt_focal_fixed", "per_image", "radial", "principal_point",
            "shared_then_per_image", "gt_cameras_fixed")
FIXED_INTRINSICS = ("gt_focal_fixed", "gt_cameras_fixed")


def _one_camera_per_image(db, make_camera) -> None:
    """Give every image of ``db`` its own camera ``make_camera(image, camera_id)`` (new ids after the existing)."""
    next_id = max(c.camera_id for c in db.read_all_cameras()) + 1
    for im in db.read_all_images():
        c = make_camera(im, next_id)
        db.write_camera(c, use_camera_id=True)
        im.camera_id = next_id
        db.update_image(im)
        next_id += 1


def _edit_cameras(db_path: Path, variant: str, gt_focal: float, gt=None) -> None:
    """Rewrite the cameras of a database copy for ``variant`` (``gt``: the ground-truth dataset, for
    ``gt_cameras_fixed``)."""
    import pycolmap

    from semcond_core.colmap_glue import camera_to_pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        cams = db.read_all_cameras()
        if variant in ("gt_focal_prior", "gt_focal_fixed"):
            for c in cams:
                p = np.array(c.params, np.float64)
                p[0] = gt_focal
                c.params = p
                c.has_prior_focal_length = True
                db.update_camera(c)
        elif variant == "radial":
            for c in cams:
                p = np.array(c.params, np.float64)
                r = pycolmap.Camera(model="RADIAL", width=c.width, height=c.height,
                                    params=[p[0], p[1], p[2], 0.0, 0.0], camera_id=c.camera_id)
                r.has_prior_focal_length = c.has_prior_focal_length
                db.update_camera(r)
        elif variant == "per_image":
            base = {c.camera_id: c for c in cams}
            next_id = max(base) + 1
            for im in db.read_all_images()[1:]:
                src = base[im.camera_id]
                c = pycolmap.Camera(model=src.model, width=src.width, height=src.height, params=src.params,
                                    camera_id=next_id)
                c.has_prior_focal_length = src.has_prior_focal_length
                db.write_camera(c, use_camera_id=True)
                im.camera_id = next_id
                db.update_image(im)
                next_id += 1
        elif variant == "gt_cameras_fixed":
            def gt_camera(im, cid):
                c = camera_to_pycolmap(gt.by_name(im.name).camera, cid)
                c.has_prior_focal_length = True
                return c

            _one_camera_per_image(db, gt_camera)
    finally:
        db.close()


def split_cameras(rec):
    """The same reconstruction with one camera per registered image (copies of its camera)."""
    import pycolmap

    out = pycolmap.Reconstruction()
    for iid, im in sorted(rec.images.items()):
        if not im.has_pose:
            continue
        c = rec.cameras[im.camera_id]
        out.add_camera_with_trivial_rig(pycolmap.Camera(model=c.model, width=c.width, height=c.height,
                                                        params=c.params, camera_id=iid))
        pts = pycolmap.Point2DList([pycolmap.Point2D(p.xy) for p in im.points2D])
        out.add_image_with_trivial_frame(pycolmap.Image(name=im.name, points2D=pts, camera_id=iid, image_id=iid),
                                         im.cam_from_world())
    for p in rec.points3D.values():
        track = pycolmap.Track()
        for e in p.track.elements:
            if e.image_id in out.images:
                track.add_element(e.image_id, e.point2D_idx)
        if track.length() >= 2:
            out.add_point3D(p.xyz, track, p.color)
    return out


def _run_variant(db_src: Path, variant: str, gt_focal: float, gt, work: Path, score_matches: bool = False) -> dict:
    import pycolmap

    from semcond_core.colmap_glue import quiet_colmap

    tmp = Path(tempfile.mkdtemp(dir=work, prefix=variant + "_"))
    try:
        db = tmp / "database.db"
        shutil.copy(db_src, db)
        _edit_cameras(db, variant, gt_focal, gt)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.extract_colors = False
        fixed = variant in FIXED_INTRINSICS
        opts.ba_refine_focal_length = not fixed
        opts.ba_refine_principal_point = variant == "principal_point"
        opts.ba_refine_extra_params = variant != "gt_cameras_fixed"
        opts.mapper.abs_pose_min_num_inliers = 15      # as the build does for estimated intrinsics
        opts.mapper.abs_pose_min_inlier_ratio = 0.1
        opts.mapper.abs_pose_refine_focal_length = not fixed
        opts.mapper.abs_pose_refine_extra_params = variant != "gt_cameras_fixed"
        t0 = time.perf_counter()
        with quiet_colmap():
            recs = pycolmap.incremental_mapping(str(db), str(tmp), str(tmp), opts)
        wall = time.perf_counter() - t0
        if not recs:
            return {"variant": variant, "error": "no reconstruction", "sfm_s": round(wall, 1)}
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        if variant == "shared_then_per_image":
            rec = split_cameras(rec)
            ba = pycolmap.BundleAdjustmentOptions()
            ba.refine_focal_length, ba.refine_extra_params, ba.refine_principal_point = True, True, False
            with quiet_colmap():
                pycolmap.bundle_adjustment(rec, ba)
        acc = sfm_accuracy(rec, gt).to_dict()
        out = {"variant": variant, "accuracy": acc, "sfm_s": round(wall, 1),
               "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
               "focals": [float(c.params[0]) for c in rec.cameras.values()]}
        if score_matches:
            out["match_consistency"] = consistency(db_src, posed_from_reconstruction(rec)).to_dict()
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def two_view_check(db_path: Path) -> dict | None:
    """The two-view self-calibration of the database's single guessed camera (None for several cameras)."""
    import pycolmap

    from semcond_core.focal_estimation import UNCALIBRATED, estimate_shared_focal

    db = pycolmap.Database.open(str(db_path))
    try:
        cams = db.read_all_cameras()
        if len(cams) != 1:
            return None
        c = cams[0]
        _, tvgs = db.read_two_view_geometries()
        pp = tuple(float(v) for v in np.asarray(c.params)[list(c.principal_point_idxs())])
        est = estimate_shared_focal([t.F for t in tvgs if int(t.config) == UNCALIBRATED], c.width, c.height, pp)
    finally:
        db.close()
    return None if est is None else est.to_dict()


def per_image_errors(rec, gt) -> list[dict]:
    """Per registered image of ``rec`` (aligned to ``gt`` by a similarity): centre error as a fraction of the
    trajectory radius beside the image's ground-truth focal length and the map's relative to it — does a
    ground truth with one focal length per image explain where a shared-camera map is off?"""
    from semcond_core.alignment import fit_to_poses, matching_poses
    from semcond_core.colmap_glue import camera_from_pycolmap

    names, src, dst = matching_poses(rec, gt)
    fit = fit_to_poses(src, dst)
    radius = trajectory_radius(np.array([im.cam_from_world.center for im in gt.images]))
    by_name = {im.name: im for _, im in rec.images.items()}
    out = []
    for name, s, d in zip(names, src, dst):
        f = float(camera_from_pycolmap(rec.cameras[by_name[name].camera_id]).K[0, 0])
        f_gt = float(np.mean(np.diag(gt.by_name(name).camera.K)[:2]))
        out.append({"image": name, "centre_error_frac": float(np.linalg.norm(
            fit.similarity.transform_pose(s).center - d.center) / radius), "gt_focal": f_gt, "focal_vs_gt": f / f_gt - 1})
    return out


def dataset_mean_focal(ds) -> float:
    """The ground truth's focal length: each image camera's mean focal length (:func:`semcond_core.focal_check.
    mean_focal`, (fx + fy) / 2), averaged over the dataset's images."""
    from semcond_core.focal_check import mean_focal

    return float(np.mean([mean_focal(im.camera) for im in ds.images]))


def diagnose_scene(scene: Scene, root: Path, maps: Path, work: Path, variants=VARIANTS,
                   score_matches: bool = False, from_gt: bool = False, focal_prior: bool = False) -> dict:
    gt = scene_dataset(scene, root)
    db = maps / scene.name / "database.db"
    gt_focal = dataset_mean_focal(gt)
    out = {"scene": scene.name, "frames": scene.frames, "pairs": scene.pairs, "gt_focal_mean": gt_focal,
           "two_view": two_view_check(db), "variants": []}
    if (maps / scene.name / "sfm").is_dir():
        import pycolmap

        built = pycolmap.Reconstruction(str(maps / scene.name / "sfm"))
        out["built_map_per_image"] = per_image_errors(built, gt)
        if score_matches:
            out["built_map_match_consistency"] = consistency(db, posed_from_reconstruction(built)).to_dict()
        if focal_prior:
            out["built_map_focal_prior"] = focal_prior_sweep(built, gt)
            for r in out["built_map_focal_prior"]:
                a = r["accuracy"]
                log.info("%s focal prior sigma=%s: centre median %.2f %% of radius, focal error median %.2f / max "
                         "%.2f %%", scene.name, r["sigma"], 100 * a["centre_error_median_frac"],
                         100 * a["focal_error_median"], 100 * a["focal_error_max"])
    if score_matches:
        out["gt_match_consistency"] = consistency(db, posed_from_ground_truth(gt)).to_dict()
    if from_gt:
        out["ba_from_gt"] = ba_from_ground_truth(db, gt)
        for mode, r in out["ba_from_gt"]["modes"].items():
            log.info("%s BA from GT, %-22s reprojection %.4f -> %.4f px, centre median %.2f %% of radius, focal "
                     "error median %.2f / max %.2f %%", scene.name, mode, r["reprojection_error_before"],
                     r["reprojection_error_after"], 100 * r["centre_error_median_frac"],
                     100 * r["focal_error_median"], 100 * r["focal_error_max"])
    if out["two_view"]:
        out["two_view"]["error_vs_gt"] = out["two_view"]["focal"] / gt_focal - 1.0
    for v in variants:
        res = _run_variant(db, v, gt_focal, gt, work, score_matches)
        a = res.get("accuracy")
        if a:
            log.info("%s %-15s %d/%d registered, centre median %.2f %% of radius, focal error median %.2f %% "
                     "(%.0f s)", scene.name, v, a["num_registered"], a["num_images"],
                     100 * a["centre_error_median_frac"], 100 * a["focal_error_median"], res["sfm_s"])
        out["variants"].append(res)
    out["load_avg"] = load_average()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path, help="folder of an sfm-accuracy run's maps (one folder per scene)")
    ap.add_argument("--json", required=True)
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: every one found)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants (default: all)")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each variant (COLMAP's RANSAC is random)")
    ap.add_argument("--consistency", action="store_true",
                    help="also score the ground truth and every map on the verified matches (reprojection errors)")
    ap.add_argument("--from-gt", action="store_true",
                    help="also bundle-adjust from the ground truth with the poses / per-image / shared focal freed")
    ap.add_argument("--focal-prior", action="store_true",
                    help="also re-adjust the built map with per-image focal lengths under priors of several widths")
    args = ap.parse_args(argv)
    script_setup()
    root = shared_data()
    wanted = set(args.scenes.split(",")) if args.scenes else None
    scenes = [s for s in SCENES if (wanted is None or s.name in wanted) and (args.work / s.name / "database.db").is_file()]
    results = []
    with tempfile.TemporaryDirectory(prefix="sfm_diagnosis_") as tmp:
        for scene in scenes:
            for _ in range(args.repeats):
                results.append(diagnose_scene(scene, root, args.work, Path(tmp), tuple(args.variants.split(",")),
                                              args.consistency, args.from_gt, args.focal_prior))
            write_json(args.json, {"benchmark": "sfm-diagnosis", "maps": str(args.work), "results": results,
                                   "machine": machine_info()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
