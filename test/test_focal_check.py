"""The camera-fit check of an accepted pose (semcond_core.focal_check): a wrong focal length is refused
(camera_mismatch), a right one or one the points do not determine is not."""
from __future__ import annotations

import math

import numpy as np
import pytest

from semcond_core.focal_check import (CameraFit, FocalCheckConfig, FocalFit, camera_fit, fit_focal, focal_mismatch,
                                      mean_focal, mismatch_reason, with_focal_scale)
from semcond_core.localization import pose_covariance
from semcond_core.types import Camera, Pose, rotvec_to_R

CAMERA = Camera("SIMPLE_RADIAL", 640, 480, (500.0, 319.5, 239.5, 0.0))


def _problem(seed: int = 0, n: int = 300, depth=(2.0, 6.0), spread: float = 1.0, noise: float = 0.5):
    """Points seen by CAMERA at a known pose, their pixels with ``noise`` px of Gaussian noise."""
    rng = np.random.default_rng(seed)
    pose = Pose(rotvec_to_R(rng.normal(scale=0.2, size=3)), rng.normal(scale=0.5, size=3))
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


def test_camera_project_is_opencvs_projection():
    """Camera.project (numpy, any leading shape: the check projects seven poses at once) is cv2.projectPoints."""
    import cv2

    rng = np.random.default_rng(4)
    pc = np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(1, 4, 200)])
    for cam in (CAMERA, Camera("SIMPLE_RADIAL", 640, 480, (500.0, 319.5, 239.5, -0.05)),
                Camera("PINHOLE", 640, 480, (500.0, 510.0, 320.0, 240.0)),
                Camera("RADIAL", 640, 480, (500.0, 320.0, 240.0, 0.1, -0.01)),
                Camera("OPENCV", 640, 480, (500.0, 510.0, 320.0, 240.0, 0.1, -0.01, 0.001, 0.002))):
        ref, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
        np.testing.assert_allclose(cam.project(pc), ref.reshape(-1, 2), atol=1e-9)
        np.testing.assert_allclose(cam.project(np.stack([pc, 2 * pc])), np.stack([ref.reshape(-1, 2)] * 2), atol=1e-9)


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


def _nees(pose: Pose, truth: Pose, cov: np.ndarray) -> float:
    e = pose.center - truth.center
    return float(e @ np.linalg.solve(cov[:3, :3], e))


def test_the_shift_points_from_the_published_pose_to_the_true_one():
    """A focal length 3 % off (within the check's 8 %): the pose PnP gives is ~0.1 m off; the shift of
    focal_uncertainty (ROS order: centre, then world-frame rotation vector) undoes most of it."""
    pose, p2d, p3d = _problem(seed=5)
    wrong = with_focal_scale(CAMERA, 1.03)
    published = _pose_for(wrong, p2d, p3d)
    fit = camera_fit(published, p2d, p3d, wrong)
    assert fit.fit is not None and mismatch_reason(fit.fit) == ""          # published, not refused
    off = np.linalg.norm(published.center - pose.center)
    assert off > 0.05
    assert np.linalg.norm(published.center + fit.shift[:3] - pose.center) < 0.2 * off


def test_gauss_newton_steps_map_to_the_ros_perturbation_of_the_covariance():
    """_gn_to_ros: a (ω, δt) step of cam_from_world (R' = Exp(ω)R, t' = t + δt) is, to first order, the ROS-order
    perturbation (δc, δθ) of world_from_camera that localization.pose_covariance uses (_ros_perturbed)."""
    from semcond_core.focal_check import _gn_to_ros
    from semcond_core.localization import _ros_perturbed

    rng = np.random.default_rng(7)
    pose = Pose(rotvec_to_R(rng.normal(size=3)), rng.normal(size=3))
    step = rng.normal(size=6) * 1e-5
    moved = Pose(rotvec_to_R(step[:3]) @ pose.R, pose.t + step[3:])
    ros = _ros_perturbed(pose, _gn_to_ros(pose) @ step)
    np.testing.assert_allclose(ros.R, moved.R, atol=1e-9)
    np.testing.assert_allclose(ros.t, moved.t, atol=1e-9)


@pytest.mark.parametrize("scale", [0.95, 0.97, 1.03, 1.05])
def test_the_inflated_covariance_covers_a_focal_length_the_check_lets_through(scale):
    """Twelve views each: with the focal-exact covariance (× 2.5, as published) every error lies far outside
    3σ; with the focal length's share and the shift added every one lies within it."""
    before, after = [], []
    for seed in range(12):
        pose, p2d, p3d = _problem(seed=seed)
        wrong = with_focal_scale(CAMERA, scale)
        published = _pose_for(wrong, p2d, p3d)
        fit = camera_fit(published, p2d, p3d, wrong)
        assert mismatch_reason(fit.fit) == ""
        cov = pose_covariance(published, p2d, p3d, wrong)
        before.append(_nees(published, pose, 2.5 * cov))
        after.append(_nees(published, pose, fit.inflate(cov, 2.5)))
    assert min(before) > 14.16 and max(after) <= 14.16, (before, after)


def test_a_right_camera_keeps_its_covariance_within_a_small_factor():
    ratios = []
    for seed in range(12):
        pose, p2d, p3d = _problem(seed=seed)
        published = _pose_for(CAMERA, p2d, p3d)
        cov = pose_covariance(published, p2d, p3d, CAMERA)
        inflated = camera_fit(published, p2d, p3d, CAMERA).inflate(cov, 2.5)
        assert np.linalg.eigvalsh(inflated - 2.5 * cov).min() > -1e-12        # it only grows
        ratios.append(math.sqrt(np.trace(inflated[:3, :3]) / np.trace(2.5 * cov[:3, :3])))
    assert float(np.median(ratios)) < 2.0, ratios


def test_a_view_that_does_not_determine_the_focal_length_gets_the_priors_depth_uncertainty():
    """80 m away in a narrow view, focal length and distance trade off: the inliers cannot tell a 5 % wrong focal
    length (no refusal), the pose is ~4 m off, and the covariance says so — along the view, about prior_sigma ×
    the distance, not the decimetres it claims with the focal length exact."""
    pose, p2d, p3d = _problem(seed=2, n=60, depth=(80.0, 80.5), noise=1.0)
    wrong = with_focal_scale(CAMERA, 1.05)
    published = _pose_for(wrong, p2d, p3d)
    config = FocalCheckConfig(prior_sigma=0.05)
    fit = camera_fit(published, p2d, p3d, wrong, config)
    assert mismatch_reason(fit.fit, config) == ""
    axis = published.R[2]                                      # the optical axis in the world frame
    cov = pose_covariance(published, p2d, p3d, wrong)
    along = math.sqrt(axis @ fit.inflate(cov, 2.5)[:3, :3] @ axis)
    assert math.sqrt(axis @ (2.5 * cov[:3, :3]) @ axis) < 1.0 and 2.0 < along < 8.0       # 0.05 × 80 m = 4 m
    assert _nees(published, pose, 2.5 * cov) > 14.16 >= _nees(published, pose, fit.inflate(cov, 2.5))


def test_no_inflation_when_off():
    pose, p2d, p3d = _problem(seed=6)
    published = _pose_for(CAMERA, p2d, p3d)
    cov = pose_covariance(published, p2d, p3d, CAMERA)
    for config in (FocalCheckConfig(prior_sigma=None), FocalCheckConfig(max_deviation=None, prior_sigma=None)):
        fit = camera_fit(published, p2d, p3d, CAMERA, config)
        assert fit.shift is None and fit.covariance is None
        np.testing.assert_array_equal(fit.inflate(cov, 2.5), cov * 2.5)
    assert camera_fit(published, p2d[:5], p3d[:5], CAMERA) == CameraFit()
    assert camera_fit(published, p2d, p3d, CAMERA, FocalCheckConfig(max_deviation=None)).fit is None
    with pytest.raises(ValueError, match="prior_sigma"):
        FocalCheckConfig(prior_sigma=0.0)
