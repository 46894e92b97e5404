"""Why no group PnP of the verify stage is skipped by its size (issue #11, session 9): a group hypothesis' support
counts *all* candidate correspondences of the query, not the group's own, so a group with very few matches can
propose the pose that decides. Constructed with real pycolmap PnPs through :class:`Verifier`: a 15-match group
(half of ``min_inliers``, 15 % of the winner's support) turns a published wrong pose into a refusal; any rule that
skipped it for its size would publish the wrong pose."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.types import Camera, Pose
from semcond_core.verification import ImageMatches, VerificationConfig, Verifier, merge_best

CAM = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
TRUE = Pose(np.eye(3), np.zeros(3))
WRONG = Pose(np.eye(3), np.array([-1.0, 0.0, 0.0]))     # one "period" (1 m) along the wall


def _visible(pose: Pose, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """n world points in front of ``pose`` and their pixels (well inside the image)."""
    uv = rng.uniform([40, 40], [600, 440], (n, 2))
    z = rng.uniform(4.0, 6.0, n)
    pc = np.c_[(uv[:, 0] - 320.0) / 500.0 * z, (uv[:, 1] - 240.0) / 500.0 * z, z]
    return uv, (pc - pose.t) @ pose.R                     # world = Rᵀ (x_cam − t)


@pytest.fixture(scope="module")
def scene():
    pycolmap = pytest.importorskip("pycolmap")
    from semcond_core.mapbundle import camera_to_pycolmap, pose_from_rigid3d

    rng = np.random.default_rng(7)
    uv_a, xyz_a = _visible(TRUE, 15, rng)       # image 0 (alone): 15 matches of the true place
    uv_b, xyz_b = _visible(WRONG, 100, rng)     # image 1: 100 matches that a place 1 m off explains
    uv_d, xyz_d = _visible(TRUE, 60, rng)       # image 2, covisible with 1: 60 matches of the true place
    keypoints = np.r_[uv_a, uv_b, uv_d]
    xyz = np.r_[xyz_a, xyz_b, xyz_d]
    ids = np.arange(len(xyz))
    groups = [ImageMatches(0, ids[:15], ids[:15], np.ones(15, np.float32)),
              ImageMatches(1, ids[15:115], ids[15:115], np.ones(100, np.float32)),
              ImageMatches(2, ids[115:], ids[115:], np.ones(60, np.float32))]
    shared = {0: {}, 1: {2: 20}, 2: {1: 20}}.get
    cam = camera_to_pycolmap(CAM, 1)

    def solve(p2d, p3d, final):
        opts = pycolmap.AbsolutePoseEstimationOptions()
        opts.ransac.random_seed = 0
        if not final:
            opts.ransac.max_num_trials = 2000
            ret = pycolmap.estimate_absolute_pose(p2d + 0.5, p3d, cam, opts)
        else:
            ret = pycolmap.estimate_and_refine_absolute_pose(p2d + 0.5, p3d, cam, opts,
                                                             pycolmap.AbsolutePoseRefinementOptions())
        return None if ret is None else (pose_from_rigid3d(ret["cam_from_world"]), np.asarray(ret["inlier_mask"]))

    q, p, _ = merge_best(groups)
    merged = solve(keypoints[q].astype(np.float64), xyz[p], True)[0]
    return groups, keypoints, (lambda pids: xyz[np.asarray(pids)]), solve, merged, shared


@pytest.mark.parametrize("threads", [1, 2])
def test_a_small_group_decides_so_it_is_never_skipped(scene, threads):
    from semcond_core.verification import pose_distance

    groups, keypoints, points_xyz, solve, merged, shared = scene
    assert pose_distance(merged, WRONG)[0] < 0.05        # the merged matches' PnP locks onto the wrong place
    verifier = Verifier(VerificationConfig(whole_map=False, threads=threads))
    try:
        verdict = verifier.verify(groups, keypoints, CAM, points_xyz, solve, merged, shared)
        # the 15-match group's pose (the truth) is supported by the other image's 60 true-place matches too
        assert not verdict.accepted and verdict.reason.startswith("ambiguous")
        assert verdict.runner_up_support >= 70 and verdict.winner_support <= 105
        # without that group's PnP (its matches still candidates) the wrong pose is published
        without = verifier.prepare(groups[1:], keypoints, points_xyz, solve, shared)
        skipped = verifier.verify(groups, keypoints, CAM, points_xyz, solve, merged, shared, prepared=without)
        assert skipped.accepted and pose_distance(skipped.pose, WRONG)[0] < 0.05
    finally:
        verifier.pool.close()
