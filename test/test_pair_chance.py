"""The chance-level test of SfM pairs (``semcond_core/pair_chance.py``) and its place in ``verify_pair``
(issue #16, item 3): a real wide-baseline pair that verifies only ~25 % of its matches is kept when the
focal length is guessed (the old fixed 30 % ratio dropped it); matches between unrelated keypoints are not.

Correspondences are generated (true f = 700 px at 640×480, a 35° rotation); verification is real pycolmap."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.camera_priors import default_camera
from semcond_core.mapping import MapBuildConfig, verify_pair
from semcond_core.pair_chance import ChanceTestConfig, beats_chance, chance_inliers
from semcond_core.types import Matches

W, H = 640, 480
K = np.array([[700.0, 0, W / 2], [0, 700.0, H / 2], [0, 0, 1]])


def _wide_pair(n_true: int = 70, n_false: int = 210, seed: int = 0):
    """Keypoints of two images and MNN-like matches: ``n_true`` correct ones (35° apart, 0.7 px noise) and
    ``n_false`` between unrelated keypoints spread over both images."""
    import cv2

    rng = np.random.default_rng(seed)
    R = cv2.Rodrigues(np.array([0.1, 0.6, 0.05]))[0]
    t = np.array([-2.5, 0.2, 0.8])
    X = np.c_[rng.uniform(-2, 2, n_true), rng.uniform(-1.5, 1.5, n_true), rng.uniform(5, 8, n_true)]
    x0, x1 = X @ K.T, (X @ R.T + t) @ K.T
    t0 = x0[:, :2] / x0[:, 2:] + rng.normal(scale=0.7, size=(n_true, 2))
    t1 = x1[:, :2] / x1[:, 2:] + rng.normal(scale=0.7, size=(n_true, 2))
    f0 = np.c_[rng.uniform(0, W, n_false), rng.uniform(0, H, n_false)]
    f1 = np.c_[rng.uniform(0, W, n_false), rng.uniform(0, H, n_false)]
    kp0, kp1 = np.r_[t0, f0].astype(np.float32), np.r_[t1, f1].astype(np.float32)
    idx = np.arange(len(kp0))
    return kp0, kp1, idx


def _matches(idx: np.ndarray) -> Matches:
    return Matches(idx.astype(np.int64), idx.astype(np.int64), np.ones(len(idx), np.float32))


def _verify(kp0, kp1, idx, config: MapBuildConfig, ratio: float):
    cam = default_camera(W, H)      # the guessed 1.2·W focal length, as a build without calibration has
    return verify_pair(_matches(idx), kp0, kp1, cam, cam, None, None, False, config,
                       focal_priors=(False, False), camera_ids=(1, 1), min_inlier_ratio=ratio)


def test_shuffled_matches_set_the_chance_level():
    kp0, kp1, idx = _wide_pair()
    mm = np.c_[idx, idx]
    chance = chance_inliers(kp0, kp1, mm, 4.0)
    assert 0 < chance < 60                  # what random correspondences of these keypoints reach
    assert beats_chance(70, kp0, kp1, mm, 4.0)
    assert not beats_chance(chance, kp0, kp1, mm, 4.0)
    assert chance_inliers(kp0, kp1, mm, 4.0) == chance          # seeded: the same answer every time


def test_a_wide_baseline_pair_is_kept_and_a_false_one_dropped():
    config = MapBuildConfig()
    kp0, kp1, idx = _wide_pair()
    geom = _verify(kp0, kp1, idx, config, config.sfm_min_inlier_ratio)
    assert geom is not None and 60 <= len(geom.inlier_matches) <= 110      # ~25 % of the 280 matches
    # the rule before: >= 30 % of the matches had to verify, which drops this real pair
    assert _verify(kp0, kp1, idx, config, 0.3) is None
    # unrelated images: the same keypoints, correspondences between unrelated points only
    rng = np.random.default_rng(5)
    false0 = np.c_[rng.uniform(0, W, 280), rng.uniform(0, H, 280)].astype(np.float32)
    false1 = np.c_[rng.uniform(0, W, 280), rng.uniform(0, H, 280)].astype(np.float32)
    assert _verify(false0, false1, np.arange(280), config, config.sfm_min_inlier_ratio) is None


def test_the_chance_test_is_only_for_guessed_focal_lengths():
    rng = np.random.default_rng(6)
    kp0 = np.c_[rng.uniform(0, W, 300), rng.uniform(0, H, 300)].astype(np.float32)
    kp1 = np.c_[rng.uniform(0, W, 300), rng.uniform(0, H, 300)].astype(np.float32)
    off = MapBuildConfig(chance_test=ChanceTestConfig(enabled=False), sfm_min_inlier_ratio=0.0)
    on = MapBuildConfig(sfm_min_inlier_ratio=0.0)
    # random correspondences do fit some F with >= 15 inliers: only the chance test stops them
    assert _verify(kp0, kp1, np.arange(300), off, 0.0) is not None
    assert _verify(kp0, kp1, np.arange(300), on, 0.0) is None


@pytest.mark.parametrize("factor", [1.0, 3.0])
def test_factor_scales_the_bar(factor):
    kp0, kp1, idx = _wide_pair()
    mm = np.c_[idx, idx]
    cfg = ChanceTestConfig(factor=factor)
    chance = chance_inliers(kp0, kp1, mm, 4.0, cfg)
    assert beats_chance(int(np.ceil(factor * chance)), kp0, kp1, mm, 4.0, cfg)
    assert not beats_chance(int(np.ceil(factor * chance)) - 1, kp0, kp1, mm, 4.0, cfg)
