"""Focal length of a shared, uncalibrated camera from its verified two-view geometries (self-calibration).

For a camera with square pixels, known principal point ``c`` and unknown focal length ``f``, every
fundamental matrix ``F`` of two images taken with it gives an essential matrix ``E = Kᵀ F K`` only at the
true ``f``; an essential matrix has two equal non-zero singular values. The estimate is the ``f`` that
makes the verified pairs' ``Kᵀ F K`` most essential (Mendonça & Cipolla 1999): a 1-D search over
``log f`` of the median over pairs of ``(σ1 − σ2) / (σ1 + σ2)``. It costs one batch of 3×3 SVDs per
candidate focal length, nothing per image, and needs no reconstruction.

What it is used for (measured, see README "Maps from unposed, uncalibrated images"): a *check* of the
focal length SfM ends with. It is not the SfM starting value: COLMAP ignores a starting focal length that
is not flagged as a prior (its two-view solver estimates one per pair), and the scenes where SfM fails here
(nerf-beer, statue-of-liberty) fail even with the ground-truth focal length given and fixed.
Degenerate configurations (optical axes that meet, e.g. cameras circling an object and aimed at its centre)
make the cost flat; the median over many pairs and the grid bounds keep the estimate finite, not right.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

log = logging.getLogger(__name__)

UNCALIBRATED = 3  # pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED: F estimated without a focal length


@dataclass(frozen=True)
class FocalSearchConfig:
    """Search range as factors of ``max(W, H)``, grid size (log-spaced), fewest pairs for an estimate and
    the relative disagreement with the SfM focal length above which a build warns."""

    min_factor: float = 0.3
    max_factor: float = 5.0
    steps: int = 600
    min_pairs: int = 3
    check_tolerance: float = 0.3


@dataclass(frozen=True)
class FocalEstimate:
    """A focal length (px) from ``num_pairs`` fundamental matrices and the median essential-matrix cost
    at it; ``at_bound``: the minimum is at the edge of the search range (no real minimum found)."""

    focal: float
    num_pairs: int
    cost: float
    at_bound: bool

    def to_dict(self) -> dict:
        return {"focal": round(float(self.focal), 3), "pairs": int(self.num_pairs), "cost": round(float(self.cost), 5),
                "at_bound": bool(self.at_bound)}


def essential_costs(fundamentals: np.ndarray, focal: float, principal_point: tuple[float, float]) -> np.ndarray:
    """``(σ1 − σ2) / (σ1 + σ2)`` of ``Kᵀ F K`` for every ``F`` (n×3×3); 0 for an exact essential matrix."""
    K = np.array([[focal, 0.0, principal_point[0]], [0.0, focal, principal_point[1]], [0.0, 0.0, 1.0]])
    s = np.linalg.svd(K.T[None] @ np.asarray(fundamentals, np.float64) @ K[None], compute_uv=False)
    return (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], 1e-300)


def estimate_shared_focal(fundamentals: Sequence[np.ndarray], width: int, height: int,
                          principal_point: tuple[float, float],
                          config: FocalSearchConfig = FocalSearchConfig()) -> FocalEstimate | None:
    """The focal length (px) that makes ``fundamentals`` (pixel F matrices of one camera, in the same pixel
    convention as ``principal_point``) most consistent with essential matrices; None with too few pairs."""
    Fs = np.asarray([np.asarray(F, np.float64) for F in fundamentals if np.all(np.isfinite(F))]).reshape(-1, 3, 3)
    norms = np.linalg.norm(Fs.reshape(len(Fs), -1), axis=1)
    Fs = Fs[norms > 0] / norms[norms > 0, None, None]
    if len(Fs) < config.min_pairs:
        return None
    long_side = float(max(width, height))
    grid = long_side * np.exp(np.linspace(np.log(config.min_factor), np.log(config.max_factor), config.steps))
    cost = np.array([np.median(essential_costs(Fs, f, principal_point)) for f in grid])
    k = int(np.argmin(cost))
    return FocalEstimate(float(grid[k]), len(Fs), float(cost[k]), k in (0, len(grid) - 1))


def two_view_focal_estimates(geometries: Mapping[tuple[int, int], object], camera_ids: Sequence[int],
                             cameras: Mapping[int, tuple[int, int, tuple[float, float]]],
                             config: FocalSearchConfig = FocalSearchConfig()) -> dict[int, FocalEstimate]:
    """Camera id → estimate, from the verified pairs (``(i, j)`` → pycolmap TwoViewGeometry, image indices)
    whose two images share that camera and whose F was estimated uncalibrated. ``cameras``: id →
    (width, height, principal point in COLMAP's pixel convention, the one the F matrices are in)."""
    by_cam: dict[int, list[np.ndarray]] = {cid: [] for cid in cameras}
    for (i, j), tvg in geometries.items():
        cid = int(camera_ids[i])
        if cid != int(camera_ids[j]) or cid not in by_cam or int(tvg.config) != UNCALIBRATED:
            continue
        by_cam[cid].append(np.asarray(tvg.F, np.float64))
    out: dict[int, FocalEstimate] = {}
    for cid, Fs in by_cam.items():
        w, h, pp = cameras[cid]
        est = estimate_shared_focal(Fs, w, h, pp, config)
        if est is not None:
            out[cid] = est
    return out


def two_view_focal_agreement(sfm_focal: float, estimate: FocalEstimate, tolerance: float) -> dict:
    """The ``map.yaml`` record comparing SfM's focal length with the two-view estimate."""
    rel = float(sfm_focal) / estimate.focal - 1.0
    return {**estimate.to_dict(), "sfm_vs_two_view": round(rel, 4),
            "agrees": bool(abs(rel) <= tolerance and not estimate.at_bound)}
