"""Do our tracks prefer the ground truth? Bundle adjustment started *at* the ground truth (issue #16).

The points are triangulated from a build's verified pairs under the ground-truth poses and per-image cameras
(:func:`benchmarks.sfm_gt_consistency.triangulate_under`), then a global bundle adjustment is run from there
with more and more freed:

* ``poses``: poses and points free, every image's ground-truth camera fixed;
* ``poses_per_image_focal``: the same plus each image's focal length free (one camera per image);
* ``poses_shared_focal``: one shared SIMPLE_PINHOLE camera started at the mean ground-truth focal length (and
  mean principal point), its focal length free — the model the build uses.

For each: the reprojection error before / after, the centre error (similarity-aligned, % of the trajectory
radius) and the focal lengths against the ground truth. If freeing the per-image focal lengths lowers the
reprojection error only marginally while the cameras walk away from the ground truth, a per-image focal length
is not observable from these tracks, and no estimator that minimises reprojection error will recover it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.bench_sfm_accuracy import sfm_accuracy
from benchmarks.sfm_gt_consistency import cam_from_world_of, posed_from_ground_truth, triangulate_under

MODES = ("poses", "poses_per_image_focal", "poses_shared_focal")


def shared_camera_copy(rec, model: str = "SIMPLE_PINHOLE"):
    """``rec`` with all its images on one camera: mean focal length and principal point, ``model``
    SIMPLE_PINHOLE or SIMPLE_RADIAL (k = 0)."""
    import pycolmap

    cams = list(rec.cameras.values())
    f = float(np.mean([np.mean(np.asarray(c.params)[list(c.focal_length_idxs())]) for c in cams]))
    cx = float(np.mean([c.principal_point_x for c in cams]))
    cy = float(np.mean([c.principal_point_y for c in cams]))
    out = pycolmap.Reconstruction()
    c0 = cams[0]
    params = [f, cx, cy] + ([0.0] if model == "SIMPLE_RADIAL" else [])
    out.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=c0.width, height=c0.height, params=params,
                                                    camera_id=1))
    for iid, im in sorted(rec.images.items()):
        pts = pycolmap.Point2DList([pycolmap.Point2D(p.xy) for p in im.points2D])
        cfw = cam_from_world_of(im)
        out.add_image_with_trivial_frame(pycolmap.Image(name=im.name, points2D=pts, camera_id=1, image_id=iid), cfw)
    for p in rec.points3D.values():
        out.add_point3D(p.xyz, p.track, p.color)
    out.update_point_3d_errors()
    return out


def _focal_errors(rec, gt) -> list[float]:
    out = []
    for _, im in sorted(rec.images.items()):
        c = rec.cameras[im.camera_id]
        f = float(np.mean(np.asarray(c.params)[list(c.focal_length_idxs())]))
        out.append(f / float(np.mean(np.diag(gt.by_name(im.name).camera.K)[:2])) - 1.0)
    return out


def ba_from_ground_truth(db_path: Path, gt, modes=MODES) -> dict:
    """The experiment of the module doc on ``db_path``'s verified pairs against the posed dataset ``gt``."""
    import pycolmap

    from semcond_core.colmap_glue import quiet_colmap

    start = triangulate_under(Path(db_path), posed_from_ground_truth(gt))
    out = {"points": int(start.num_points3D()), "reprojection_error_at_gt": float(start.compute_mean_reprojection_error()),
           "modes": {}}
    for mode in modes:
        rec = shared_camera_copy(start) if mode == "poses_shared_focal" else pycolmap.Reconstruction(start)
        before = float(rec.compute_mean_reprojection_error())
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_focal_length = mode != "poses"
        ba.refine_principal_point = ba.refine_extra_params = False
        with quiet_colmap():
            pycolmap.bundle_adjustment(rec, ba)
        acc = sfm_accuracy(rec, gt).to_dict()
        fe = _focal_errors(rec, gt)
        out["modes"][mode] = {"reprojection_error_before": before,
                              "reprojection_error_after": float(rec.compute_mean_reprojection_error()),
                              "centre_error_median_frac": acc["centre_error_median_frac"],
                              "centre_error_max_frac": acc["centre_error_max_frac"],
                              "rotation_error_median_deg": acc["rotation_error_median_deg"],
                              "focal_vs_gt_per_image": [round(v, 5) for v in fe],
                              "focal_error_median": float(np.median(np.abs(fe))),
                              "focal_error_max": float(np.max(np.abs(fe)))}
    return out
