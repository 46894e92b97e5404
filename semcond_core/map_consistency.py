"""How well a map's own images agree with its points: a floor under every published covariance.

A pose is computed from the map's 3D points but published in the frame of the map's image poses (ground truth,
motion capture, odometry, or SfM). Where those poses and the points disagree — noisy ground truth, a camera
model the poses were fitted with that is not the images' (nerf-bird: one PINHOLE focal length *per image*,
793–1037 px, principal point at the centre, no distortion) — no query can be placed in that frame better than
the map's own images are, however many inliers it has: its Jacobian covariance shrinks with the inliers, its error
does not. Measured (session 15, ``bench_verification``'s ``map_consistency``): left out one at a time and localized
against their points re-triangulated without them, bird's map images differ from their own poses by 0.253° (rotation)
beyond what their own uncertainty explains, against 0.007–0.105° on beer, fern, fountain, Herz-Jesus and the
synthetic maps — the size of bird's queries' error against their ground truth (0.28° median), which their published
rotation σ (0.24°, from ~770 inliers) did not cover: within 3σ 0.71 (0.95 with the floor; README, "The map's own
consistency in the covariance").

:func:`leave_one_out` measures it once per map. For up to ``images`` (100) map images spread over the map, the
points they observe that ≥ 3 other images see too (≥ 50 of them) are re-triangulated from those other images (ray
midpoint, weighted by inverse squared distance, one 3 × 3 solve per point); the image's pose is refined on them
from its stored pose (pycolmap, as the localizer refines); the difference is kept in the image's camera axes, the
position divided by the image's median point depth. Part of each difference is the left-out image's own estimation
noise, which its Jacobian covariance (:func:`~semcond_core.localization.pose_covariance`, in the same axes)
predicts; the floor is what it does not: the mean outer product of the differences minus the mean of those
covariances, its negative eigenvalues set to 0. Where the poses fit the points it is small (rotation: the synthetic
maps 0.05°; SfM maps of fountain, fern and Herz-Jesus 0.02–0.11°, by hand); on bird it is 0.253°.
:meth:`MapConsistency.covariance` places it at a query's pose and inlier depth, and the localizer adds it to the
published covariance (``VerificationConfig.consistency``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .colmap_glue import camera_from_pycolmap, image_pose, pose_from_rigid3d, pose_to_rigid3d
from .motion import so3_log
from .types import Pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ConsistencyConfig:
    images: int = 100             # map images left out, spread evenly over the map's image ids (the floor is a
                                  # 6 × 6 estimate from them: on nerf-bird 30 of its 46 gave within 3σ 0.90, all 0.95)
    min_points: int = 50          # … with at least this many re-triangulated points (with 20, images whose
                                  # own pose those points hardly fix counted as the map's: statue 0.57° → 0.34°)
    min_track: int = 4            # a point is used when it is seen by ≥ min_track − 1 images besides it:
                                  # re-triangulated from two, its own error counts as the map's (repeated-small,
                                  # exact synthetic poses: a floor of 0.178° with 3, 0.050° with 4)
    min_ray_spread: float = 1e-3  # and its remaining rays span this much: smallest eigenvalue / trace of their
                                  # normal matrix (≈ θ²/8 for two rays θ apart: 1e-3 ↔ 5°)
    min_images: int = 5           # fewer images checked: no floor (a 6 × 6 covariance is not estimated from fewer)
    gross: float = 5.0            # a difference above this × the median one is the check failing, not the map

    def __post_init__(self) -> None:
        if self.images < 1 or self.min_points < 4 or self.min_track < 3 or self.gross <= 1 or self.min_images < 1:
            raise ValueError(f"ConsistencyConfig needs images >= 1, min_points >= 4, min_track >= 3, gross > 1 and "
                             f"min_images >= 1, got {self}")


@dataclass(frozen=True)
class MapConsistency:
    """The left-out map images' differences from their own poses (:func:`leave_one_out`).

    ``errors`` (m, 6): per checked image, camera axes, (position / median depth, rotation vector in radians);
    ``kept``: the images the floor uses (gross failures of the check dropped); ``floor`` (6, 6, same axes): what
    their own covariances do not explain of their errors."""

    names: tuple[str, ...]
    errors: np.ndarray
    kept: np.ndarray
    floor: np.ndarray

    @classmethod
    def none(cls) -> "MapConsistency":
        """No image checked: a zero floor."""
        return cls((), np.zeros((0, 6)), np.zeros(0, bool), np.zeros((6, 6)))

    @property
    def rotation_deg(self) -> np.ndarray:
        return np.degrees(np.linalg.norm(self.errors[:, 3:], axis=1))

    @property
    def position_rel(self) -> np.ndarray:
        """|δc| / median depth per checked image."""
        return np.linalg.norm(self.errors[:, :3], axis=1)

    def summary(self) -> dict:
        rot, pos = self.rotation_deg, self.position_rel
        return {"images_checked": len(self.names), "images_kept": int(self.kept.sum()),
                "rotation_deg_median": float(np.median(rot)) if len(rot) else None,
                "rotation_deg_max": float(rot.max()) if len(rot) else None,
                "position_per_depth_median": float(np.median(pos)) if len(pos) else None,
                "floor_rotation_deg": float(np.degrees(np.sqrt(np.trace(self.floor[3:, 3:])))),
                "floor_position_per_depth": float(np.sqrt(np.trace(self.floor[:3, :3])))}

    def covariance(self, pose: Pose, depth: float) -> np.ndarray:
        """The floor for a query at ``pose`` (cam_from_world) whose inliers lie at median ``depth``: 6 × 6, ROS
        order of world_from_camera (position, rotation), as :func:`semcond_core.localization.pose_covariance`."""
        D = np.diag([depth] * 3 + [1.0] * 3)
        T = np.zeros((6, 6))
        T[:3, :3] = T[3:, 3:] = pose.R.T
        A = T @ D
        out = A @ self.floor @ A.T
        return 0.5 * (out + out.T)


def camera_axes_error(est: Pose, ref: Pose, depth: float) -> np.ndarray:
    """(6,) ``est`` − ``ref`` in ``ref``'s camera axes: position / ``depth``, then the rotation vector δθ with
    world_from_camera(est) = Exp(δθ_world) world_from_camera(ref) (the ROS-order perturbation of the covariance)."""
    dc = ref.R @ (est.center - ref.center) / depth
    dtheta = ref.R @ so3_log(est.R.T @ ref.R)
    return np.r_[dc, dtheta]


def _camera_axes(covariance: np.ndarray, ref: Pose, depth: float) -> np.ndarray:
    """A ROS-order world covariance in ``ref``'s camera axes, position / ``depth`` (as :func:`camera_axes_error`)."""
    B = np.zeros((6, 6))
    B[:3, :3] = ref.R / depth
    B[3:, 3:] = ref.R
    return B @ covariance @ B.T


def _sampled(rec, image_ids: tuple[int, ...], n: int) -> list[int]:
    """Up to ``n`` of the registered ``image_ids`` that observe 3D points, evenly spread over them."""
    ids = [int(i) for i in image_ids if rec.images[int(i)].num_points3D > 0]
    if len(ids) <= n:
        return ids
    return [ids[int(k)] for k in np.linspace(0, len(ids) - 1, n).round().astype(int)]


def _observations(rec, image_ids: tuple[int, ...], point_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point row, image id, keypoint xy) of every observation of ``point_ids`` by the registered ``image_ids``
    (through the points' tracks: the cost grows with the points asked for, not with the map)."""
    posed = {int(i) for i in image_ids}
    points2D: dict[int, object] = {}
    rows, iids, xys = [], [], []
    for r, pid in enumerate(np.asarray(point_ids, np.int64)):
        for el in rec.points3D[int(pid)].track.elements:
            iid = int(el.image_id)
            if iid not in posed:
                continue
            if iid not in points2D:
                points2D[iid] = rec.images[iid].points2D
            rows.append(r)
            iids.append(iid)
            xys.append(points2D[iid][int(el.point2D_idx)].xy)
    return np.asarray(rows, np.int64), np.asarray(iids, np.int64), np.asarray(xys, np.float64).reshape(-1, 2)


def _ray_terms(rec, iids: np.ndarray, xy: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per observation (image ``iids``, keypoint ``xy``, its point at ``xyz``) its term of the ray-midpoint normal
    equations ``A X = b``: ``M = w (I − d dᵀ)`` and ``M c`` (ray direction ``d`` from camera centre ``c``, weight
    ``w`` = 1 / squared distance, so that the residual is an angle)."""
    M = np.empty((len(iids), 3, 3))
    Mc = np.empty((len(iids), 3))
    for iid in np.unique(iids):
        sel = iids == iid
        pose = image_pose(rec.images[int(iid)])
        n = np.asarray(rec.cameras[rec.images[int(iid)].camera_id].cam_from_img(xy[sel]), np.float64)
        d = np.c_[n, np.ones(len(n))] @ pose.R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = pose.center
        w = 1.0 / np.maximum(np.sum((xyz[sel] - c) ** 2, axis=1), 1e-24)
        M[sel] = w[:, None, None] * (np.eye(3)[None] - d[:, :, None] * d[:, None, :])
        Mc[sel] = M[sel] @ c
    return M, Mc


def leave_one_out(rec, image_ids: tuple[int, ...], point_ids: np.ndarray, xyz: np.ndarray,
                  config: ConsistencyConfig = ConsistencyConfig()) -> MapConsistency:
    """Each of up to ``config.images`` registered images (``image_ids``, evenly spread) localized against its points
    re-triangulated without it (module docstring); ``point_ids`` / ``xyz``: the map's points."""
    import pycolmap

    from .localization import inlier_depth, pose_covariance

    ids = _sampled(rec, image_ids, config.images)
    row_of = {int(p): i for i, p in enumerate(np.asarray(point_ids, np.int64))}
    seen = sorted({int(p.point3D_id) for iid in ids for p in rec.images[iid].points2D
                   if p.has_point3D() and int(p.point3D_id) in row_of})
    X0 = np.asarray(xyz, np.float64).reshape(-1, 3)[[row_of[p] for p in seen]]
    rows, iids, xy = _observations(rec, image_ids, np.asarray(seen, np.int64))
    M, Mc = _ray_terms(rec, iids, xy, X0[rows])
    ray = np.isfinite(M).all(axis=(1, 2)) & np.isfinite(Mc).all(axis=1)   # a keypoint the camera cannot undistort
    rows, iids, xy, M, Mc = rows[ray], iids[ray], xy[ray], M[ray], Mc[ray]  # (cam_from_img: NaN) has no ray
    A = np.zeros((len(seen), 3, 3))
    b = np.zeros((len(seen), 3))
    np.add.at(A, rows, M)
    np.add.at(b, rows, Mc)
    # per (point, image) pair its rays' sum: a track may list an image twice, and leaving it out takes out both
    pair_key, pair = np.unique(rows * (int(iids.max(initial=0)) + 1) + iids, return_inverse=True)
    Mp, Mcp = np.zeros((len(pair_key), 3, 3)), np.zeros((len(pair_key), 3))
    np.add.at(Mp, pair, M)
    np.add.at(Mcp, pair, Mc)
    count = np.bincount(rows[np.unique(pair, return_index=True)[1]], minlength=len(seen))  # images per point
    opts = pycolmap.AbsolutePoseRefinementOptions()
    names, errors, owns = [], [], []
    for iid in ids:
        own = np.flatnonzero((iids == iid) & (count[rows] >= config.min_track))
        r = rows[own]
        Al, bl = A[r] - Mp[pair[own]], b[r] - Mcp[pair[own]]
        trace = np.trace(Al, axis1=1, axis2=2)
        good = np.linalg.eigvalsh(Al)[:, 0] / np.maximum(trace, 1e-300) > config.min_ray_spread
        if good.sum() < config.min_points:
            continue
        X = np.linalg.solve(Al[good], bl[good][..., None])[..., 0]
        p2d = xy[own][good]
        pose = image_pose(rec.images[iid])
        depth = inlier_depth(pose, X)        # as the query's floor is placed (Localizer)
        if depth <= 0:
            continue
        cam = rec.cameras[rec.images[iid].camera_id]
        ret = pycolmap.refine_absolute_pose(pose_to_rigid3d(pose), p2d, X, np.ones(len(p2d), bool), cam, opts)
        if ret is None:
            continue
        est = pose_from_rigid3d(ret["cam_from_world"])
        e = camera_axes_error(est, pose, depth)
        cov = _camera_axes(pose_covariance(est, p2d - 0.5, X, camera_from_pycolmap(cam), opts.loss_function_scale),
                           pose, depth)
        if np.all(np.isfinite(e)) and np.all(np.isfinite(cov)):
            names.append(rec.images[iid].name)
            errors.append(e)
            owns.append(cov)
    E = np.asarray(errors, np.float64).reshape(-1, 6)
    size = np.linalg.norm(E, axis=1)
    kept = size <= config.gross * np.median(size) + 1e-12 if len(size) else np.zeros(0, bool)
    if kept.sum() < config.min_images:
        kept = np.zeros(len(size), bool)
    m = max(int(kept.sum()), 1)
    excess = E[kept].T @ E[kept] / m - np.asarray(owns, np.float64).reshape(-1, 6, 6)[kept].sum(axis=0) / m
    vals, vecs = np.linalg.eigh(0.5 * (excess + excess.T))
    floor = (vecs * np.clip(vals, 0.0, None)) @ vecs.T       # what the images' own uncertainty does not explain
    out = MapConsistency(tuple(names), E, kept, 0.5 * (floor + floor.T))
    log.debug("map consistency: %s", out.summary())
    return out


#: a floor above this (rotation, degrees) says the map's poses disagree with its images, and the build says so:
#: the dev maps' floors are 0.007–0.341° (bird 0.253°, statue 0.341°, session 15)
WARN_FLOOR_DEG = 0.5


def floor_warns(summary: dict) -> bool:
    """Whether a :meth:`MapConsistency.summary` floor is above :data:`WARN_FLOOR_DEG`."""
    return bool(summary["floor_rotation_deg"] > WARN_FLOOR_DEG)


def describe(summary: dict) -> str:
    """One line for ``map build`` / ``map align --refine`` / the node (``summary``: :meth:`MapConsistency.summary`)."""
    if not summary["images_checked"]:
        return ("map consistency: no map image has enough points seen by other map images to be checked against "
                "its pose")
    floor = summary["floor_rotation_deg"]
    line = (f"map consistency: {summary['images_checked']} map images left out agree with their poses to "
            f"{summary['rotation_deg_median']:.3f} deg and {100 * summary['position_per_depth_median']:.2f} % of "
            f"their depth (median); beyond their own uncertainty {floor:.3f} deg")
    if floor_warns(summary):
        line += (f" -- above {WARN_FLOOR_DEG} deg: THE POSES DISAGREE WITH THE IMAGES (check the poses' clock, "
                 "--pose-time-offset, the camera mount, --body-from-camera, and the calibration); every published "
                 "covariance carries it")
    return line


def check_map(map_dir, config: ConsistencyConfig = ConsistencyConfig()) -> dict:
    """:meth:`MapConsistency.summary` of a built map (as the node computes it at start-up), ``line`` added
    (:func:`describe`) and ``warn``: the floor is above :data:`WARN_FLOOR_DEG`."""
    from .mapbundle import MapBundle

    with MapBundle.load(map_dir) as bundle:
        summary = bundle.consistency(config).summary()
    line, warn = describe(summary), floor_warns(summary)
    if warn:
        log.warning("map %s: %s", map_dir, line)
    return {**summary, "line": line, "warn": warn}
