"""Two-view self-calibration of a shared camera's focal length (``semcond_core/focal_estimation.py``), the
check a map build runs on a guessed focal length (issue #16).

Geometry is generated (random rigid motions, random 3-D points, true f = 700 px at 640×480); the F matrices
are either exact or estimated by real pycolmap from noisy projections, as in a map build."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.camera_priors import CameraPrior, default_camera
from semcond_core.focal_estimation import (FocalSearchConfig, essential_costs, estimate_shared_focal,
                                           two_view_focal_agreement, two_view_focal_estimates)
from semcond_core.sfm_cameras import BuildCamera, camera_summary, describe_camera, focal_search_cameras

W, H, F_TRUE = 640, 480, 700.0
PP = (W / 2, H / 2)   # COLMAP's convention, the one pycolmap's F matrices are in
K = np.array([[F_TRUE, 0, PP[0]], [0, F_TRUE, PP[1]], [0, 0, 1.0]])


def _rotation(rng, max_angle: float) -> np.ndarray:
    import cv2

    axis = rng.normal(size=3)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * rng.uniform(0.05, max_angle))[0]


def _motions(n: int, seed: int = 0):
    """``n`` random relative motions (R, t) of a camera looking at points 4-8 units ahead."""
    rng = np.random.default_rng(seed)
    return [(_rotation(rng, 0.35), rng.normal(size=3) * np.array([1.0, 0.6, 0.3])) for _ in range(n)], rng


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _exact_fundamentals(n: int) -> list[np.ndarray]:
    Ki = np.linalg.inv(K)
    motions, _ = _motions(n)
    return [Ki.T @ _skew(t) @ R @ Ki for R, t in motions]


def test_essential_cost_is_zero_at_the_true_focal_only():
    Fs = np.array(_exact_fundamentals(5))
    assert np.all(essential_costs(Fs, F_TRUE, PP) < 1e-9)
    assert np.all(essential_costs(Fs, 1.2 * W, PP) > 1e-3)     # COLMAP's guess is not consistent


def test_exact_fundamentals_give_the_true_focal():
    est = estimate_shared_focal(_exact_fundamentals(8), W, H, PP)
    assert est is not None and not est.at_bound and est.num_pairs == 8
    assert est.focal == pytest.approx(F_TRUE, rel=0.006)       # the grid step is 0.47 %


def _noisy_geometries(n: int, noise_px: float = 0.5):
    """(i, j) → pycolmap TwoViewGeometry of one shared camera whose focal length is only guessed (1.2·W),
    estimated by pycolmap from noisy projections, as the map build does."""
    import pycolmap

    motions, rng = _motions(n, seed=1)
    guess = pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=[1.2 * W, PP[0], PP[1], 0.0],
                            camera_id=1)
    guess.has_prior_focal_length = False
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = 4.0
    out = {}
    for k, (R, t) in enumerate(motions):
        X = np.c_[rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), rng.uniform(4, 8, 300)]
        x0 = X @ K.T
        x1 = (X @ R.T + t) @ K.T
        p0 = x0[:, :2] / x0[:, 2:] + rng.normal(scale=noise_px, size=(300, 2))
        p1 = x1[:, :2] / x1[:, 2:] + rng.normal(scale=noise_px, size=(300, 2))
        idx = np.repeat(np.arange(300, dtype=np.uint32)[:, None], 2, axis=1)
        out[(k, k + 1)] = pycolmap.estimate_two_view_geometry(guess, p0, guess, p1, idx, opts)
    return out


def test_pycolmap_geometries_of_a_guessed_camera_give_its_focal():
    geoms = _noisy_geometries(10)
    cam_ids = [1] * 11
    prior = CameraPrior(default_camera(W, H), "default", False)
    cams = [BuildCamera(default_camera(W, H), prior)]
    est = two_view_focal_estimates(geoms, cam_ids, focal_search_cameras(cams))[1]
    assert est.num_pairs == 10
    assert est.focal == pytest.approx(F_TRUE, rel=0.03), est    # the guess was 768 px (+9.7 %)


def test_only_pairs_of_one_guessed_camera_count():
    geoms = _noisy_geometries(4)
    prior = CameraPrior(default_camera(W, H), "default", False)
    exif = CameraPrior(default_camera(W, H, focal=650.0), "exif_35mm", True)
    cams = [BuildCamera(default_camera(W, H), prior), BuildCamera(default_camera(W, H, focal=650.0), exif)]
    assert set(focal_search_cameras(cams)) == {1}                # an EXIF focal length is not second-guessed
    # images 0-4 on camera 1 except image 2 on camera 2: pairs (1,2) and (2,3) mix cameras, 2 pairs remain
    ids = [1, 1, 2, 1, 1]
    assert two_view_focal_estimates(geoms, ids, focal_search_cameras(cams)) == {}     # < min_pairs (3)
    est = two_view_focal_estimates(geoms, ids, focal_search_cameras(cams), FocalSearchConfig(min_pairs=2))[1]
    assert est.num_pairs == 2


def test_focal_check_and_camera_line():
    est = estimate_shared_focal(_exact_fundamentals(6), W, H, PP)
    good = two_view_focal_agreement(F_TRUE * 1.05, est, 0.15)
    bad = two_view_focal_agreement(F_TRUE * 1.6, est, 0.15)
    assert good["agrees"] and not bad["agrees"] and bad["sfm_vs_two_view"] == pytest.approx(0.6, abs=0.01)
    prior = CameraPrior(default_camera(W, H), "default", False)
    build = BuildCamera(default_camera(W, H), prior)
    line = describe_camera(camera_summary(1, default_camera(W, H, focal=F_TRUE * 1.6), build, bad))
    assert "two-view self-calibration f=" in line and "DISAGREES" in line
    assert "DISAGREES" not in describe_camera(camera_summary(1, default_camera(W, H, focal=F_TRUE), build, good))
