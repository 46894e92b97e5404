"""Relative-pose AUC of predicted matches on validation pairs that have cameras (multiview pairs).

Matches go through the same LO-RANSAC essential-matrix protocol as ``semcond pairs``
(:func:`semcond_core.pairs.estimate_relative_pose`, 1 px) and the error is max(rotation, translation
direction) in degrees; :func:`pose_auc` gives AUC@5/10/20 in %. Used by the validation of the training
loop so that checkpoint selection can report AUC next to precision and correct matches.
"""
from __future__ import annotations

import math

import numpy as np

THRESHOLD_PX = 1.0


def pair_pose_error(kpts0: np.ndarray, kpts1: np.ndarray, pred0: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                    T_0to1: np.ndarray, threshold_px: float = THRESHOLD_PX) -> float:
    """max(rotation, translation-direction) error in degrees of the pose from the matches ``pred0``
    (index into ``kpts1`` or −1, per keypoint of image 0); ``inf`` when no pose is found."""
    from ..evaluation import relative_pose_error
    from ..pairs import estimate_relative_pose

    i = np.nonzero(np.asarray(pred0) >= 0)[0]
    if len(i) < 5:
        return math.inf
    est = estimate_relative_pose(np.asarray(kpts0)[i], np.asarray(kpts1)[np.asarray(pred0)[i]], K0, K1, threshold_px)
    if est is None:
        return math.inf
    T = np.asarray(T_0to1, dtype=np.float64)
    err_r, err_t = relative_pose_error(est[0], est[1], T[:3, :3], T[:3, 3])
    return max(err_r, err_t)


def auc_of(errors: list[float]) -> dict[str, float] | None:
    from ..evaluation import pose_auc

    return pose_auc(errors) if errors else None
