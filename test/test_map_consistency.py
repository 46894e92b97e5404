"""The map's own images against their points (semcond_core.map_consistency), on hand-built COLMAP reconstructions."""
from __future__ import annotations

import math

import numpy as np
import pytest

from semcond_core.localization import _ros_perturbed
from semcond_core.map_consistency import (ConsistencyConfig, MapConsistency, _camera_axes, camera_axes_error,
                                          leave_one_out)
from semcond_core.types import Pose, rotvec_to_R

pycolmap = pytest.importorskip("pycolmap")

W, H, F = 640, 480, 500.0


def _look_at(c: np.ndarray, target: np.ndarray) -> Pose:
    z = target - c
    z /= np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return Pose(R, -R @ c)


def _rigid(pose: Pose):
    q = pose.qvec  # w x y z
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), pose.t)


def _reconstruction(n_images: int = 16, n_points: int = 400, pixel_noise: float = 0.0,
                    stored_rotation_deg: float = 0.0, seed: int = 0, listed_twice: int = 0):
    """Cameras on an arc looking at a box of points; observations are the exact projections (+ ``pixel_noise`` px)
    at the true poses, the stored poses are those turned by a random rotation of ``stored_rotation_deg``. Image
    ``listed_twice`` (an image id) has each of its observations twice: two keypoints at the same place, both in the
    point's track."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1.5, -1.0, -1.0], [1.5, 1.0, 1.0], (n_points, 3))
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                                    params=[F, F, W / 2, H / 2], camera_id=1))
    obs = {}
    for i in range(n_images):
        a = math.radians(-50 + 100 * i / (n_images - 1))
        truth = _look_at(np.array([6 * math.sin(a), 0.3 * math.cos(3 * a), -6 * math.cos(a)]), np.zeros(3))
        pc = X @ truth.R.T + truth.t
        uv = F * pc[:, :2] / pc[:, 2:] + [W / 2, H / 2] + rng.normal(0, pixel_noise, (n_points, 2))
        seen = np.flatnonzero((uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H))
        if i + 1 == listed_twice:
            seen = np.r_[seen, seen]
        turn = rng.normal(size=3)
        turn *= math.radians(stored_rotation_deg) / np.linalg.norm(turn)
        stored = Pose(rotvec_to_R(turn) @ truth.R, rotvec_to_R(turn) @ truth.t)   # turned about its own centre
        image = pycolmap.Image(name=f"im{i:02d}.png", camera_id=1, image_id=i + 1,
                               points2D=pycolmap.Point2DList([pycolmap.Point2D(uv[j]) for j in seen]))
        rec.add_image_with_trivial_frame(image, _rigid(stored))
        obs[i + 1] = seen
    pids = [rec.add_point3D(X[j], pycolmap.Track()) for j in range(n_points)]
    for iid, seen in obs.items():
        for k, j in enumerate(seen):
            rec.add_observation(pids[j], pycolmap.TrackElement(iid, k))
    return rec


def _check(rec, config: ConsistencyConfig = ConsistencyConfig()) -> MapConsistency:
    ids = tuple(sorted(rec.images))
    pids = np.array(sorted(rec.points3D), np.int64)
    return leave_one_out(rec, ids, pids, np.array([rec.points3D[int(p)].xyz for p in pids]), config)


def _floor_rotation_deg(mc: MapConsistency) -> float:
    return math.degrees(math.sqrt(np.trace(mc.floor[3:, 3:])))


def test_exact_poses_and_observations_have_no_floor():
    mc = _check(_reconstruction())
    assert len(mc.names) == 16 and mc.kept.all()
    assert np.abs(mc.errors).max() < 1e-6
    assert np.abs(mc.floor).max() < 1e-10


def test_poses_that_disagree_with_the_points_give_their_disagreement_as_the_floor():
    """Stored poses turned by 0.3° from the poses the observations were taken at: the left-out images are that far
    from their poses, and the floor's rotation is of that size. With the poses right and 0.5 px noise, the images'
    own uncertainty explains their differences and the floor is far smaller."""
    turned = _check(_reconstruction(pixel_noise=0.5, stored_rotation_deg=0.3))
    assert 0.15 < float(np.median(turned.rotation_deg)) < 0.6
    assert 0.15 < _floor_rotation_deg(turned) < 0.6
    right = _check(_reconstruction(pixel_noise=0.5))
    assert float(np.median(right.rotation_deg)) < 0.05
    assert _floor_rotation_deg(right) < 0.2 * _floor_rotation_deg(turned)
    assert np.all(np.linalg.eigvalsh(turned.floor) >= -1e-15)       # a covariance


def test_config_limits_the_images_checked_and_rejects_nonsense():
    mc = _check(_reconstruction(), ConsistencyConfig(images=5))
    assert len(mc.names) == 5 and mc.names[0] == "im00.png" and mc.names[-1] == "im15.png"
    with pytest.raises(ValueError):
        ConsistencyConfig(min_track=2)
    empty = _check(_reconstruction(n_points=0))          # no points: nothing to check, no floor
    assert empty.names == () and np.all(empty.floor == 0)


def test_camera_axes_error_is_the_covariances_perturbation():
    """``camera_axes_error`` of a pose perturbed by δ in the ROS order of the published covariance (the one
    ``pose_covariance`` differentiates) is δ in the reference's camera axes (position / depth)."""
    rng = np.random.default_rng(1)
    ref = _look_at(np.array([1.0, 2.0, -5.0]), np.zeros(3))
    d = np.r_[rng.normal(0, 1e-3, 3), rng.normal(0, 1e-4, 3)]
    got = camera_axes_error(_ros_perturbed(ref, d), ref, depth=4.0)
    want = np.r_[ref.R @ d[:3] / 4.0, ref.R @ d[3:]]
    np.testing.assert_allclose(got, want, atol=1e-9)
    cov = np.diag(rng.uniform(1, 2, 6))
    back = MapConsistency((), np.zeros((0, 6)), np.zeros(0, bool), _camera_axes(cov, ref, 4.0))
    np.testing.assert_allclose(back.covariance(ref, 4.0), cov, atol=1e-12)      # the inverse of _camera_axes


def test_floor_covariance_follows_the_querys_axes_and_depth():
    floor = np.zeros((6, 6))
    floor[0, 0] = 1e-4          # position along the camera's x axis, per unit depth
    floor[4, 4] = 4e-6          # rotation about the camera's y axis
    mc = MapConsistency(("a",), np.zeros((1, 6)), np.ones(1, bool), floor)
    pose = _look_at(np.array([3.0, 0.0, 0.0]), np.zeros(3))
    cov = mc.covariance(pose, depth=2.0)
    x_w, y_w = pose.R[0], pose.R[1]          # the camera's axes in the world
    np.testing.assert_allclose(cov[:3, :3], 4.0 * 1e-4 * np.outer(x_w, x_w), atol=1e-15)
    np.testing.assert_allclose(cov[3:, 3:], 4e-6 * np.outer(y_w, y_w), atol=1e-15)
    assert np.abs(cov[:3, 3:]).max() < 1e-15


def test_a_map_whose_images_cannot_be_checked_keeps_localizing_without_a_floor(monkeypatch, caplog):
    """``MapBundle.consistency`` when the check itself fails: one warning naming it, a zero floor, no exception."""
    import logging

    from semcond_core import map_consistency
    from semcond_core.mapbundle import MapBundle

    def broken(*args, **kwargs):
        raise RuntimeError("no rays")

    monkeypatch.setattr(map_consistency, "leave_one_out", broken)
    bundle = MapBundle.__new__(MapBundle)      # only what ``consistency`` reads
    bundle.path, bundle.reconstruction, bundle.image_ids = "M", None, ()
    bundle._point_ids, bundle._point_xyz, bundle._consistency = np.zeros(0, np.int64), np.zeros((0, 3)), {}
    with caplog.at_level(logging.WARNING):
        got = bundle.consistency()
        assert bundle.consistency() is got               # computed (and warned) once
    assert np.all(got.floor == 0) and got.summary()["images_checked"] == 0
    assert [r.getMessage() for r in caplog.records if "could not be checked" in r.getMessage()] == [
        "map M: its own images could not be checked against its points (RuntimeError: no rays); the published "
        "covariances have no map floor"]
    pose = Pose(np.eye(3), np.zeros(3))
    assert np.all(got.covariance(pose, 3.0) == 0)


def test_camera_axes_error_of_a_half_turn_is_a_half_turn():
    """A left-out image whose pose came out turned by exactly 180° is as far as a pose can be, not in agreement
    (the rotation vector's axis then comes from the symmetric part: the antisymmetric one is zero)."""
    ref = _look_at(np.array([1.0, 2.0, -5.0]), np.zeros(3))
    est = Pose(np.diag([1.0, -1.0, -1.0]) @ ref.R, ref.t)       # a half turn about the camera's x axis
    e = camera_axes_error(est, ref, depth=4.0)
    assert math.isclose(np.linalg.norm(e[3:]), math.pi, rel_tol=1e-9)
    np.testing.assert_allclose(np.abs(e[3:]), [math.pi, 0.0, 0.0], atol=1e-9)


def test_an_image_listed_twice_in_a_track_is_left_out_whole():
    """A track may list an image twice (COLMAP allows it). Left out, the image takes both of its rays out of the
    re-triangulation: with one left in, its own stored pose pulled its points towards it and it looked closer to
    that pose than it is. Listing each observation twice changes nothing of what the image is found to be."""
    once = _check(_reconstruction(stored_rotation_deg=0.3))
    twice = _check(_reconstruction(stored_rotation_deg=0.3, listed_twice=5))
    k = once.names.index("im04.png")
    assert twice.names == once.names and once.rotation_deg[k] > 0.2
    np.testing.assert_allclose(twice.errors[k], once.errors[k], rtol=1e-6, atol=1e-12)


def test_keypoints_the_camera_cannot_undistort_are_left_out_not_the_map():
    """A radial distortion with no inverse at some keypoints (pycolmap's ``cam_from_img`` gives NaN there: here 16
    of 6400 observations) leaves those observations out; before, their NaN rays made the eigenvalue solve raise and
    the whole map had no floor."""
    rec = _reconstruction()
    rec.cameras[1] = pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=[F, W / 2, H / 2, -1.5],
                                     camera_id=1)
    xy = np.concatenate([[p.xy for p in im.points2D] for im in rec.images.values()])
    assert np.isnan(rec.cameras[1].cam_from_img(xy)).any(axis=1).sum() > 0
    mc = _check(rec)
    assert len(mc.names) == 16 and np.all(np.isfinite(mc.errors)) and np.all(np.isfinite(mc.floor))


def test_the_line_warns_when_the_poses_disagree_with_the_images():
    """`map build` (known poses), `map align --refine` and the node print :func:`describe`; stored poses turned by
    1.5° (a clock offset or a mount the poses were not corrected for) are named as wrong, 0.5 px noise is not."""
    from semcond_core.map_consistency import WARN_FLOOR_DEG, describe

    right = describe(_check(_reconstruction(pixel_noise=0.5)).summary())
    assert right.startswith("map consistency: 16 map images left out agree with their poses to ") and "DISAGREE" not in right
    turned = _check(_reconstruction(pixel_noise=0.5, stored_rotation_deg=1.5)).summary()
    assert turned["floor_rotation_deg"] > WARN_FLOOR_DEG
    assert "THE POSES DISAGREE WITH THE IMAGES" in describe(turned) and "--pose-time-offset" in describe(turned)
    assert "no map image has enough points" in describe(MapConsistency.none().summary())
