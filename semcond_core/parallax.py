"""How well a map's 3D points are triangulated: the parallax of each point's observing rays.

A point seen by map cameras that all look at it from nearly one direction (two frames of a video a step apart)
has a depth that its observations hardly constrain: a wrong match slid along the epipolar line still triangulates
within the reprojection threshold, at a wrong depth. A pose that rests on such points is not determined by them,
however many inliers it has and however small their residuals — measured on statue-of-liberty (session 14),
three poses 0.9–3.3 u and 9–36° off were published on inliers whose points had a median parallax of 3.5–4.0°,
while every correct pose on the eleven dev and held-out scenes had ≥ 7.0°. The verifier refuses such a winner
(``VerificationConfig.min_parallax_deg``, :meth:`semcond_core.verification.Verifier.sanity`).

The parallax of a point is the largest angle between two of its rays (point → observing camera centre).
"""
from __future__ import annotations

import numpy as np


def ray_parallax(point_rows: np.ndarray, rays: np.ndarray, n_points: int, block: int = 1 << 22) -> np.ndarray:
    """Per point (``n_points``), the parallax in degrees of its ``rays`` (unit vectors, one per observation;
    ``point_rows`` names each one's point): the largest angle between two of them, 0 for fewer than two. Exact:
    the points of one track length ``k`` are compared as a dense (points, k, k) block, at most ``block`` entries
    at a time (one point's whole k × k where that alone is larger)."""
    rows = np.asarray(point_rows, np.int64)
    rays = np.asarray(rays, np.float64).reshape(-1, 3)
    out = np.zeros(int(n_points))
    if not len(rows):
        return out
    order = np.argsort(rows, kind="stable")
    rows, rays = rows[order], rays[order]
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    lengths = np.diff(np.r_[starts, len(rows)])
    for k in np.unique(lengths[lengths >= 2]):
        first = starts[lengths == k]
        step = max(1, block // int(k * k))
        for s in range(0, len(first), step):
            f = first[s:s + step]
            v = rays[f[:, None] + np.arange(k)[None, :]]              # (points, k, 3)
            low = np.einsum("pid,pjd->pij", v, v).reshape(len(f), -1).min(axis=1)
            out[rows[f]] = np.degrees(np.arccos(np.clip(low, -1.0, 1.0)))
    return out


def track_parallax(reconstruction, image_ids: tuple[int, ...], point_ids: np.ndarray,
                   xyz: np.ndarray) -> np.ndarray:
    """Parallax in degrees of the reconstruction's points ``point_ids`` (at ``xyz``, (N, 3)), over the observations
    of the registered images ``image_ids``."""
    centres = {int(iid): np.asarray(reconstruction.images[int(iid)].projection_center(), np.float64)
               for iid in image_ids}
    rows: list[int] = []
    cams: list[np.ndarray] = []
    for r, pid in enumerate(np.asarray(point_ids, np.int64)):
        for el in reconstruction.points3D[int(pid)].track.elements:
            c = centres.get(int(el.image_id))
            if c is not None:
                rows.append(r)
                cams.append(c)
    if not rows:
        return np.zeros(len(point_ids))
    rows_a = np.asarray(rows, np.int64)
    ray = np.asarray(cams) - np.asarray(xyz, np.float64).reshape(-1, 3)[rows_a]
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    return ray_parallax(rows_a, ray, len(point_ids))
