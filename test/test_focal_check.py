"""The camera-fit check of an accepted pose (semcond_core.focal_check): a wrong focal length is refused
(camera_mismatch), a right one or one the points do not determine is not."""
from __future__ import annotations

import math

import numpy as np
import pytest

from semcond_core.focal_check import (FocalCheckConfig, FocalFit, fit_focal, focal_mismatch, mean_focal,
                                      mismatch_reason, project, with_focal_scale)
from semcond_core.localization import _rotvec_to_R
from semcond_core.types import Camera, Pose

CAMERA = Camera("SIMPLE_RADIAL", 640, 480, (500.0, 319.5, 239.5, 0.0))


def _problem(seed: int = 0, n: int = 300, depth=(2.0, 6.0), spread: float = 1.0, noise: float = 0.5):
    """Points seen by CAMERA at a known pose, their pixels with ``noise`` px of Gaussian noise."""
    rng = np.random.default_rng(seed)
    pose = Pose(_rotvec_to_R(rng.normal(scale=0.2, size=3)), rng.normal(scale=0.5, size=3))
    z = rng.uniform(*depth, size=n)
    uv = np.stack([rng.uniform(20, 620, n), rng.uniform(20, 460, n)], axis=1)
    xy = (uv - [319.5, 239.5]) / 500.0 * spread
    pc = np.column_stack([xy * z[:, None], z])
    p3d = (pc - pose.t) @ pose.R            # world points: pose.transform(p3d) == pc
    p2d = CAMERA.project(pose.transform(p3d)) + rng.normal(scale=noise, size=(n, 2))
    return pose, p2d, p3d


def _pose_for(camera: Camera, p2d: np.ndarray, p3d: np.ndarray) -> Pose:
    """What PnP gives with ``camera`` (refined with the focal length fixed): the pose a localizer publishes."""
    import pycolmap

    from semcond_core.mapbundle import camera_to_pycolmap, pose_from_rigid3d

    ret = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, camera_to_pycolmap(camera, 1))
    assert ret is not None
    return pose_from_rigid3d(ret["cam_from_world"])


def test_with_focal_scale_scales_only_the_focal_length():
    for cam in (CAMERA, Camera("PINHOLE", 640, 480, (500.0, 510.0, 320.0, 240.0)),
                Camera("OPENCV", 640, 480, (500.0, 510.0, 320.0, 240.0, 0.1, -0.01, 0.001, 0.002)),
                Camera("RADIAL", 640, 480, (500.0, 320.0, 240.0, 0.1, -0.01))):
        scaled = with_focal_scale(cam, 1.25)
        assert mean_focal(scaled) == pytest.approx(1.25 * mean_focal(cam))
        n_focal = 2 if cam.model in ("PINHOLE", "OPENCV") else 1
        assert scaled.params[:n_focal] == pytest.approx([1.25 * p for p in cam.params[:n_focal]])
        assert scaled.params[n_focal:] == cam.params[n_focal:]    # principal point and distortion: unchanged
        assert (scaled.model, scaled.width, scaled.height) == (cam.model, cam.width, cam.height)


def test_project_is_the_cameras_projection():
    rng = np.random.default_rng(4)
    pc = np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(1, 4, 200)])
    for cam in (CAMERA, Camera("SIMPLE_RADIAL", 640, 480, (500.0, 319.5, 239.5, -0.05)),
                Camera("RADIAL", 640, 480, (500.0, 320.0, 240.0, 0.1, -0.01)),
                Camera("OPENCV", 640, 480, (500.0, 510.0, 320.0, 240.0, 0.1, -0.01, 0.001, 0.002))):
        np.testing.assert_allclose(project(cam, pc), cam.project(pc), atol=1e-9)


def test_the_right_focal_length_fits_and_passes():
    pose, p2d, p3d = _problem()
    fit = fit_focal(_pose_for(CAMERA, p2d, p3d), p2d, p3d, CAMERA)
    assert fit is not None and abs(fit.ratio - 1) < 0.01 and fit.sigma < 0.01
    assert focal_mismatch(_pose_for(CAMERA, p2d, p3d), p2d, p3d, CAMERA) == ""


@pytest.mark.parametrize("scale", [0.85, 1.15, 1.46])
def test_a_wrong_focal_length_is_refused_and_the_true_one_named(scale):
    """The pose PnP gives with the wrong camera is off (the error the check exists for); its inliers, refined
    with the focal length free, put the focal length back at 500 px."""
    pose, p2d, p3d = _problem(seed=1)
    wrong = with_focal_scale(CAMERA, scale)
    published = _pose_for(wrong, p2d, p3d)
    assert np.linalg.norm(published.center - pose.center) > 0.1       # the wrong camera moves the pose
    fit = fit_focal(published, p2d, p3d, wrong)
    assert fit is not None and fit.fitted == pytest.approx(500.0, rel=0.02)
    reason = focal_mismatch(published, p2d, p3d, wrong)
    assert reason.startswith("camera_mismatch") and f"{500 * scale:.0f} px" in reason


def test_a_view_that_does_not_determine_the_focal_length_is_not_refused_for_it():
    """Distant points in a narrow field of view: focal length and distance trade off (the σ guard), so a
    wrong focal length is not detectable and the check says nothing rather than refuse the pose."""
    pose, p2d, p3d = _problem(seed=2, n=60, depth=(80.0, 80.5), noise=1.0)
    wrong = with_focal_scale(CAMERA, 1.15)
    published = _pose_for(wrong, p2d, p3d)
    fit = fit_focal(published, p2d, p3d, wrong)
    assert fit is None or fit.sigma > 0.1               # the points do not determine it, and the fit says so
    assert focal_mismatch(published, p2d, p3d, wrong) == ""


def test_the_rule_needs_both_the_deviation_and_its_significance():
    rule = FocalCheckConfig(max_deviation=0.08, min_sigmas=5.0)
    assert mismatch_reason(FocalFit(500.0, 600.0, 1.2, 0.01), rule).startswith("camera_mismatch")
    assert mismatch_reason(FocalFit(500.0, 600.0, 1.2, 0.1), rule) == ""       # 1.8 sigma: not determined
    assert mismatch_reason(FocalFit(500.0, 530.0, 1.06, 0.001), rule) == ""    # determined, within 8 %
    assert mismatch_reason(FocalFit(500.0, 450.0, 0.9, 0.01), rule).startswith("camera_mismatch")
    assert mismatch_reason(None, rule) == ""
    assert mismatch_reason(FocalFit(500.0, 600.0, 1.2, 0.01), FocalCheckConfig(max_deviation=None)) == ""


def test_off_and_too_few_points():
    pose, p2d, p3d = _problem(seed=3)
    wrong = with_focal_scale(CAMERA, 1.3)
    published = _pose_for(wrong, p2d, p3d)
    assert focal_mismatch(published, p2d, p3d, wrong, FocalCheckConfig(max_deviation=None)) == ""
    assert fit_focal(published, p2d[:5], p3d[:5], wrong) is None
    assert focal_mismatch(published, p2d, p3d, wrong).startswith("camera_mismatch")
    assert math.isfinite(fit_focal(published, p2d, p3d, wrong).sigmas)
