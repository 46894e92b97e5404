"""How well do a scene's verified matches agree with a set of poses and cameras (issue #16)?

A map built from images alone cannot be more right than its ground truth is consistent with the same
matches. :func:`consistency` scores one set of posed cameras — the ground truth's, or a map's — on the
verified pairs of a build's ``database.db`` in two ways, so that the two are compared on the same matches:

* ``two_view``: every verified inlier match of a pair whose two images are posed is triangulated from that
  pair alone (linear DLT on undistorted normalised coordinates) and reprojected into both images; the error
  is the mean of the two (px). No match is dropped: a point behind a camera counts as an infinite error.
* ``multi_view``: COLMAP's point triangulator builds tracks from the same verified pairs with every pose and
  camera held fixed (points-only adjustment, COLMAP's 4 px filters); reported: points, observations, and the
  per-observation reprojection error. The fraction of the verified keypoints that end up in a track says how
  many of the matches the poses *cannot* explain within 4 px.

Cameras are pycolmap cameras (COLMAP's pixel convention, as the database's keypoints), so a map's distortion
is handled by pycolmap's own (un)projection.
"""
from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ErrorStats:
    """Median / p90 / mean of reprojection errors (px) and how many there were."""

    count: int
    median: float
    p90: float
    mean: float
    infinite: int = 0

    @classmethod
    def of(cls, errors: np.ndarray) -> "ErrorStats":
        e = np.asarray(errors, np.float64).ravel()
        fin = e[np.isfinite(e)]
        if len(e) == 0:
            return cls(0, float("nan"), float("nan"), float("nan"))
        return cls(len(e), float(np.median(e)), float(np.percentile(e, 90)),
                   float(fin.mean()) if len(fin) else float("inf"), int(len(e) - len(fin)))

    def to_dict(self) -> dict:
        return {"count": self.count, "median_px": round(self.median, 4), "p90_px": round(self.p90, 4),
                "mean_finite_px": round(self.mean, 4), "infinite": self.infinite}


@dataclass(frozen=True)
class Consistency:
    """The two scores of the module doc for one set of posed cameras."""

    pairs_scored: int
    two_view: ErrorStats
    multi_view: ErrorStats
    points: int
    verified_keypoints: int
    keypoints_in_tracks: int

    def to_dict(self) -> dict:
        return {"pairs_scored": self.pairs_scored, "two_view": self.two_view.to_dict(),
                "multi_view": self.multi_view.to_dict(), "points": self.points,
                "verified_keypoints": self.verified_keypoints, "keypoints_in_tracks": self.keypoints_in_tracks,
                "fraction_in_tracks": round(self.keypoints_in_tracks / max(self.verified_keypoints, 1), 4)}


def cam_from_world_of(image):
    """A pycolmap image's ``cam_from_world`` (a method in pycolmap ≥ 3.12, an attribute before)."""
    return image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world


def triangulate_dlt(P0: np.ndarray, P1: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of normalised image points ``x0``, ``x1`` (N×2) seen by 3×4 ``P0``, ``P1``."""
    A = np.stack([x0[:, :1] * P0[2] - P0[0], x0[:, 1:2] * P0[2] - P0[1],
                  x1[:, :1] * P1[2] - P1[0], x1[:, 1:2] * P1[2] - P1[1]], axis=1)   # N×4×4
    X = np.linalg.svd(A)[2][:, -1]
    return X[:, :3] / X[:, 3:4]


def _reprojection(cam, cam_from_world: np.ndarray, X: np.ndarray, xy: np.ndarray) -> np.ndarray:
    Xc = X @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    err = np.full(len(X), np.inf)
    front = Xc[:, 2] > 1e-9
    if front.any():
        err[front] = np.linalg.norm(np.asarray(cam.img_from_cam(Xc[front]), np.float64) - xy[front], axis=1)
    return err


def two_view_errors(db, posed: dict[str, tuple]) -> tuple[int, np.ndarray, dict[int, set]]:
    """(pairs scored, per-match errors, image id → verified keypoint indices) for ``posed``: image name →
    (pycolmap camera, 3×4 cam_from_world matrix)."""
    import pycolmap

    names = {im.image_id: im.name for im in db.read_all_images()}
    pair_ids, tvgs = db.read_two_view_geometries()
    errors, used, pairs = [], {}, 0
    kps: dict[int, np.ndarray] = {}
    for pid, tvg in zip(pair_ids, tvgs):
        a, b = (int(v) for v in pycolmap.pair_id_to_image_pair(pid))
        if names[a] not in posed or names[b] not in posed:
            continue
        m = np.asarray(tvg.inlier_matches, np.int64).reshape(-1, 2)
        if not len(m):
            continue
        for i in (a, b):
            if i not in kps:
                kps[i] = np.asarray(db.read_keypoints(i), np.float64)[:, :2]
        (ca, Pa), (cb, Pb) = posed[names[a]], posed[names[b]]
        xa, xb = kps[a][m[:, 0]], kps[b][m[:, 1]]
        X = triangulate_dlt(Pa, Pb, np.asarray(ca.cam_from_img(xa), np.float64),
                            np.asarray(cb.cam_from_img(xb), np.float64))
        errors.append(0.5 * (_reprojection(ca, Pa, X, xa) + _reprojection(cb, Pb, X, xb)))
        used.setdefault(a, set()).update(m[:, 0].tolist())
        used.setdefault(b, set()).update(m[:, 1].tolist())
        pairs += 1
    return pairs, (np.concatenate(errors) if errors else np.zeros(0)), used


def triangulate_under(db_path: Path, posed: dict[str, tuple]):
    """A pycolmap reconstruction of ``posed``'s images (one camera each) with points triangulated by COLMAP's
    point triangulator from ``db_path``'s verified pairs, every pose and camera held fixed."""
    import pycolmap

    from semcond_core.colmap_glue import quiet_colmap

    work = Path(tempfile.mkdtemp(prefix="gt_consistency_"))
    try:
        db_copy = work / "database.db"
        shutil.copyfile(db_path, db_copy)
        rec = pycolmap.Reconstruction()
        db = pycolmap.Database.open(str(db_copy))
        try:
            offset = max(c.camera_id for c in db.read_all_cameras())   # one new camera per image
            for im in db.read_all_images():
                if im.name not in posed:
                    continue
                cam, P = posed[im.name]
                c = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height, params=cam.params,
                                    camera_id=offset + int(im.image_id))
                db.write_camera(c, use_camera_id=True)
                im.camera_id = c.camera_id
                db.update_image(im)
                rec.add_camera_with_trivial_rig(c)
                kp = np.asarray(db.read_keypoints(im.image_id), np.float64)[:, :2]
                rec.add_image_with_trivial_frame(
                    pycolmap.Image(name=im.name, points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in kp]),
                                   camera_id=c.camera_id, image_id=im.image_id),
                    pycolmap.Rigid3d(pycolmap.Rotation3d(P[:, :3]), P[:, 3]))
        finally:
            db.close()
        (work / "out").mkdir()
        opts = pycolmap.IncrementalPipelineOptions()
        opts.extract_colors = False
        with quiet_colmap():
            return pycolmap.triangulate_points(rec, str(db_copy), str(work), str(work / "out"), clear_points=True,
                                               options=opts, refine_intrinsics=False)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def observation_errors(rec) -> tuple[np.ndarray, dict[int, set]]:
    """Per-observation reprojection errors (px) of ``rec`` and image id → keypoint indices in a track."""
    errs, in_tracks = [], {}
    for p in rec.points3D.values():
        for e in p.track.elements:
            im = rec.images[e.image_id]
            cfw = cam_from_world_of(im)
            xy = np.asarray(im.points2D[e.point2D_idx].xy, np.float64)
            proj = rec.cameras[im.camera_id].img_from_cam(np.asarray(cfw * p.xyz, np.float64).reshape(1, 3))
            errs.append(float(np.linalg.norm(np.asarray(proj, np.float64).ravel() - xy)))
            in_tracks.setdefault(int(e.image_id), set()).add(int(e.point2D_idx))
    return np.asarray(errs), in_tracks


def consistency(db_path: Path, posed: dict[str, tuple]) -> Consistency:
    """Score ``posed`` (image name → (pycolmap camera, 3×4 cam_from_world)) on ``db_path``'s verified pairs."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        pairs, tv, used = two_view_errors(db, posed)
    finally:
        db.close()
    rec = triangulate_under(Path(db_path), posed)
    mv, in_tracks = observation_errors(rec)
    points = int(rec.num_points3D())
    verified = sum(len(v) for v in used.values())
    kept = sum(len(v & in_tracks.get(i, set())) for i, v in used.items())
    return Consistency(pairs, ErrorStats.of(tv), ErrorStats.of(mv), points, verified, kept)


def posed_from_ground_truth(gt) -> dict[str, tuple]:
    """Image name → (pycolmap camera, cam_from_world 3×4) of a posed dataset's images."""
    from semcond_core.colmap_glue import camera_to_pycolmap

    return {im.name: (camera_to_pycolmap(im.camera, 1), np.c_[im.cam_from_world.R, im.cam_from_world.t])
            for im in gt.images}


def posed_from_reconstruction(rec) -> dict[str, tuple]:
    """Image name → (pycolmap camera, cam_from_world 3×4) of a reconstruction's registered images."""
    out = {}
    for _, im in rec.images.items():
        if im.has_pose:
            cfw = cam_from_world_of(im)
            out[im.name] = (rec.cameras[im.camera_id], np.asarray(cfw.matrix(), np.float64))
    return out
