"""SfM from images alone, proved against ground truth (``semcond bench sfm-accuracy --json OUT``).

For every scene: the ground-truth intrinsics and poses are withheld
(:func:`~semcond_core.camera_priors.withhold_calibration`: EXIF focal when the JPEG has one — none of the
scenes here does — else 1.2·max(W, H), SIMPLE_RADIAL, one camera per image size), the map is built by
incremental SfM with the focal length and distortion refined in bundle adjustment, and the result is
aligned to the ground-truth camera centres by a similarity (Umeyama). Reported per scene:

* ``registered_fraction``: registered images / images;
* ``centre_error_median|max`` in scene units and ``..._frac`` as a fraction of the *trajectory radius*
  (median distance of the ground-truth camera centres from their centroid);
* ``rotation_error_median|max_deg`` after alignment;
* ``focal_error_median|max``: |f_estimated / f_gt − 1| over the registered images (f_gt = mean of fx, fy).

Scenes (``../shared/data``): the six dev scenes in ``scenes/`` and Strecha fountain-P11 / Herz-Jesus-P25, and the
generated ``synthetic:sfm`` loop of ``test_sfm_intrinsics.py`` (``synthetic-sfm``).
Large scenes are subsampled with ``every=K`` (the JSON and README say which) to fit a shared 2-core CPU.
The conditioned method without reasoning at 1024 keypoints builds every map. Targets (issue #16):
median centre error ≤ 1 % of the radius, focal within 3 %, ≥ 95 % registered.
"""
from __future__ import annotations

import argparse
import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.bench_sfm import shared_data
from benchmarks.common import load_average, machine_info, measure_peak_rss, passive_omp_wait, set_threads, write_json

log = logging.getLogger(__name__)

MAX_KEYPOINTS = 1024
TARGET_CENTRE_FRAC = 0.01
TARGET_FOCAL = 0.03
TARGET_REGISTERED = 0.95
LOCALIZE_SPEC = "strecha:strecha/fountain-P11"


@dataclass(frozen=True)
class Scene:
    name: str
    spec: str      # KIND:relative path under shared data
    frames: str    # subsampling (every=K) or all
    pairs: str = "auto"
    gt_note: str = ""   # why this scene's ground truth cannot score a map (empty: it can)


BEER_GT_NOTE = ("ground truth is itself a folded reconstruction: consecutive video frames 0013/0014, 0034/0035 and "
                "0052/0053 (the same wall and socket in view) are 167-174 deg apart in it, every other consecutive "
                "step 1-14 deg; scores against it are not a measure of correctness")


SCENES: tuple[Scene, ...] = (
    Scene("bundler-kermit", "colmap:scenes/bundler-kermit", "all"),
    Scene("fountain-P11", "strecha:strecha/fountain-P11", "all"),
    Scene("llff-fern", "colmap:scenes/llff-fern", "all"),
    Scene("Herz-Jesus-P25", "strecha:strecha/Herz-Jesus-P25", "all", "sequential=6"),
    Scene("ngp-kangaroo", "colmap:scenes/ngp-kangaroo", "every=2"),
    Scene("nerf-beer", "colmap:scenes/nerf-beer", "every=4", "sequential=5", BEER_GT_NOTE),
    Scene("nerf-bird", "colmap:scenes/nerf-bird", "every=8", "sequential=5"),
    Scene("statue-of-liberty", "colmap:scenes/statue-of-liberty", "every=6"),
    Scene("synthetic-sfm", "synthetic:sfm", "all", "sequential=4"),   # generated: the loop of test_sfm_intrinsics
)


@dataclass(frozen=True)
class SfmAccuracy:
    """Accuracy of one SfM map against the ground truth (see the module doc)."""

    num_images: int
    num_registered: int
    trajectory_radius: float
    centre_error_median: float
    centre_error_max: float
    rotation_error_median_deg: float
    rotation_error_max_deg: float
    focal_error_median: float
    focal_error_max: float
    scale: float

    @property
    def registered_fraction(self) -> float:
        return self.num_registered / max(self.num_images, 1)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        r = max(self.trajectory_radius, 1e-300)
        d.update(registered_fraction=self.registered_fraction,
                 centre_error_median_frac=self.centre_error_median / r,
                 centre_error_max_frac=self.centre_error_max / r)
        d["targets_met"] = {
            "centre_median_le_1pct_radius": bool(self.centre_error_median / r <= TARGET_CENTRE_FRAC),
            "focal_within_3pct": bool(self.focal_error_max <= TARGET_FOCAL),
            "registered_ge_95pct": bool(self.registered_fraction >= TARGET_REGISTERED)}
        return d


def trajectory_radius(centres: np.ndarray) -> float:
    """Median distance of camera centres from their centroid."""
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    return float(np.median(np.linalg.norm(c - c.mean(0), axis=1)))


def sfm_accuracy(rec, gt) -> SfmAccuracy:
    """Align ``rec`` (pycolmap reconstruction, not modified) to ``gt``'s poses and score it."""
    from semcond_core.alignment import fit_to_poses, matching_poses
    from semcond_core.colmap_glue import camera_from_pycolmap
    from semcond_core.evaluation import pose_error

    names, src, dst = matching_poses(rec, gt)
    fit = fit_to_poses(src, dst)
    by_name = {im.name: im for _, im in rec.images.items()}
    c_err, r_err, f_err = [], [], []
    for name, est in zip(names, src):
        im = by_name[name]
        pose = fit.similarity.transform_pose(est)
        truth = gt.by_name(name)
        dt, dr = pose_error(pose, truth.cam_from_world)
        c_err.append(dt)
        r_err.append(dr)
        K_est = camera_from_pycolmap(rec.cameras[im.camera_id]).K
        K_gt = truth.camera.K
        f_err.append(abs(0.5 * (K_est[0, 0] + K_est[1, 1]) / (0.5 * (K_gt[0, 0] + K_gt[1, 1])) - 1.0))
    all_gt = np.array([im.cam_from_world.center for im in gt.images])
    return SfmAccuracy(len(gt.images), len(names), trajectory_radius(all_gt), float(np.median(c_err)),
                       float(np.max(c_err)), float(np.median(r_err)), float(np.max(r_err)),
                       float(np.median(f_err)), float(np.max(f_err)), fit.similarity.scale)


def pair_labels(map_dir: Path, gt, max_error: float = 4.0) -> dict[tuple[str, str], bool]:
    """Every verified pair of a built map (its ``database.db``) → whether it is real by the ground truth:
    at least half of its inliers within ``max_error`` px Sampson distance under the GT cameras and poses."""
    import pycolmap

    from semcond_core.mapping import sampson_error_px

    db = pycolmap.Database.open(str(map_dir / "database.db"))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, tvgs = db.read_two_view_geometries()
        out = {}
        for pid, tvg in zip(pair_ids, tvgs):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            m = np.asarray(tvg.inlier_matches, np.int64)
            A, B = gt.by_name(names[a]), gt.by_name(names[b])
            k0, k1 = db.read_keypoints(a)[:, :2] - 0.5, db.read_keypoints(b)[:, :2] - 0.5
            err = sampson_error_px(k0[m[:, 0]], k1[m[:, 1]], A.camera, B.camera, A.cam_from_world, B.cam_from_world)
            out[(names[a], names[b])] = bool(np.mean(np.nan_to_num(err, nan=np.inf) < max_error) >= 0.5)
    finally:
        db.close()
    return out


def view_graph_filter_score(labels: dict[tuple[str, str], bool], consistency: dict | None) -> dict:
    """Precision / recall of the pairs the view-graph check dropped, against the ground-truth labels."""
    dropped = {tuple(sorted(p)) for p in (consistency or {}).get("pairs_dropped", [])}
    false = {tuple(sorted(p)) for p, real in labels.items() if not real}
    hit = len(dropped & false)
    return {"verified_pairs": len(labels), "gt_false_pairs": len(false), "dropped": len(dropped),
            "dropped_gt_false": hit, "precision": hit / len(dropped) if dropped else None,
            "recall": hit / len(false) if false else None}


def scene_dataset(scene: Scene, root: Path):
    """The ground-truth dataset of ``scene`` (shared data under ``root``; a ``synthetic:`` scene is generated)."""
    from semcond_core.datasets import load_dataset

    kind, _, rel = scene.spec.partition(":")
    return load_dataset(scene.spec if kind == "synthetic" else f"{kind}:{root / rel}", scene.frames)


def run_scene(scene: Scene, root: Path, work: Path, reuse: bool = False,
              max_keypoints: int = MAX_KEYPOINTS) -> dict:
    import pycolmap

    from semcond_core.camera_priors import withhold_calibration
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    gt = scene_dataset(scene, root)
    ds = withhold_calibration(gt)
    settings = MethodSettings(name="conditioned", max_keypoints=max_keypoints, reasoning=False)
    method = settings.build(device="cpu")
    out = work / scene.name
    t0 = time.perf_counter()
    if reuse and (out / "map.yaml").is_file():   # evaluate a map an earlier run of this benchmark built
        from semcond_core.mapbundle import read_map_yaml

        meta = read_map_yaml(out)
        build = {"timings_s": meta.get("build_timings_s"), "cameras": meta["cameras"],
                 "consistency": meta.get("consistency"), "num_points": meta["counts"]["points"],
                 "mean_reprojection_error": meta["counts"]["mean_reprojection_error"], "reused_map": True}
        mem: dict = {}
    else:
        holder: dict = {}
        mem = measure_peak_rss(lambda: holder.update(report=build_map(
            ds, out, method, MapBuildConfig(settings=settings, pairs=scene.pairs, progress=False))))
        report = holder["report"]
        build = {"timings_s": report.timings_s, "cameras": list(report.cameras), "num_points": report.num_points,
                 "consistency": report.consistency, "mean_reprojection_error": report.mean_reprojection_error}
    wall = time.perf_counter() - t0
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    acc = sfm_accuracy(rec, gt)
    gt_f = [float(np.mean(np.diag(im.camera.K)[:2])) for im in gt.images]
    build["view_graph_vs_gt"] = view_graph_filter_score(pair_labels(out, gt), build.get("consistency"))
    from benchmarks.bench_sfm_diagnosis import per_image_errors

    build["per_image"] = per_image_errors(rec, gt)
    res = {"scene": scene.name, "dataset": scene.spec, "frames": scene.frames, "pairs": scene.pairs,
           **({"gt_note": scene.gt_note} if scene.gt_note else {}),
           "accuracy": acc.to_dict(), "build_s": round(wall, 1), **build,
           "gt_focal_min_max": [min(gt_f), max(gt_f)], "load_avg": load_average(), **mem}
    a = res["accuracy"]
    log.info("%s: %d/%d registered, centre error median %.2f %% / max %.2f %% of radius, rotation %.2f°, "
             "focal error median %.2f %% / max %.2f %% (%.0f s)", scene.name, acc.num_registered, acc.num_images,
             100 * a["centre_error_median_frac"], 100 * a["centre_error_max_frac"], acc.rotation_error_median_deg,
             100 * acc.focal_error_median, 100 * acc.focal_error_max, wall)
    return res


def _localize_errors(map_dir: Path, queries, map_camera: bool = False) -> dict:
    """Localize every query (with its own true camera, or ``map_camera``: the map's first camera)."""
    from semcond_core.evaluation import pose_error
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.mapbundle import MapBundle

    loc = Localizer.from_map(map_dir, LocalizerConfig(device="cpu"))
    if map_camera:
        with MapBundle.load(map_dir) as bundle:
            camera = bundle.cameras[0]
    dts, drs, refused = [], [], []
    for im in queries.images:
        res = loc.localize(im.load_image(), camera if map_camera else im.camera)
        dt, dr = pose_error(res.pose, im.cam_from_world) if res.success else (float("inf"), float("inf"))
        dts.append(dt)
        drs.append(dr)
        if not res.success:
            refused.append(res.reason)
    return {"localized": int(np.isfinite(dts).sum()), "queries": len(dts), "centre_error_median": float(np.median(dts)),
            "rotation_error_median_deg": float(np.median(drs)), "centre_errors": dts, "rotation_errors_deg": drs,
            "refused": refused}


def ba_drift_from_ground_truth(map_dir: Path, gt) -> dict:
    """Free the poses of a map triangulated with the ground-truth poses and cameras, bundle-adjust them
    (intrinsics fixed) and measure how far they move (camera centres after a similarity): how well these
    features and tracks determine the geometry at all, whatever SfM does."""
    import pycolmap

    from semcond_core.alignment import fit_similarity, matching_poses
    from semcond_core.colmap_glue import quiet_colmap

    rec = pycolmap.Reconstruction(str(map_dir / "sfm"))
    before = float(rec.compute_mean_reprojection_error())
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    with quiet_colmap():
        pycolmap.bundle_adjustment(rec, opts)
    _, src, dst = matching_poses(rec, gt)
    fit = fit_similarity(np.array([p.center for p in src]), np.array([p.center for p in dst]))
    return {"centre_rms": fit.rms, "centre_max": fit.max_error, "reprojection_error_before": before,
            "reprojection_error_after": float(rec.compute_mean_reprojection_error())}


def localization_comparison(root: Path, work: Path, spec: str = LOCALIZE_SPEC) -> dict:
    """Map = even frames, queries = odd frames: a map triangulated with the ground-truth poses against an
    SfM map built from the even images alone and then aligned (``map align``) to their poses. Diagnostics
    beside it: the queries localized with the SfM map's refined camera instead of their own; the same SfM
    with the ground-truth intrinsics given (calibrated, poses withheld: is the estimated camera what costs
    accuracy?); :func:`ba_drift_from_ground_truth`; and the SfM map after ``map align --refine`` (known
    poses held fixed, estimated camera and points re-fitted: :mod:`semcond_core.pose_refinement`)."""
    from dataclasses import replace

    import shutil

    from semcond_core.datasets.base import Dataset
    from semcond_core.mapbundle import read_map_yaml

    from semcond_core.alignment import align_map
    from semcond_core.camera_priors import withhold_calibration
    from semcond_core.datasets import load_dataset
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    kind, _, rel = spec.partition(":")
    mapping = load_dataset(f"{kind}:{root / rel}", "even")
    queries = load_dataset(f"{kind}:{root / rel}", "odd")
    settings = MethodSettings(name="conditioned", max_keypoints=MAX_KEYPOINTS, reasoning=False)
    method = settings.build(device="cpu")
    cfg = MapBuildConfig(settings=settings, progress=False)
    build_map(mapping, work / "gt_map", method, cfg)
    build_map(withhold_calibration(mapping), work / "sfm_map", method, cfg)
    fit = align_map(work / "sfm_map", mapping, source=f"{spec} even (ground truth)")
    calibrated = Dataset(mapping.kind, mapping.root, tuple(replace(im, cam_from_world=None) for im in mapping.images),
                         mapping.splits)
    build_map(calibrated, work / "sfm_map_gt_intrinsics", method, cfg)
    fit_k = align_map(work / "sfm_map_gt_intrinsics", mapping, source=f"{spec} even (ground truth)")
    gt_res = _localize_errors(work / "gt_map", queries)
    sfm_res = _localize_errors(work / "sfm_map", queries)
    k_res = _localize_errors(work / "sfm_map_gt_intrinsics", queries)
    m_res = _localize_errors(work / "sfm_map", queries, map_camera=True)
    shutil.copytree(work / "sfm_map", work / "sfm_map_refined", dirs_exist_ok=True)
    align_map(work / "sfm_map_refined", mapping, source=f"{spec} even (ground truth)", refine=True)
    r_res = _localize_errors(work / "sfm_map_refined", queries)
    refined_cam = read_map_yaml(work / "sfm_map_refined")["cameras"][0]["params"]
    ratio = sfm_res["centre_error_median"] / max(gt_res["centre_error_median"], 1e-300)
    ratio_rot = sfm_res["rotation_error_median_deg"] / max(gt_res["rotation_error_median_deg"], 1e-300)
    log.info("localization %s: GT-pose map %.2f cm / %.3f°, aligned SfM map %.2f cm / %.3f° (ratio %.2f / %.2f)",
             spec, 100 * gt_res["centre_error_median"], gt_res["rotation_error_median_deg"],
             100 * sfm_res["centre_error_median"], sfm_res["rotation_error_median_deg"], ratio, ratio_rot)
    return {"dataset": spec, "map_frames": "even", "query_frames": "odd", "gt_pose_map": gt_res,
            "aligned_sfm_map": sfm_res, "alignment_fit": fit.to_dict(),
            "aligned_sfm_map_gt_intrinsics": {**k_res, "alignment_fit": fit_k.to_dict(), "centre_error_ratio":
                                              k_res["centre_error_median"] / max(gt_res["centre_error_median"], 1e-300)},
            "aligned_sfm_map_queries_with_map_camera": {**m_res, "centre_error_ratio": m_res["centre_error_median"]
                                                        / max(gt_res["centre_error_median"], 1e-300)},
            "aligned_and_refined_sfm_map": {**r_res, "camera": refined_cam, "gt_camera": list(mapping.images[0].camera.params),
                                            "centre_error_ratio": r_res["centre_error_median"]
                                            / max(gt_res["centre_error_median"], 1e-300)},
            "gt_map_ba_drift": ba_drift_from_ground_truth(work / "gt_map", mapping), "centre_error_ratio": ratio,
            "rotation_error_ratio": ratio_rot, "target_ratio_le_1_5": bool(ratio <= 1.5 and ratio_rot <= 1.5),
            "load_avg": load_average()}


def run(args: argparse.Namespace) -> int:
    from semcond_core.errors import SemcondError

    passive_omp_wait()
    set_threads(2)
    root = shared_data()
    if not root.is_dir():
        raise SemcondError(f"shared data folder {root} not found (set SEMCOND_SHARED_DATA)")
    wanted = getattr(args, "scenes", None)
    scenes = [s for s in SCENES if not wanted or s.name in wanted.split(",")]
    if getattr(args, "quick", False):
        scenes = scenes[:1]
    max_keypoints = int(getattr(args, "max_keypoints", None) or MAX_KEYPOINTS)
    results = []
    localization = None
    work_arg = getattr(args, "work", None)

    def save() -> None:
        write_json(args.json, {"benchmark": "sfm-accuracy", "method": "conditioned, no reasoning",
                               "max_keypoints": max_keypoints, "results": results, "localization": localization,
                               "machine": machine_info()})

    with tempfile.TemporaryDirectory(prefix="sfm_accuracy_") as tmp_dir:
        tmp = work_arg or tmp_dir
        if getattr(args, "localize", True):
            loc_work = Path(tmp) / "localize"
            loc_work.mkdir(exist_ok=True)
            localization = localization_comparison(root, loc_work)
            save()
        for scene in scenes:
            try:
                results.append(run_scene(scene, root, Path(tmp), reuse=work_arg is not None,
                                         max_keypoints=max_keypoints))
            except SemcondError as err:
                log.warning("%s failed: %s", scene.name, err)
                results.append({"scene": scene.name, "dataset": scene.spec, "frames": scene.frames,
                                "error": str(err), "load_avg": load_average()})
            save()
    return 0
