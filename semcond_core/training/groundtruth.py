"""Ground-truth correspondences between two keypoint sets (pure numpy, exact).

Two sources of geometry:

* **depth + pose** (:func:`depth_matches`): keypoints of image 0 are lifted with image 0's depth,
  moved into camera 1 with ``T_0to1`` (``cam1_from_cam0``, 4×4) and projected with ``K1``; a warped
  point counts as *visible* only if image 1's depth at the warped position agrees with the warped depth
  (``|z_warped − depth1| < depth_tol`` metres, the official code's 0.2 m), which rejects occlusions.
  By default the check is run both ways (image 1 → image 0 as well) and the reprojection distance of a
  candidate pair is the larger of the two (SuperGlue / glue-factory style).
* **homography** (:func:`homography_matches`): ``H`` maps image-0 pixels to image-1 pixels.
* **cameras only** (:func:`epipolar_matches`, multi-view images without depth such as Strecha):
  candidate pairs from an independent matcher are kept when they satisfy the ground-truth epipolar
  geometry (symmetric point-to-line distance below ``px_thresh`` pixels, triangulated point in front of
  both cameras); a keypoint is a sure negative when no keypoint of the other image lies within
  ``neg_thresh`` pixels of its epipolar line (its correspondence, wherever it is on the line, is then
  not a keypoint); everything else is ignored.

A pair ``(i, j)`` is a match when ``i`` and ``j`` are each other's nearest neighbour in that distance
and the distance is strictly below ``px_thresh`` (3 px). A keypoint is *unmatched* (a sure negative)
when it is not matched and either it is not visible in the other image (out of view, behind the camera,
occluded / depth-inconsistent) or no keypoint lies within ``neg_thresh`` pixels. Everything else
(no depth at the keypoint, depth missing at the warped position, ambiguous 3–5 px) is *ignored*.

Depth maps are float metres with 0 (or non-finite) = invalid, sampled at OpenCV pixel coordinates
(pixel centre of the top-left pixel = (0, 0)). Bilinear sampling interpolates **inverse depth**, which is
affine in pixel coordinates on any plane, so planar scenes warp exactly; it needs all four neighbours
valid. ``interp="nearest"`` rounds to the nearest pixel instead.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EPS = 1e-6      # pixels: rounding tolerance at the image border
IGNORE = -2      # value in matches0/matches1 for keypoints without a reliable label
UNMATCHED = -1   # value for keypoints that surely have no correspondence


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth correspondences of two keypoint sets."""

    matches: np.ndarray     # (M, 2) int64 index pairs (i into kpts0, j into kpts1), one-to-one
    unmatched0: np.ndarray  # (N0,) bool: keypoint of image 0 surely without correspondence
    unmatched1: np.ndarray  # (N1,) bool

    def __len__(self) -> int:
        return int(len(self.matches))

    @property
    def matches0(self) -> np.ndarray:
        """(N0,) int64: index into kpts1, ``UNMATCHED`` (−1) or ``IGNORE`` (−2) — LightGlue's convention."""
        return _assignment(self.matches[:, 0], self.matches[:, 1], self.unmatched0)

    @property
    def matches1(self) -> np.ndarray:
        """(N1,) int64: index into kpts0, ``UNMATCHED`` (−1) or ``IGNORE`` (−2)."""
        return _assignment(self.matches[:, 1], self.matches[:, 0], self.unmatched1)


def _assignment(src: np.ndarray, dst: np.ndarray, unmatched: np.ndarray) -> np.ndarray:
    out = np.full(len(unmatched), IGNORE, dtype=np.int64)
    out[unmatched] = UNMATCHED
    out[src] = dst
    return out


# ----------------------------------------------------------------------------------------- sampling


def sample_depth(depth: np.ndarray, pts: np.ndarray, interp: str = "bilinear") -> tuple[np.ndarray, np.ndarray]:
    """Depth at sub-pixel points. Returns ``(values (N,), valid (N,) bool)``; invalid values are 0.

    ``bilinear`` interpolates inverse depth from the four surrounding pixels (all must be valid);
    ``nearest`` takes the nearest pixel. Points outside ``[0, W−1] × [0, H−1]`` (bilinear) or outside the
    pixel area ``[−0.5, W−0.5) × [−0.5, H−0.5)`` (nearest) are invalid.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    H, W = depth.shape
    x, y = pts[:, 0], pts[:, 1]
    finite = np.isfinite(x) & np.isfinite(y)
    if interp == "nearest":  # the pixel area of the grid
        inside = finite & (x >= -0.5) & (y >= -0.5) & (x < W - 0.5) & (y < H - 0.5)
    else:  # the convex hull of the pixel centres (+ a rounding tolerance)
        inside = finite & (x >= -_EPS) & (y >= -_EPS) & (x <= W - 1 + _EPS) & (y <= H - 1 + _EPS)
    values = np.zeros(len(pts))
    valid = np.zeros(len(pts), dtype=bool)
    if not inside.any():
        return values, valid
    xi, yi = x[inside], y[inside]
    ok_depth = np.isfinite(depth) & (depth > 0)
    if interp == "nearest":
        c = np.clip(np.floor(xi + 0.5).astype(np.int64), 0, W - 1)
        r = np.clip(np.floor(yi + 0.5).astype(np.int64), 0, H - 1)
        v = depth[r, c]
        ok = ok_depth[r, c]
    elif interp == "bilinear":
        x0 = np.clip(np.floor(xi).astype(np.int64), 0, max(W - 2, 0))
        y0 = np.clip(np.floor(yi).astype(np.int64), 0, max(H - 2, 0))
        x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
        ax, ay = np.clip(xi - x0, 0.0, 1.0), np.clip(yi - y0, 0.0, 1.0)
        ok = ok_depth[y0, x0] & ok_depth[y0, x1] & ok_depth[y1, x0] & ok_depth[y1, x1]
        inv = np.where(ok_depth, 1.0 / np.where(ok_depth, depth, 1.0), 0.0)
        iv = ((1 - ax) * (1 - ay) * inv[y0, x0] + ax * (1 - ay) * inv[y0, x1]
              + (1 - ax) * ay * inv[y1, x0] + ax * ay * inv[y1, x1])
        v = np.where(ok, 1.0 / np.where(ok, iv, 1.0), 0.0)
    else:
        raise ValueError(f"interp must be 'bilinear' or 'nearest', got {interp!r}")
    values[inside] = np.where(ok, v, 0.0)
    valid[inside] = ok
    return values, valid


def _inside(pts: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Points inside an image of ``size = (W, H)`` (pixel area ``[-0.5, W−0.5) × [-0.5, H−0.5)``)."""
    ok = np.all(np.isfinite(pts), axis=1)
    if size is None:
        return ok
    W, H = size
    return ok & (pts[:, 0] >= -0.5) & (pts[:, 1] >= -0.5) & (pts[:, 0] < W - 0.5) & (pts[:, 1] < H - 0.5)


# -------------------------------------------------------------------------------------------- warps


def warp_depth(kpts0: np.ndarray, depth0: np.ndarray, K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray,
               interp: str = "bilinear") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp image-0 pixels into image 1 with depth and the relative pose.

    Returns ``(pts1 (N,2), z1 (N,), valid (N,))``: ``valid`` = depth present at the keypoint and the
    point in front of camera 1 (image bounds are not checked here); invalid rows of ``pts1`` are NaN.
    """
    pts1, z1, has_d0 = _warp(kpts0, depth0, K0, K1, T_0to1, interp)
    return pts1, z1, has_d0 & (z1 > 1e-9)


def _warp(kpts0, depth0, K0, K1, T_0to1, interp):
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    T = np.asarray(T_0to1, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_0to1 must be a 4x4 cam1_from_cam0 matrix, got shape {T.shape}")
    d0, has_d0 = sample_depth(depth0, kpts0, interp)
    rays = np.concatenate([kpts0, np.ones((len(kpts0), 1))], axis=1) @ np.linalg.inv(np.asarray(K0, float)).T
    X1 = (rays * d0[:, None]) @ T[:3, :3].T + T[:3, 3]
    z1 = X1[:, 2]
    front = has_d0 & (z1 > 1e-9)
    uv = X1 @ np.asarray(K1, dtype=np.float64).T
    pts1 = uv[:, :2] / np.where(front, z1, 1.0)[:, None]
    pts1[~front] = np.nan
    return pts1, z1, has_d0


def _visible_depth(kpts0, depth0, depth1, K0, K1, T_0to1, size1, depth_tol, interp):
    """Warp + visibility: returns (pts1, visible, sure_invisible)."""
    pts1, z1, has_d0 = _warp(kpts0, depth0, K0, K1, T_0to1, interp)
    in_view = has_d0 & (z1 > 1e-9) & _inside(pts1, size1)
    d1, has_d1 = sample_depth(depth1, np.where(in_view[:, None], pts1, -1.0), interp)
    consistent = in_view & has_d1 & (np.abs(z1 - d1) < depth_tol)
    # sure negatives: lifted fine but out of view / behind camera 1, or depth-inconsistent (occluded)
    sure_invisible = has_d0 & (~in_view | (has_d1 & ~consistent))
    return pts1, consistent, sure_invisible


def warp_homography(pts: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a 3×3 homography to (N,2) pixels. Returns ``(pts', valid)`` (valid = positive w)."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    uvw = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.asarray(H, dtype=np.float64).T
    valid = uvw[:, 2] > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        out = uvw[:, :2] / np.where(valid, uvw[:, 2], 1.0)[:, None]
    out[~valid] = np.nan
    return out, valid


# ---------------------------------------------------------------------------------- assignment


def _mutual_nearest(dist: np.ndarray, px_thresh: float, neg_thresh: float, invisible0: np.ndarray,
                    invisible1: np.ndarray, far0: np.ndarray, far1: np.ndarray) -> GroundTruth:
    """``far0``: visible keypoints of image 0 whose warp has no keypoint of image 1 within neg_thresh."""
    n0, n1 = dist.shape
    if n0 == 0 or n1 == 0:
        return GroundTruth(np.zeros((0, 2), np.int64), invisible0 | (n1 == 0), invisible1 | (n0 == 0))
    nn01 = np.argmin(dist, axis=1)
    nn10 = np.argmin(dist, axis=0)
    i = np.arange(n0)
    best = dist[i, nn01]
    keep = (nn10[nn01] == i) & (best < px_thresh)
    matches = np.stack([i[keep], nn01[keep]], axis=1).astype(np.int64)
    matched0 = np.zeros(n0, bool)
    matched0[matches[:, 0]] = True
    matched1 = np.zeros(n1, bool)
    matched1[matches[:, 1]] = True
    unmatched0 = ~matched0 & (invisible0 | far0)
    unmatched1 = ~matched1 & (invisible1 | far1)
    return GroundTruth(matches, unmatched0, unmatched1)


def _far(dist_one_way: np.ndarray, axis: int, neg_thresh: float) -> np.ndarray:
    """Rows (axis=1) / columns (axis=0) whose finite distances all exceed neg_thresh (and have one)."""
    if dist_one_way.shape[axis] == 0:
        return np.zeros(dist_one_way.shape[1 - axis], bool)
    m = np.min(dist_one_way, axis=axis)
    return np.isfinite(m) & (m > neg_thresh)


def _pairwise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances (len(a), len(b)); NaN rows/cols become +inf."""
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    return np.where(np.isfinite(d), d, np.inf)


def depth_matches(kpts0: np.ndarray, kpts1: np.ndarray, depth0: np.ndarray, depth1: np.ndarray,
                  K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray, px_thresh: float = 3.0,
                  depth_tol: float = 0.2, neg_thresh: float = 5.0, symmetric: bool = True,
                  interp: str = "bilinear") -> GroundTruth:
    """Ground truth from depth maps and the relative pose ``T_0to1`` (4×4, cam1_from_cam0).

    ``symmetric``: also warp image 1's keypoints into image 0 (with ``depth1`` and the inverse pose) and
    use the larger of the two reprojection distances; a pair needs both keypoints visible.
    """
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    depth0 = np.asarray(depth0, dtype=np.float64)
    depth1 = np.asarray(depth1, dtype=np.float64)
    size0 = (depth0.shape[1], depth0.shape[0])
    size1 = (depth1.shape[1], depth1.shape[0])
    T = np.asarray(T_0to1, dtype=np.float64)
    w01, vis0, inv0 = _visible_depth(kpts0, depth0, depth1, K0, K1, T, size1, depth_tol, interp)
    fwd = _pairwise(np.where(vis0[:, None], w01, np.nan), kpts1)
    w10, vis1, inv1 = _visible_depth(kpts1, depth1, depth0, K1, K0, np.linalg.inv(T), size0, depth_tol, interp)
    bwd = _pairwise(kpts0, np.where(vis1[:, None], w10, np.nan))
    dist = np.maximum(fwd, bwd) if symmetric else fwd
    return _mutual_nearest(dist, px_thresh, neg_thresh, inv0, inv1,
                           _far(fwd, 1, neg_thresh), _far(bwd, 0, neg_thresh))


def homography_matches(kpts0: np.ndarray, kpts1: np.ndarray, H: np.ndarray, px_thresh: float = 3.0,
                       size0: tuple[int, int] | None = None, size1: tuple[int, int] | None = None,
                       neg_thresh: float = 5.0, symmetric: bool = True) -> GroundTruth:
    """Ground truth for a homography ``H`` (3×3) mapping image-0 pixels to image-1 pixels.

    ``size0``/``size1`` = (W, H): keypoints warped outside the other image are sure negatives.
    ``symmetric``: distance = max(|H k0 − k1|, |k0 − H⁻¹ k1|).
    """
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3):
        raise ValueError(f"H must be 3x3, got shape {H.shape}")
    w01, ok0 = warp_homography(kpts0, H)
    vis0 = ok0 & _inside(w01, size1)
    dist = _pairwise(np.where(vis0[:, None], w01, np.nan), kpts1)
    w10, ok1 = warp_homography(kpts1, np.linalg.inv(H))
    vis1 = ok1 & _inside(w10, size0)
    bwd = _pairwise(kpts0, np.where(vis1[:, None], w10, np.nan))
    return _mutual_nearest(np.maximum(dist, bwd) if symmetric else dist, px_thresh, neg_thresh, ~vis0, ~vis1,
                           _far(dist, 1, neg_thresh), _far(bwd, 0, neg_thresh))


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def fundamental_matrix(K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray) -> np.ndarray:
    """``F`` with ``x1ᵀ F x0 = 0`` for pixels (homogeneous) of a 3-D point seen by both cameras."""
    T = np.asarray(T_0to1, dtype=np.float64)
    E = _skew(T[:3, 3]) @ T[:3, :3]
    return np.linalg.inv(np.asarray(K1, np.float64)).T @ E @ np.linalg.inv(np.asarray(K0, np.float64))


def _homog(pts: np.ndarray) -> np.ndarray:
    return np.concatenate([pts, np.ones((len(pts), 1))], axis=1)


def _line_distances(lines: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(len(lines), len(pts)) distances in pixels of points to lines ``a x + b y + c = 0``."""
    norm = np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    return np.abs(lines @ _homog(pts).T) / np.maximum(norm, 1e-12)


def _in_front(x0: np.ndarray, x1: np.ndarray, K0: np.ndarray, K1: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Midpoint triangulation of normalised rays: True where the point has positive depth in both cameras."""
    r0 = (np.linalg.inv(K0) @ _homog(x0).T).T                  # rays in camera 0
    r1 = (T[:3, :3].T @ (np.linalg.inv(K1) @ _homog(x1).T)).T  # camera-1 rays in camera-0 coordinates
    c1 = -T[:3, :3].T @ T[:3, 3]                               # camera-1 centre in camera 0
    # solve s r0 − u r1 = c1 (least squares) per pair
    a, b, c = (r0 * r0).sum(1), (r0 * r1).sum(1), (r1 * r1).sum(1)
    d, e = (r0 * c1).sum(1), (r1 * c1).sum(1)
    den = a * c - b * b
    ok = np.abs(den) > 1e-12
    s = np.where(ok, (d * c - b * e) / np.where(ok, den, 1.0), -1.0)
    u = np.where(ok, (d * b - a * e) / np.where(ok, den, 1.0), -1.0)
    return ok & (s > 0) & (u > 0)


def epipolar_matches(kpts0: np.ndarray, kpts1: np.ndarray, candidates: np.ndarray, K0: np.ndarray,
                     K1: np.ndarray, T_0to1: np.ndarray, px_thresh: float = 1.0,
                     neg_thresh: float = 5.0) -> GroundTruth:
    """Ground truth from cameras only: the ``candidates`` (M, 2) index pairs (one-to-one, e.g. from a
    strong two-view matcher) consistent with the true epipolar geometry, and sure negatives (see the
    module doc). ``T_0to1`` is cam1_from_cam0 (4×4)."""
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    cand = np.asarray(candidates, dtype=np.int64).reshape(-1, 2)
    K0, K1, T = (np.asarray(x, dtype=np.float64) for x in (K0, K1, T_0to1))
    n0, n1 = len(kpts0), len(kpts1)
    if n0 == 0 or n1 == 0:
        return GroundTruth(np.zeros((0, 2), np.int64), np.full(n0, n1 == 0), np.full(n1, n0 == 0))
    F = fundamental_matrix(K0, K1, T)
    lines1 = _homog(kpts0) @ F.T       # epipolar lines in image 1 of image-0 keypoints
    lines0 = _homog(kpts1) @ F         # epipolar lines in image 0 of image-1 keypoints
    if len(cand):
        i, j = cand[:, 0], cand[:, 1]
        d1 = np.abs((lines1[i] * _homog(kpts1[j])).sum(1)) / np.maximum(np.linalg.norm(lines1[i, :2], axis=1), 1e-12)
        d0 = np.abs((lines0[j] * _homog(kpts0[i])).sum(1)) / np.maximum(np.linalg.norm(lines0[j, :2], axis=1), 1e-12)
        keep = (np.maximum(d0, d1) < px_thresh) & _in_front(kpts0[i], kpts1[j], K0, K1, T)
        # one-to-one: drop every candidate whose keypoint appears twice
        keep &= (np.bincount(i, minlength=n0)[i] == 1) & (np.bincount(j, minlength=n1)[j] == 1)
        matches = cand[keep]
    else:
        matches = np.zeros((0, 2), np.int64)
    matched0 = np.zeros(n0, bool)
    matched0[matches[:, 0]] = True
    matched1 = np.zeros(n1, bool)
    matched1[matches[:, 1]] = True
    far0 = _line_distances(lines1, kpts1).min(axis=1) > neg_thresh
    far1 = _line_distances(lines0, kpts0).min(axis=1) > neg_thresh
    return GroundTruth(matches, ~matched0 & far0, ~matched1 & far1)


# ----------------------------------------------------------------------------------- covisibility


def covisibility(depth0: np.ndarray, K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray,
                 size1: tuple[int, int], depth1: np.ndarray | None = None, depth_tol: float = 0.2,
                 stride: int = 4) -> float:
    """Fraction of image 0's valid-depth pixels (on a ``stride`` grid) that land inside image 1
    (``size1`` = (W, H)) in front of the camera — and, with ``depth1``, depth-consistently."""
    depth0 = np.asarray(depth0, dtype=np.float64)
    H0, W0 = depth0.shape
    ys, xs = np.mgrid[0:H0:stride, 0:W0:stride]
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    d = depth0[ys.ravel(), xs.ravel()]
    has = np.isfinite(d) & (d > 0)
    if not has.any():
        return 0.0
    pts = pts[has]
    pts1, z1, valid = warp_depth(pts, depth0, K0, K1, T_0to1, interp="nearest")
    ok = valid & _inside(pts1, size1)
    if depth1 is not None:
        d1, has1 = sample_depth(depth1, np.where(ok[:, None], pts1, -1.0), "nearest")
        ok &= has1 & (np.abs(z1 - d1) < depth_tol)
    return float(ok.mean())


def relative_pose(cam0_from_world: np.ndarray, cam1_from_world: np.ndarray) -> np.ndarray:
    """``T_0to1 = cam1_from_world · cam0_from_world⁻¹`` (4×4)."""
    return np.asarray(cam1_from_world, dtype=np.float64) @ np.linalg.inv(np.asarray(cam0_from_world, float))
