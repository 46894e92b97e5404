"""The parallax of a map point's observing rays (semcond_core.parallax) and the verifier's low_parallax refusal."""
from __future__ import annotations

import math

import numpy as np
import pytest

from semcond_core.parallax import ray_parallax
from semcond_core.types import Camera, Pose, rotvec_to_R
from semcond_core.verification import REFUSAL_KINDS, Verifier, VerificationConfig


def _rays(deg: list[float]) -> np.ndarray:
    """Unit vectors in the x–z plane at these angles from +z."""
    a = np.radians(deg)
    return np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], axis=1)


def _exact(rays: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((rays @ rays.T).min(), -1, 1)))


def test_parallax_of_hand_made_rays():
    """Two rays 10° apart: 10°; the widest pair of several, wherever it is in the list; one ray or none: 0."""
    rays = np.concatenate([_rays([0, 10]), _rays([3, -5, 12, 1]), _rays([7]), np.zeros((0, 3))])
    rows = np.array([0, 0, 1, 1, 1, 1, 2])
    got = ray_parallax(rows, rays, 4)
    assert got == pytest.approx([10.0, 17.0, 0.0, 0.0], abs=1e-5)


def test_parallax_is_the_largest_angle_on_random_tracks():
    """Tracks of 2–40 rays spread around a direction as map cameras are, in small blocks: the largest angle of
    each, against the brute force."""
    rng = np.random.default_rng(3)
    rows, rays, exact = [], [], []
    for p in range(400):
        k = int(rng.integers(2, 41))
        v = rng.normal(size=(k, 3)) * rng.uniform(0.01, 0.5) + [0, 0, 1]
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        rows += [p] * k
        rays.append(v)
        exact.append(_exact(v))
    perm = rng.permutation(len(rows))                  # observations in any order
    got = ray_parallax(np.array(rows)[perm], np.concatenate(rays)[perm], 400, block=500)
    assert got == pytest.approx(np.array(exact), abs=1e-6)


def _views(n: int = 60, seed: int = 0):
    rng = np.random.default_rng(seed)
    cam = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    pose = Pose(rotvec_to_R(np.array([0.02, -0.01, 0.0])), np.array([0.1, 0.0, 0.2]))
    xyz = rng.uniform([-1, -1, 3], [1, 1, 5], size=(n, 3))
    p2d = cam.project(pose.transform(xyz))
    return cam, pose, p2d, xyz


def test_sanity_refuses_a_winner_on_points_seen_from_one_direction():
    """A median parallax below ``min_parallax_deg`` is a ``low_parallax`` refusal that names the median; at or
    above it, or with the check off, or without parallax given, the pose passes on to the camera fit."""
    cam, pose, p2d, xyz = _views()
    v = Verifier(VerificationConfig())
    assert "low_parallax" in REFUSAL_KINDS
    low = np.r_[np.full(35, 3.5), np.full(25, 30.0)]            # most of the inliers: 3.5°
    reason, fit = v.sanity(pose, p2d, xyz, cam, parallax=low)
    assert reason.startswith("low_parallax") and "median 3.5 deg" in reason and "< 5" in reason, reason
    assert fit.shift is None
    for parallax, cfg in ((np.r_[np.full(25, 3.5), np.full(35, 30.0)], VerificationConfig()),
                          (low, VerificationConfig(min_parallax_deg=None)), (None, VerificationConfig())):
        reason, fit = Verifier(cfg).sanity(pose, p2d, xyz, cam, parallax=parallax)
        assert reason == "" and fit.shift is not None
    reason, _ = v.sanity(pose, p2d, xyz, cam, parallax=np.full(60, np.nan))   # no known point: nothing fixes depth
    assert reason.startswith("low_parallax")
    assert v.sanity(pose, p2d, xyz, cam, parallax=np.r_[np.full(30, 4.0), np.full(30, 6.0)])[0] == ""   # median 5.0


def test_a_median_just_below_the_bound_is_not_written_as_the_bound():
    """A median of 4.96° was written "median 5.0 deg …, < 5" (``:.1f`` rounds up), a line that contradicts itself;
    it is rounded down. The line says what the median says, not that each point was seen from one direction."""
    cam, pose, p2d, xyz = _views()
    reason, _ = Verifier(VerificationConfig()).sanity(pose, p2d, xyz, cam, parallax=np.full(60, 4.96))
    assert "median 4.9 deg" in reason and "< 5)" in reason and " each " not in reason, reason
