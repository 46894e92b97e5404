"""Evidence about a verified pair beyond its inlier count: how much of each image its inliers cover.

A pair that verifies on a small patch (a sign, a logo, a window repeated on several sides of a building, the
same silhouette seen from the front and the back) puts its inliers in a few cells of the image, where a pair
that sees the same scene puts them all over the overlap. ``inlier_coverage`` is the fraction of the cells of
a ``grid`` × ``grid`` partition of the image that hold at least one inlier (also the localizer's inlier spread,
:func:`semcond_core.verification.spread`).
"""
from __future__ import annotations

import numpy as np


def inlier_coverage(points: np.ndarray, width: int, height: int, grid: int = 8) -> float:
    """Fraction of the ``grid`` × ``grid`` cells of a ``width`` × ``height`` image holding at least one of
    ``points`` (N×2 pixels, OpenCV convention); 0 for no points."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    if len(p) == 0:
        return 0.0
    g = int(grid)
    cx = np.clip((p[:, 0] / max(float(width), 1.0) * g).astype(np.int64), 0, g - 1)
    cy = np.clip((p[:, 1] / max(float(height), 1.0) * g).astype(np.int64), 0, g - 1)
    return float(len(np.unique(cy * g + cx))) / float(g * g)
