"""Localization against a map bundle (semcond_core.localization / retrieval) and its CLI.

The map is the session's synthetic:small map from test_mapping.small_map (built once).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from semcond_core.errors import InputError, MapError
from semcond_core.evaluation import evaluate_localization
from semcond_core.localization import (Localizer, LocalizerConfig, colmap_covariance_to_ros, pose_covariance,
                                       residual_variance)
from semcond_core.mapbundle import MapBundle, camera_to_pycolmap, pose_from_rigid3d
from semcond_core.retrieval import nearest_by_pose, prior_candidates, retrieve
from semcond_core.types import Camera, Pose, rotvec_to_R

from test_mapping import small_map  # noqa: E402  (the session's map, built once)


@pytest.fixture(scope="module")
def smap(tmp_path_factory, synthetic_small):
    return small_map(tmp_path_factory, synthetic_small)


@pytest.fixture(scope="module")
def localizer(smap):
    bundle = MapBundle.load(smap.path)
    loc = Localizer(bundle, smap.method, LocalizerConfig(retrieval_k=5, prior_k=5))
    yield loc
    bundle.close()


@pytest.fixture(scope="module")
def query(smap, localizer):
    """One test frame with its extracted features (extracted once, reused by several tests)."""
    im = smap.test[3]
    img = im.load_image()
    return im, img, localizer.extract(img)


def _rot_err_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


# ------------------------------------------------------------------------------------------ end to end

def test_cli_localize_test_trajectory(smap, synthetic_cache, tmp_path, monkeypatch, capsys):
    """Map = mapping trajectory (seq-01), queries = the test trajectory (seq-02), through the CLI.

    Bounds: the synthetic scene has exact poses and intrinsics (640×480, f = 525 px), so one pixel
    at 3 m is ~6 mm; PnP over hundreds of inliers averages keypoint noise down, and triangulated
    points from exact poses are accurate to well under a pixel, so a median well under 5 cm / 2° is
    expected (observed: a few mm / < 0.1°). ≥ 90 % localized: every test frame sees mapped surfaces.
    """
    from semcond_core.cli import main
    from semcond_core.results_io import read_results

    monkeypatch.setenv("SEMCOND_CACHE", str(synthetic_cache))
    results = tmp_path / "results.txt"
    rc = main(["localize", str(smap.path), "synthetic:small", "--frames", "test", "--results", str(results),
               "--retrieval-k", "5", "--device", "cpu"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "localized" in out and "median translation" in out
    est = read_results(results)
    gt = {im.name: im.cam_from_world for im in smap.test}
    assert set(est) <= set(gt)
    m = evaluate_localization(est, gt)
    assert m.localized_fraction >= 0.9, m.format_table()
    assert m.median_translation_m <= 0.05 and m.median_rotation_deg <= 2.0, m.format_table()


def test_cli_localize_folder_without_calibration_uses_the_maps_camera(smap, tmp_path, capsys):
    """Query photos with no intrinsics.txt and no EXIF get the map's camera of their size (as the node does
    without CameraInfo), not the guess f = 1.2·max(W, H) = 768 px, which puts them off (the truth: 525 px)."""
    import cv2

    from semcond_core.cli import main
    from semcond_core.results_io import read_results

    folder = tmp_path / "photos"
    folder.mkdir()
    test = smap.test[:3]
    for im in test:
        assert cv2.imwrite(str(folder / f"{im.name.replace('/', '_')}.png"), im.load_image())
    results = tmp_path / "results.txt"
    assert main(["localize", str(smap.path), f"folder:{folder}", "--results", str(results), "--retrieval-k", "5",
                 "--device", "cpu"]) == 0
    est = read_results(results)
    assert len(est) == len(test)
    for im in test:
        pose = est[f"{im.name.replace('/', '_')}.png"]
        assert np.linalg.norm(pose.center - im.cam_from_world.center) < 0.05
        assert _rot_err_deg(pose.R @ im.cam_from_world.R.T) < 2.0


def test_map_camera_replaces_only_the_no_information_guess():
    from dataclasses import replace

    from semcond_core.camera_priors import SOURCE_DEFAULT, CameraPrior, default_camera
    from semcond_core.datasets.base import PosedImage
    from semcond_core.localization import map_camera_for_guess

    guess = default_camera(640, 480)
    mapcam = default_camera(640, 480, focal=500.0)
    other = default_camera(1280, 960, focal=1000.0)
    im = PosedImage("a.png", guess, None, None, camera_prior=CameraPrior(guess, SOURCE_DEFAULT, False))
    assert map_camera_for_guess(im, [other, mapcam, mapcam]).camera == mapcam      # one camera of its size
    assert map_camera_for_guess(im, [other]).camera == guess                       # none of its size
    twin = default_camera(640, 480, focal=510.0)
    assert map_camera_for_guess(im, [mapcam, twin]).camera == guess                # several: not guessed which
    exif = replace(im, camera_prior=CameraPrior(guess, "exif", True))
    assert map_camera_for_guess(exif, [mapcam]).camera == guess                    # EXIF-informed: kept
    calibrated = replace(im, camera_prior=None)
    assert map_camera_for_guess(calibrated, [mapcam]).camera == guess              # calibrated: kept


def test_queries_that_keep_the_guess_get_one_warning(caplog):
    """`semcond localize`'s log: queries that keep 1.2·max(W, H) (the map has none or several cameras of their size)
    are one warning naming how many and what to do; before, nothing was said and many were refused
    (camera_mismatch) without a hint. Calibrated, EXIF-informed or map-camera queries are not counted."""
    import logging
    from dataclasses import replace

    from semcond_core.camera_priors import SOURCE_DEFAULT, CameraPrior, default_camera
    from semcond_core.datasets.base import PosedImage
    from semcond_core.localization import map_camera_for_guess, report_camera_guesses

    def guessed(name, w, h):
        cam = default_camera(w, h)
        return PosedImage(name, cam, None, None, camera_prior=CameraPrior(cam, SOURCE_DEFAULT, False))

    small, big = default_camera(640, 480, focal=500.0), default_camera(1280, 960, focal=1000.0)
    big_twin = default_camera(1280, 960, focal=1010.0)
    before = [guessed("a.jpg", 640, 480), guessed("b.jpg", 1280, 960), guessed("c.jpg", 1024, 768),
              guessed("d.jpg", 1024, 768), replace(guessed("e.jpg", 1024, 768), camera_prior=None)]
    for cams, n, why in (([small, big], 2, "no camera of"), ([small, big, big_twin], 3, "no camera or several cameras"),
                         ([small, big, default_camera(1024, 768, focal=800.0)], 0, "")):
        after = [map_camera_for_guess(im, cams) for im in before]
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="semcond_core.localization"):
            assert report_camera_guesses(before, after, cams) == n
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == (1 if n else 0), warnings
        if n:
            assert warnings[0].startswith(f"{n} of 5 query images") and why in warnings[0], warnings[0]
            assert "camera_mismatch" in warnings[0] and "intrinsics.txt" in warnings[0]


def test_localize_result_fields(smap, localizer, query):
    im, img, feats = query
    res = localizer.localize(img, im.camera)
    assert res.success and res.reason == ""
    dt = np.linalg.norm(res.pose.center - im.cam_from_world.center)
    assert dt < 0.05 and _rot_err_deg(res.pose.R @ im.cam_from_world.R.T) < 2.0
    assert res.num_inliers >= 30 and res.num_matches >= res.num_inliers
    assert len(res.retrieved) == 5 and set(res.retrieved) <= set(smap.train.names)
    assert set(res.timings_ms) >= {"extract", "retrieval", "matching", "pnp", "total"}
    assert res.timings_ms["total"] >= res.timings_ms["matching"] + res.timings_ms["pnp"]
    # covariance: ROS order of world_from_camera, symmetric positive definite, and the actual error
    # is within a few standard deviations (not a constant: it scales with the residuals)
    C = res.covariance
    assert C.shape == (6, 6) and np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    sd_pos = np.sqrt(np.trace(C[:3, :3]))
    assert sd_pos < 0.05
    assert dt < 10 * sd_pos + 1e-3
    # features path gives the same pose (RANSAC is seeded)
    res2 = localizer.localize_features(feats, im.camera)
    np.testing.assert_allclose(res2.pose.matrix, res.pose.matrix, atol=1e-9)


def test_non_finite_covariance_is_a_failure_not_a_pose(localizer, query, monkeypatch):
    """Degenerate geometry gives no finite covariance: the pose is refused, no certainty is made up
    (the node then publishes nothing; ``conversions.pose_with_covariance_msg`` refuses one too)."""
    im, _, feats = query
    assert localizer.localize_features(feats, im.camera).success
    real = localizer._covariance
    monkeypatch.setattr(localizer, "_covariance", lambda *a, **k: real(*a, **k) * np.nan)
    res = localizer.localize_features(feats, im.camera)
    assert not res.success and res.pose is None and res.covariance is None
    assert res.reason.startswith("degenerate") and "not finite" in res.reason
    from semcond_core.verification import REFUSAL_KINDS
    assert "degenerate" in REFUSAL_KINDS     # the node counts it per kind (refused_degenerate), as every refusal


def test_a_camera_with_the_wrong_focal_length_is_refused_not_published(localizer, query):
    """A CameraInfo 15 % off in focal length still gives PnP hundreds of inliers and a pose ~0.3 m off with a
    millimetre covariance; the camera-fit check (semcond_core.focal_check) refuses it and names the fit."""
    from semcond_core.focal_check import with_focal_scale

    im, _, feats = query
    assert localizer.localize_features(feats, im.camera).success
    for scale in (0.85, 1.15):
        res = localizer.localize_features(feats, with_focal_scale(im.camera, scale))
        assert not res.success and res.pose is None, (scale, res.reason)
        assert res.reason.startswith("camera_mismatch") and "the inliers put the focal length at 5" in res.reason


def _nees(res, truth: Pose) -> float:
    e = res.pose.center - truth.center
    return float(e @ np.linalg.solve(res.covariance[:3, :3], e))


def test_a_focal_length_slightly_off_is_published_with_a_covariance_that_covers_it(smap, localizer, query):
    """A CameraInfo 4 % off in focal length passes the camera-fit check (< 8 %) and moves the pose by centimetres;
    the covariance that assumes the focal length exact claims far less (NEES in the hundreds). The published one
    adds what the focal length's own uncertainty moves (focal_check.focal_uncertainty): the error lies within 3σ."""
    from semcond_core.focal_check import FocalCheckConfig, with_focal_scale
    from semcond_core.verification import VerificationConfig

    im, _, feats = query
    exact = Localizer(localizer.bundle, smap.method, LocalizerConfig(
        retrieval_k=5, prior_k=5, verification=VerificationConfig(focal=FocalCheckConfig(prior_sigma=None))))
    right = localizer.localize_features(feats, im.camera)
    assert right.success and _nees(right, im.cam_from_world) <= 14.16
    assert np.sqrt(np.trace(right.covariance[:3, :3])) < 0.05     # a right camera keeps a tight covariance
    for scale in (0.96, 1.04):
        cam = with_focal_scale(im.camera, scale)
        res, before = localizer.localize_features(feats, cam), exact.localize_features(feats, cam)
        assert res.success and before.success, (scale, res.reason, before.reason)
        np.testing.assert_allclose(res.pose.matrix, before.pose.matrix, atol=1e-12)   # the same pose …
        assert np.linalg.norm(res.pose.center - im.cam_from_world.center) > 0.03
        assert _nees(before, im.cam_from_world) > 14.16, scale      # … its focal-exact covariance does not cover
        assert _nees(res, im.cam_from_world) <= 14.16, scale        # … the published one does


def test_correspondences_one_per_query_keypoint(smap, localizer, query):
    from semcond_core.correspondence import CorrespondenceMatcher

    _, _, feats = query
    cand = retrieve(feats.global_descriptor, localizer.bundle.global_descriptors, 5)
    q, pids, scores = CorrespondenceMatcher(localizer.bundle, localizer.method, "per_image")(feats, cand)
    assert len(q) > 100
    assert len(np.unique(q)) == len(q) and np.all(pids >= 0)
    # each kept 3D point is the best-scoring one among all matches of that query keypoint
    best: dict[int, float] = {}
    for j, m in zip(cand, localizer.method.match_many(feats, [localizer.bundle.features(int(j)) for j in cand])):
        ok = localizer.bundle.point3D_ids(int(j))[m.idx1] >= 0
        for a, s in zip(m.idx0[ok], m.scores[ok]):
            best[int(a)] = max(best.get(int(a), -np.inf), float(s))
    assert set(best) == set(q.tolist())
    np.testing.assert_allclose(scores, [best[int(a)] for a in q], rtol=1e-6)


def test_blank_image_not_localized(smap, localizer):
    res = localizer.localize(np.full((480, 640, 3), 127, np.uint8), smap.test[0].camera)
    assert not res.success and res.pose is None and res.covariance is None
    assert res.reason
    assert "total" in res.timings_ms


def test_prior_localization_and_fallback(smap, localizer, query):
    im, _, feats = query
    gt = im.cam_from_world
    # a prior 20 cm off: matched against the prior's neighbourhood
    near_prior = Pose(gt.R, gt.t + np.array([0.2, 0.0, 0.0]))
    res = localizer.localize_features(feats, im.camera, prior=near_prior)
    assert res.success and res.reason == ""
    assert np.linalg.norm(res.pose.center - gt.center) < 0.05
    expect = {smap.train.names[int(i)] for i in prior_candidates(localizer.bundle, near_prior, 5)}
    assert set(res.retrieved) == expect
    # a prior looking the opposite way: its neighbourhood does not see the query's view
    flip = Pose(rotvec_to_R(np.array([0.0, math.pi, 0.0])) @ gt.R, np.zeros(3))
    wrong_prior = Pose(flip.R, -flip.R @ gt.center)
    strict = Localizer(localizer.bundle, localizer.method,
                       LocalizerConfig(retrieval_k=5, prior_k=5, fallback_to_retrieval=False))
    res = strict.localize_features(feats, im.camera, prior=wrong_prior)
    assert not res.success and res.pose is None
    res = localizer.localize_features(feats, im.camera, prior=wrong_prior)   # falls back to retrieval
    assert res.success and "prior failed" in res.reason
    assert np.linalg.norm(res.pose.center - gt.center) < 0.05


def test_camera_errors(smap, localizer, query):
    im, img, feats = query
    with pytest.raises(InputError, match="camera is 320x240 but the image is 640x480"):
        localizer.localize(img, im.camera.scaled(0.5))
    with pytest.raises(InputError, match="Camera"):
        localizer.localize_features(feats, im.camera.K)
    with pytest.raises(InputError, match="uint8"):
        localizer.extract(img.astype(np.float32))


def test_identity_mismatch_refused(smap, localizer):
    from semcond_core.methods import build_method

    other = build_method("xfeat-mnn", max_keypoints=512, device="cpu")
    with pytest.raises(MapError, match="method: map='conditioned' vs method='xfeat-mnn'"):
        Localizer(localizer.bundle, other)
    with pytest.raises(MapError, match="xfeat-mnn"):
        MapBundle.load(smap.path, expected_identity=other.identity())


def test_from_map_builds_the_maps_method(smap):
    loc = Localizer.from_map(smap.path, LocalizerConfig(max_keypoints=512, device="cpu"))
    try:
        assert loc.method.name == "conditioned"
        assert loc.method.max_keypoints == 512          # query-side keypoint count may differ
        assert loc.bundle.identity == smap.method.identity()
    finally:
        loc.bundle.close()


def test_map_whose_checkpoint_moved_says_put_it_back(smap, tmp_path):
    """A map records the reasoning checkpoint it was built with by path. Moved (or the map copied to a robot
    without it), localize / bag eval / the node said 'pass an existing file to --checkpoint, or --no-reasoning':
    flags none of them has. Now the line names the map, the path and what to do."""
    import shutil
    from dataclasses import replace
    from pathlib import Path

    from semcond_core.errors import CheckpointError
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    ckpt = tmp_path / "reasoning.pt"
    shutil.copy(Path(__file__).resolve().parents[1] / "checkpoints" / "xfeat_efficientnet_lite0_v2_cpu_l2_step200.pt",
                ckpt)
    settings = MethodSettings(name="conditioned", max_keypoints=256, checkpoint=str(ckpt), reasoning=True)
    ds = replace(smap.train, images=smap.train.images[:4])
    build_map(ds, tmp_path / "map", settings.build(device="cpu"), MapBuildConfig(settings=settings, progress=False))
    ckpt.rename(tmp_path / "elsewhere.pt")
    with pytest.raises(CheckpointError) as err:
        Localizer.from_map(tmp_path / "map", LocalizerConfig(device="cpu"))
    msg = str(err.value)
    assert f"was built with --checkpoint {ckpt}, which is not there any more" in msg and "put the file back" in msg
    assert "--no-reasoning" not in msg
    (tmp_path / "elsewhere.pt").rename(ckpt)
    loc = Localizer.from_map(tmp_path / "map", LocalizerConfig(device="cpu"))
    try:
        assert loc.method.identity() == loc.bundle.identity
    finally:
        loc.bundle.close()


# ------------------------------------------------------------------------------------------ retrieval

def test_retrieve():
    db = np.array([[1, 0, 0], [0.9, 0.1, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    np.testing.assert_array_equal(retrieve(np.array([1, 0.05, 0]), db, 2), [0, 1])
    np.testing.assert_array_equal(retrieve(np.array([1, 0.05, 0]), db, 2, exclude=[0]), [1, 2])
    assert len(retrieve(np.array([1, 0, 0]), db, 10)) == 4
    with pytest.raises(InputError, match="does not match"):
        retrieve(np.ones(5), db, 1)


def test_nearest_by_pose(smap, localizer):
    b = localizer.bundle
    i = 7
    near = nearest_by_pose(b, b.poses[i], 3)
    assert near[0] == i
    d = np.linalg.norm(b.centers[near] - b.centers[i], axis=1)
    assert np.all(np.diff(d) >= 0)
    cand = prior_candidates(b, b.poses[i], 6)
    assert len(cand) == len(set(cand.tolist())) == 6 and cand[0] == i


# ------------------------------------------------------------------------------------------ PnP / covariance

def _pnp_problem(seed=0, n=150, camera=None):
    rng = np.random.default_rng(seed)
    cam = camera or Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))
    Xc = rng.uniform([-2, -1.5, 2], [2, 1.5, 5], (n, 3))
    gt = Pose(rotvec_to_R(np.array([0.1, -0.3, 0.2])), np.array([0.2, 0.1, -0.4]))
    return cam, gt, gt.inverse().transform(Xc), cam.project(Xc), rng


def test_covariance_matches_monte_carlo():
    """Over repeated 1 px noise draws, the predicted standard deviations (ROS order, map frame)
    match the empirical spread of pycolmap's estimates."""
    import cv2
    import pycolmap

    cam, gt, Xw, uv, rng = _pnp_problem()
    pc = camera_to_pycolmap(cam)
    errs, sds = [], []
    for _ in range(150):
        obs = uv + rng.normal(0, 1.0, uv.shape)
        ret = pycolmap.estimate_and_refine_absolute_pose(obs + 0.5, Xw, pc)
        p = pose_from_rigid3d(ret["cam_from_world"])
        dtheta = cv2.Rodrigues(p.R.T @ gt.R)[0].ravel()          # R_wc,est = Exp(δθ) R_wc,gt
        errs.append(np.r_[p.center - gt.center, dtheta])
        sds.append(np.sqrt(np.diag(pose_covariance(p, obs, Xw, cam))))
    emp = np.std(np.array(errs), axis=0)
    pred = np.mean(sds, axis=0)
    np.testing.assert_allclose(pred, emp, rtol=0.25)


def test_pycolmap_covariance_conversion():
    """pycolmap's refinement covariance, converted to the ROS parametrisation, equals the
    least-squares σ²(JᵀJ)⁻¹ where the robust loss is inactive (tiny noise) — this pins down the
    quaternion-tangent factor 2 and the frame change."""
    import pycolmap

    cam, gt, Xw, uv, rng = _pnp_problem(seed=2)
    obs = uv + rng.normal(0, 0.01, uv.shape)
    ret = pycolmap.estimate_and_refine_absolute_pose(obs + 0.5, Xw, camera_to_pycolmap(cam), return_covariance=True)
    p = pose_from_rigid3d(ret["cam_from_world"])
    s2 = residual_variance(p, obs, Xw, cam)
    ours = pose_covariance(p, obs, Xw, cam, loss_scale=None)
    theirs = colmap_covariance_to_ros(ret["covariance"], p) * s2
    np.testing.assert_allclose(theirs, ours, rtol=0.02, atol=1e-3 * np.abs(ours).max())


def test_pnp_with_opencv_distortion():
    """A distorted camera goes to pycolmap as OPENCV with the +0.5 shift: the pose comes back exact."""
    import pycolmap

    cam = Camera("OPENCV", 640, 480, (500.0, 505.0, 318.0, 242.0, -0.2, 0.05, 0.001, -0.0005))
    _, gt, Xw, uv, _ = _pnp_problem(seed=4, camera=cam)
    ret = pycolmap.estimate_and_refine_absolute_pose(uv + 0.5, Xw, camera_to_pycolmap(cam))
    p = pose_from_rigid3d(ret["cam_from_world"])
    assert ret["num_inliers"] == len(uv)
    assert np.linalg.norm(p.center - gt.center) < 1e-6 and _rot_err_deg(p.R @ gt.R.T) < 1e-5


def test_map_parallax_is_the_tracks_own(smap, localizer):
    """``MapBundle.parallax_deg`` against the brute-force largest angle between the observing cameras' rays of
    every point of the session's map; NaN for an unknown id."""
    b = localizer.bundle
    rec = b.reconstruction
    ids = np.array(sorted(rec.points3D.keys()), np.int64)
    got = b.parallax_deg(np.r_[ids, -1, ids.max() + 1])
    assert np.isnan(got[-2:]).all()
    exact = []
    for pid in ids:
        pt = rec.points3D[int(pid)]
        c = np.array([rec.images[el.image_id].projection_center() for el in pt.track.elements]) - pt.xyz
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        exact.append(math.degrees(math.acos(np.clip((c @ c.T).min(), -1, 1))))
    exact = np.array(exact)
    assert got[:-2] == pytest.approx(exact, abs=1e-6)
    assert np.median(exact) > 5.0      # the synthetic room is mapped from many viewpoints


def test_the_parallax_bound_is_applied_to_the_published_pose(localizer, query):
    """The wiring, through the localizer on the real map (whose points are well triangulated): with the bound above
    this map's parallax the query is refused as ``low_parallax``, with the default bound it is published. (Real
    low-parallax poses, on statue-of-liberty: README, "Parallax of the inliers' map points".)"""
    from dataclasses import replace

    from semcond_core.verification import VerificationConfig

    im, _, feats = query
    assert localizer.localize_features(feats, im.camera).success
    strict = Localizer(localizer.bundle, localizer.method,
                       replace(localizer.config, verification=VerificationConfig(min_parallax_deg=90.0)))
    res = strict.localize_features(feats, im.camera)
    assert not res.success and res.pose is None and res.reason.startswith("low_parallax"), res.reason


def test_the_maps_consistency_floor_is_added_to_the_published_covariance(localizer, query):
    """The wiring: a known floor (``MapBundle.consistency`` for a config of this test's own) is added to the published
    covariance at the pose, with the inliers' median depth; the pose is the same as without it. (What the floor is on
    real maps — nerf-bird's, 0.245° in rotation — README, "The map's own consistency".)"""
    from dataclasses import replace

    from semcond_core.map_consistency import ConsistencyConfig, MapConsistency
    from semcond_core.verification import VerificationConfig

    im, _, feats = query
    cfg = ConsistencyConfig(images=7)
    known = MapConsistency(("x",), np.zeros((1, 6)), np.ones(1, bool), np.diag([1e-4, 4e-4, 9e-4, 1e-6, 4e-6, 9e-6]))
    localizer.bundle._consistency[cfg] = known
    on, off = (Localizer(localizer.bundle, localizer.method,
                         replace(localizer.config, verification=VerificationConfig(consistency=c))) for c in (cfg, None))
    a, b = on.localize_features(feats, im.camera), off.localize_features(feats, im.camera)
    assert a.success and b.success
    np.testing.assert_allclose(a.pose.matrix, b.pose.matrix, atol=1e-12)
    diff = a.covariance - b.covariance
    depth = math.sqrt(np.trace(diff[:3, :3]) / np.trace(known.covariance(a.pose, 1.0)[:3, :3]))
    assert 0.5 < depth < 15.0                      # the synthetic room's depths
    np.testing.assert_allclose(diff, known.covariance(a.pose, depth), atol=1e-12)


def test_the_default_floor_is_the_maps_own_and_keeps_a_right_pose_covered(localizer, query):
    """``MapBundle.consistency`` is the map's own check (:func:`~semcond_core.map_consistency.leave_one_out` on its
    reconstruction), computed once per config; with the default one, the published pose of a right camera stays
    within 3σ. (This map has no image the default config can check, so its floor is zero; a looser config checks
    some of its images, which shows the bundle's check is the map's own and not an empty one.)"""
    from semcond_core.map_consistency import ConsistencyConfig, leave_one_out

    b = localizer.bundle
    mc = b.consistency()
    assert b.consistency(ConsistencyConfig()) is mc
    assert mc.names == () and np.all(mc.floor == 0)
    loose = ConsistencyConfig(min_points=20, min_track=3)
    some = b.consistency(loose)
    assert b.consistency(loose) is some and len(some.names) >= loose.min_images and np.trace(some.floor) > 0
    again = leave_one_out(b.reconstruction, b.image_ids, b._point_ids, b._point_xyz, loose)
    assert again.names == some.names
    np.testing.assert_allclose(again.floor, some.floor, atol=1e-15)
    im, _, feats = query
    res = localizer.localize_features(feats, im.camera)
    assert res.success and _nees(res, im.cam_from_world) <= 14.16
