"""Is a verified pair better than chance? The test that replaces a fixed inlier ratio for SfM pairs.

Nearest-neighbour matches between two images that do not overlap still fit *some* fundamental matrix at
a few pixels: 11–20 % of them on the dev scenes (ngp-kangaroo's 360° subsample). A fixed ratio threshold
(30 %) removes those pairs but also the real wide-baseline pairs that verify only 17–25 % of their
matches, and SfM then registers 5 of 15 images. How many inliers chance gives depends on the pair (how the
keypoints spread over the two images, how many matches there are), so it is measured on the pair itself:
the same keypoints with the correspondences shuffled, through the same F-RANSAC. A pair is kept when its
verified inliers are at least ``factor`` × the best of ``shuffles`` such shuffles.

Measured on ngp-kangaroo (every=2, all 105 pairs, ground truth labels from the GT epipolar geometry): the
shuffled matches reach 26–36 inliers where the verified pairs have 24–422 (false ones up to 58); with factor 2 the
test keeps 19 pairs, all real ones, against 16 for the 30 % ratio. The shuffles use a fixed seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ChanceTestConfig:
    """``enabled``: apply the test to pairs of cameras whose focal length is guessed (SfM without
    calibration); ``factor``: inliers needed over the shuffled-match inliers; ``shuffles``: shuffles per pair
    (the best counts); ``max_num_trials``: RANSAC trials per shuffle (0.01 s each at 2000 on this CPU)."""

    enabled: bool = True
    factor: float = 2.0
    shuffles: int = 2
    max_num_trials: int = 2000
    seed: int = 0

    def to_list(self) -> list:
        return [self.enabled, self.factor, self.shuffles, self.max_num_trials, self.seed]


def chance_inliers(kp0: np.ndarray, kp1: np.ndarray, matches: np.ndarray, max_error: float,
                   config: ChanceTestConfig = ChanceTestConfig()) -> int:
    """Most F-RANSAC inliers (``max_error`` px) over ``config.shuffles`` shufflings of ``matches`` (M×2
    indices into ``kp0``/``kp1``): what the keypoints of this pair give by chance."""
    import pycolmap

    mm = np.asarray(matches, np.int64).reshape(-1, 2)
    if len(mm) < 8:
        return 0
    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error)
    opts.max_num_trials = int(config.max_num_trials)
    opts.min_num_trials = min(int(opts.min_num_trials), int(config.max_num_trials))
    opts.random_seed = int(config.seed)
    p0 = np.asarray(kp0, np.float64)[mm[:, 0]]
    p1 = np.asarray(kp1, np.float64)[mm[:, 1]]
    rng = np.random.default_rng(config.seed + len(mm))
    best = 0
    for _ in range(int(config.shuffles)):
        res = pycolmap.estimate_fundamental_matrix(p0, p1[rng.permutation(len(mm))], opts)
        best = max(best, 0 if res is None else int(res["num_inliers"]))
    return best


def beats_chance(num_inliers: int, kp0: np.ndarray, kp1: np.ndarray, matches: np.ndarray, max_error: float,
                 config: ChanceTestConfig = ChanceTestConfig()) -> bool:
    """Whether ``num_inliers`` verified inliers are at least ``config.factor`` × :func:`chance_inliers`."""
    return num_inliers >= config.factor * chance_inliers(kp0, kp1, matches, max_error, config)
