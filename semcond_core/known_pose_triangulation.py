"""Re-triangulate a map once its poses are known exactly and its cameras refined (``map align --refine``).

An SfM map's points are what incremental SfM triangulated with its *own* poses and cameras, from the pairs
it verified with a fundamental matrix (no pose known yet). After ``map align --refine`` holds the known poses
fixed and re-fits the estimated cameras, those points are only adjusted, not re-made: the tracks are still
SfM's. With exact poses and a refined camera the map is in the situation of a map built with known poses, so
it can be built the same way: every matched pair of ``database.db`` (its raw MNN matches) is verified again by
its Sampson distance under the known relative pose and the refined cameras (the rule of
:func:`semcond_core.mapping.verify_pair` with known poses), and the points are triangulated from these pairs
with COLMAP's point triangulator, whose bundle adjustment then holds every pose and camera fixed (a
points-only adjustment). The map's ``database.db`` is not changed (a working copy is used).
"""
from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .types import Camera, Pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RetriangulationConfig:
    """Verification of the database's matches under the known poses (as a known-pose map build does)."""

    epipolar_max_error: float = 4.0    # px, Sampson distance
    min_verified_matches: int = 15
    min_inlier_ratio: float = 0.1
    keep_two_view_tracks: bool = True


@dataclass(frozen=True)
class Retriangulation:
    """Pairs re-verified under the known poses and the map's points before / after."""

    pairs_matched: int
    pairs_verified: int
    inlier_matches: int
    points_before: int
    points_after: int
    track_length_before: float
    track_length_after: float
    reprojection_error: float

    def to_dict(self) -> dict:
        return {"pairs_matched": self.pairs_matched, "pairs_verified": self.pairs_verified,
                "inlier_matches": self.inlier_matches, "points_before": self.points_before,
                "points_after": self.points_after, "track_length_before": round(self.track_length_before, 4),
                "track_length_after": round(self.track_length_after, 4),
                "reprojection_error": round(self.reprojection_error, 4)}


def posed_images(rec) -> dict[int, tuple[Camera, Pose]]:
    """Image id → (camera, ``cam_from_world``) of every registered image of ``rec`` (OpenCV pixel convention)."""
    from .colmap_glue import camera_from_pycolmap, pose_from_rigid3d

    out = {}
    for iid, im in rec.images.items():
        if im.has_pose:
            cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
            out[int(iid)] = (camera_from_pycolmap(rec.cameras[im.camera_id]), pose_from_rigid3d(cfw))
    return out


def reverify_database(db_path: Path, posed: dict[int, tuple[Camera, Pose]],
                      config: RetriangulationConfig = RetriangulationConfig()) -> tuple[int, dict]:
    """Number of matched pairs of the database between posed images, and (id0, id1) → two-view geometry of
    those whose matches verify under the images' poses and cameras (Sampson distance)."""
    import pycolmap

    from .mapping import _two_view_from_poses, sampson_error_px

    db = pycolmap.Database.open(str(db_path))
    try:
        kps = {iid: np.asarray(db.read_keypoints(iid), np.float64)[:, :2] - 0.5 for iid in posed}
        pair_ids, _ = db.read_all_matches()
        matched = verified = 0
        out = {}
        for pid in pair_ids:
            a, b = (int(v) for v in pycolmap.pair_id_to_image_pair(pid))
            if a not in posed or b not in posed:
                continue
            matched += 1
            mm = np.asarray(db.read_matches(a, b), np.int64).reshape(-1, 2)
            (ca, pa), (cb, pb) = posed[a], posed[b]
            err = sampson_error_px(kps[a][mm[:, 0]], kps[b][mm[:, 1]], ca, cb, pa, pb)
            keep = mm[np.nan_to_num(err, nan=np.inf) < config.epipolar_max_error]
            if len(keep) >= max(config.min_verified_matches, config.min_inlier_ratio * len(mm)):
                out[(a, b)] = _two_view_from_poses(keep, ca, cb, pa, pb)
                verified += len(keep)
    finally:
        db.close()
    return matched, out


def retriangulate_known_poses(rec, db_path: Path, work_dir: Path, image_dir: str | None = None,
                              config: RetriangulationConfig = RetriangulationConfig()):
    """A new reconstruction with ``rec``'s cameras and poses (all held fixed) and points triangulated from the
    database's matches re-verified under them; and its :class:`Retriangulation` record. ``rec`` is not
    changed; ``work_dir`` is scratch space (removed)."""
    import pycolmap

    from .colmap_glue import quiet_colmap

    posed = posed_images(rec)
    matched, geoms = reverify_database(Path(db_path), posed, config)
    if not geoms:
        from .errors import MapError

        raise MapError("no matched pair of the map verifies under the known poses: the poses do not belong to "
                       "these images (wrong dataset or wrong image names)")
    work = Path(work_dir)
    if work.exists():
        shutil.rmtree(work)
    (work / "out").mkdir(parents=True)
    db_copy = work / "database.db"
    shutil.copyfile(db_path, db_copy)
    db = pycolmap.Database.open(str(db_copy))
    try:
        with pycolmap.DatabaseTransaction(db):
            for cam in rec.cameras.values():   # the triangulator checks the cameras against the database's
                db.update_camera(cam)
            db.clear_two_view_geometries()
            for (a, b), tvg in geoms.items():
                db.write_two_view_geometry(a, b, tvg)
    finally:
        db.close()
    before_pts, before_tl = int(rec.num_points3D()), float(rec.compute_mean_track_length())
    new = pycolmap.Reconstruction(rec)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.extract_colors = image_dir is not None
    opts.triangulation.ignore_two_view_tracks = not config.keep_two_view_tracks
    try:
        with quiet_colmap():
            new = pycolmap.triangulate_points(new, str(db_copy), image_dir or str(work), str(work / "out"),
                                              clear_points=True, options=opts, refine_intrinsics=False)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    res = Retriangulation(matched, len(geoms), int(sum(len(g.inlier_matches) for g in geoms.values())),
                          before_pts, int(new.num_points3D()), before_tl, float(new.compute_mean_track_length()),
                          float(new.compute_mean_reprojection_error()))
    log.info("re-triangulated with the known poses: %d/%d matched pairs verify, %d -> %d points, track length "
             "%.2f -> %.2f", res.pairs_verified, matched, before_pts, res.points_after, before_tl,
             res.track_length_after)
    return new, res


def write_point3D_ids(store, rec) -> None:
    """Every image's point3D ids in ``rec`` into the feature store (``mapbundle.FeatureStore``; −1: no point);
    the images ``rec`` does not register get −1 everywhere (no stale ids)."""
    import pycolmap

    invalid = np.uint64(pycolmap.INVALID_POINT3D_ID)
    for name in store.names():
        store.set_point3D_ids(name, np.full(store.num_keypoints(name), -1, np.int64))
    for _, cim in rec.images.items():
        ids = np.array([p.point3D_id for p in cim.points2D], dtype=np.uint64)
        store.set_point3D_ids(cim.name, np.where(ids == invalid, -1, ids.astype(np.int64)).astype(np.int64))
    store.flush()
