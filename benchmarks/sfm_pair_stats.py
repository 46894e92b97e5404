"""Per verified pair of a built map, the evidence an acceptance rule could use, beside its ground-truth label.

For every two-view geometry in a map's ``database.db``: matches, inliers, inlier ratio, the inliers' spatial
coverage in each image (:func:`semcond_core.pair_evidence.inlier_coverage`), COLMAP's configuration, and from
the ground truth: whether the pair is real (:func:`benchmarks.bench_sfm_accuracy.pair_labels`' rule: at least half
of its inliers within 4 px Sampson distance under the GT cameras and poses), the angle between the two optical
axes and the relative rotation angle. Used to diagnose why a scene (statue-of-liberty) reconstructs wrong.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _axis(pose) -> np.ndarray:
    return pose.R[2]  # the camera's viewing direction in world coordinates (third row of R)


def pair_stats(map_dir: Path, gt, max_error: float = 4.0) -> list[dict]:
    """One dict per verified pair of ``map_dir/database.db`` (see the module doc)."""
    import pycolmap

    from semcond_core.mapping import sampson_error_px
    from semcond_core.pair_evidence import inlier_coverage

    db = pycolmap.Database.open(str(Path(map_dir) / "database.db"))
    try:
        images = {im.image_id: im for im in db.read_all_images()}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        pair_ids, tvgs = db.read_two_view_geometries()
        out = []
        for pid, tvg in zip(pair_ids, tvgs):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            na, nb = images[a].name, images[b].name
            m = np.asarray(tvg.inlier_matches, np.int64).reshape(-1, 2)
            n_matches = len(db.read_matches(a, b))
            A, B = gt.by_name(na), gt.by_name(nb)
            k0, k1 = db.read_keypoints(a)[:, :2] - 0.5, db.read_keypoints(b)[:, :2] - 0.5
            err = sampson_error_px(k0[m[:, 0]], k1[m[:, 1]], A.camera, B.camera, A.cam_from_world, B.cam_from_world)
            good = float(np.mean(np.nan_to_num(err, nan=np.inf) < max_error)) if len(m) else 0.0
            ca, cb = cams[images[a].camera_id], cams[images[b].camera_id]
            cov = min(inlier_coverage(k0[m[:, 0]], ca.width, ca.height),
                      inlier_coverage(k1[m[:, 1]], cb.width, cb.height))
            rel = B.cam_from_world @ A.cam_from_world.inverse()
            rot = float(np.degrees(np.arccos(np.clip((np.trace(rel.R) - 1) / 2, -1, 1))))
            axes = float(np.degrees(np.arccos(np.clip(_axis(A.cam_from_world) @ _axis(B.cam_from_world), -1, 1))))
            out.append({"pair": [na, nb], "real": bool(good >= 0.5), "gt_inlier_fraction": round(good, 4),
                        "matches": n_matches, "inliers": len(m), "inlier_ratio": round(len(m) / max(n_matches, 1), 4),
                        "coverage": round(cov, 4), "config": int(tvg.config), "gt_rotation_deg": round(rot, 2),
                        "gt_axis_angle_deg": round(axes, 2)})
    finally:
        db.close()
    return out


def summarize(stats: list[dict]) -> dict:
    """Medians / ranges of the evidence for the real and the false pairs."""
    res = {"verified_pairs": len(stats), "real": sum(s["real"] for s in stats),
           "false": sum(not s["real"] for s in stats)}
    for label, sel in (("real", True), ("false", False)):
        part = [s for s in stats if s["real"] == sel]
        if not part:
            continue
        res[label + "_evidence"] = {
            k: {"median": float(np.median([s[k] for s in part])), "min": float(min(s[k] for s in part)),
                "max": float(max(s[k] for s in part))}
            for k in ("inliers", "inlier_ratio", "coverage", "gt_axis_angle_deg")}
    return res
