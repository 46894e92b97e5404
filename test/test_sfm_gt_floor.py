"""The SfM floor diagnostics of issue #16 on a generated scene whose cameras have *different focal lengths*.

A real COLMAP database (real pycolmap) is written from exact geometry: 3-D points in a deep box seen by a ring
of cameras with one focal length each (500–580 px), keypoints = projections + 0.3 px noise, every pair's
shared points as verified matches. On such a scene the per-image focal length *is* observable, so:

* the ground truth explains its matches to the noise level, and the same poses with wrong focal lengths do not
  (:mod:`benchmarks.sfm_gt_consistency`);
* a bundle adjustment from the ground truth with each image's focal length freed stays at the ground truth,
  while one shared camera cannot fit it (:mod:`benchmarks.sfm_gt_valley`) — the opposite of what the real
  kermit / bird databases give, which is the point of the diagnosis;
* the ``gt_cameras_fixed`` variant of ``bench_sfm_diagnosis`` gives every image its own ground-truth camera
  and keeps it fixed through incremental SfM.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from benchmarks.bench_sfm_diagnosis import _run_variant  # noqa: E402
from benchmarks.sfm_gt_consistency import (consistency, posed_from_ground_truth,  # noqa: E402
                                           triangulate_dlt)
from benchmarks.sfm_gt_valley import ba_from_ground_truth  # noqa: E402
from semcond_core.colmap_glue import camera_from_pycolmap  # noqa: E402
from semcond_core.datasets.base import Dataset, PosedImage  # noqa: E402
from semcond_core.mapping import _two_view_from_poses  # noqa: E402
from semcond_core.types import Pose  # noqa: E402

W, H = 640, 480
FOCALS = (500.0, 580.0, 520.0, 560.0, 540.0, 510.0, 570.0, 530.0)
NOISE_PX = 0.3


def _look_at(centre: np.ndarray, target: np.ndarray) -> Pose:
    f = (target - centre) / np.linalg.norm(target - centre)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f], axis=1).T
    return Pose(R, -R @ centre)


def _scene(tmp: Path, seed: int = 0):
    """(database path, ground-truth Dataset) of the module doc."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.5, 1.5, (1500, 3))
    images, obs = [], []
    for i, f in enumerate(FOCALS):
        a = 2 * np.pi * i / len(FOCALS) * 0.5          # half a ring: wide baselines, enough overlap
        centre = np.array([4.0 * np.cos(a), 4.0 * np.sin(a), 0.8 * np.sin(3 * a)])
        pose = _look_at(centre, rng.normal(0, 0.1, 3))
        cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[f, f, W / 2, H / 2], camera_id=1)
        Xc = X @ pose.R.T + pose.t
        xy = np.asarray(cam.img_from_cam(Xc), np.float64) + rng.normal(0, NOISE_PX, (len(X), 2))
        vis = np.flatnonzero((Xc[:, 2] > 0.1) & (xy[:, 0] > 1) & (xy[:, 0] < W - 1) & (xy[:, 1] > 1) & (xy[:, 1] < H - 1))
        images.append(PosedImage(f"im{i:02d}.png", camera_from_pycolmap(cam), pose, None))
        obs.append((vis, xy[vis]))
    gt = Dataset("synthetic", tmp, tuple(images))
    db_path = tmp / "database.db"
    db = pycolmap.Database.open(str(db_path))
    try:
        guess = pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=[1.2 * W, W / 2, H / 2, 0.0],
                                camera_id=1)
        db.write_camera(guess, use_camera_id=True)
        for i, (im, (_, xy)) in enumerate(zip(images, obs), start=1):
            db.write_image(pycolmap.Image(name=im.name, camera_id=1, image_id=i), use_image_id=True)
            db.write_keypoints(i, xy.astype(np.float32))
        for a in range(len(images)):
            for b in range(a + 1, len(images)):
                common, ia, ib = np.intersect1d(obs[a][0], obs[b][0], return_indices=True)
                if len(common) < 30:
                    continue
                m = np.c_[ia, ib].astype(np.uint32)
                db.write_matches(a + 1, b + 1, m)
                A, B = images[a], images[b]
                db.write_two_view_geometry(a + 1, b + 1, _two_view_from_poses(m, A.camera, B.camera,
                                                                              A.cam_from_world, B.cam_from_world))
    finally:
        db.close()
    return db_path, gt


def test_dlt_triangulation_is_exact_without_noise():
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (50, 3)) + [0, 0, 5]
    P0 = np.c_[np.eye(3), np.zeros(3)]
    P1 = np.c_[_look_at(np.array([1.0, 0.2, 0.0]), np.array([0.0, 0.0, 5.0])).R, np.zeros(3)]
    P1[:, 3] = -P1[:, :3] @ np.array([1.0, 0.2, 0.0])
    x0 = X[:, :2] / X[:, 2:]
    Xc1 = X @ P1[:, :3].T + P1[:, 3]
    x1 = Xc1[:, :2] / Xc1[:, 2:]
    np.testing.assert_allclose(triangulate_dlt(P0, P1, x0, x1), X, atol=1e-8)


def test_ground_truth_explains_its_matches_and_wrong_focals_do_not(tmp_path):
    db, gt = _scene(tmp_path)
    true = consistency(db, posed_from_ground_truth(gt))
    assert true.pairs_scored >= 10
    assert true.two_view.median < 1.5 * NOISE_PX and true.two_view.infinite == 0
    assert true.multi_view.median < 2 * NOISE_PX
    assert true.keypoints_in_tracks / true.verified_keypoints > 0.95
    wrong = {n: (pycolmap.Camera(model=c.model, width=c.width, height=c.height,
                                 params=np.asarray(c.params) * [1.06, 1.06, 1, 1], camera_id=1), P)
             for n, (c, P) in posed_from_ground_truth(gt).items()}   # every focal length 6 % too long
    bad = consistency(db, wrong)
    assert bad.two_view.median > 2 * true.two_view.median   # a pair alone absorbs much of it (measured 3.0x)
    assert bad.multi_view.median > 3 * true.multi_view.median


def test_ba_from_ground_truth_keeps_observable_per_image_focals(tmp_path):
    db, gt = _scene(tmp_path)
    res = ba_from_ground_truth(db, gt)
    poses, per_image, shared = (res["modes"][m] for m in ("poses", "poses_per_image_focal", "poses_shared_focal"))
    assert poses["centre_error_median_frac"] < 0.002
    # each image's focal length is determined here: freed, it stays within 1 % of its true value
    assert 0 < per_image["focal_error_median"] and per_image["focal_error_max"] < 0.01   # freed, and right
    assert per_image["centre_error_median_frac"] < 0.003
    # one shared camera cannot be right for 500-580 px, and it explains the tracks clearly worse
    assert shared["focal_error_max"] > 0.05
    assert shared["reprojection_error_after"] > 2 * per_image["reprojection_error_after"]


def test_gt_cameras_fixed_variant_holds_each_images_camera(tmp_path):
    db, gt = _scene(tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    res = _run_variant(db, "gt_cameras_fixed", float(np.mean(FOCALS)), gt, work)
    acc = res["accuracy"]
    assert acc["num_registered"] == len(FOCALS)
    assert sorted(res["focals"]) == pytest.approx(sorted(FOCALS), abs=1e-9)   # exactly the GT's, never refined
    assert acc["focal_error_max"] < 1e-9
    assert acc["centre_error_median_frac"] < 0.005


def _shared_radial_start(db, gt):
    """The scene triangulated under its true poses, all images on one SIMPLE_RADIAL camera (mean focal, k = 0):
    the kind of map a build makes, started where the shared camera is wrong for every image."""
    from benchmarks.sfm_gt_consistency import triangulate_under
    from benchmarks.sfm_gt_valley import shared_camera_copy

    return shared_camera_copy(triangulate_under(db, posed_from_ground_truth(gt)), "SIMPLE_RADIAL")


def test_focal_prior_ba_frees_ties_and_pulls_the_per_image_focals(tmp_path):
    from benchmarks.sfm_focal_prior_ba import FocalPriorConfig, focal_prior_sweep

    db, gt = _scene(tmp_path)
    rec = _shared_radial_start(db, gt)
    tied, tight, free = focal_prior_sweep(rec, gt, sigmas=(0.0, 0.002, None), config=FocalPriorConfig(max_iter=800))
    # absolute focal lengths (image ids follow FOCALS) and their spread
    focal = {r["sigma"]: (np.asarray(r["focal_vs_gt_per_image"]) + 1) * np.array(FOCALS) for r in (tied, tight, free)}
    spread = {sigma: np.ptp(f) for sigma, f in focal.items()}
    # no prior: the per-image focal lengths are observable here and come back within 1 %
    assert free["accuracy"]["focal_error_max"] < 0.01
    assert free["accuracy"]["centre_error_median_frac"] < 0.005
    # tied: one focal length for all, which must be > 5 % off the extremes of 500-580 px
    assert spread[0.0] < 1e-4 * focal[0.0].mean()   # (the JSON rounds to 1e-5)
    assert tied["accuracy"]["focal_error_max"] > 0.05
    # a tight prior (0.2 %) holds the focal lengths between tied and free (the data here outweigh it: measured 1.1 %)
    assert free["accuracy"]["focal_error_max"] < tight["accuracy"]["focal_error_max"] < tied["accuracy"]["focal_error_max"]
    assert spread[0.0] < spread[0.002] < spread[None]
    assert free["cost_end"] < tight["cost_end"] < tied["cost_end"]
