"""The distinct-points source of the verification's second pass (semcond_core.distinct_hypothesis), by hand: only
twin-free map points are matched, one-to-one (mutual best), at the configured similarity; the real pipeline's
cases are in test_verification.py (repeated-track frame 72)."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.distinct_hypothesis import DISTINCT_IMAGE, DistinctSourceConfig, distinct_matches
from semcond_core.guided import GuidedConfig, MapPoints
from semcond_core.types import Features


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _scene(rng: np.random.Generator, n_unique: int = 8):
    """``n_unique`` twin-free points, then two look-alike pairs 1 m apart (each point's nearest observation at
    1 m: twins beyond 0.1 m); the query holds every point's descriptor once, point 0's twice (a non-mutual extra),
    and a keypoint like nothing in the map."""
    dt = _unit(rng.normal(size=(n_unique + 2, 64)))
    ds = _unit(rng.normal(size=(n_unique + 2, 32)))
    dt = np.vstack([dt, dt[n_unique:]])             # rows n_unique.. and n_unique+2.. are look-alike pairs
    ds = np.vstack([ds, ds[n_unique:]])
    n = len(dt)
    xyz = np.c_[np.arange(n, dtype=np.float64), np.zeros(n), np.full(n, 3.0)]
    obs_dir = np.tile([0.0, 0.0, -1.0], (n, 1))
    points = MapPoints(xyz, dt, ds, np.arange(n), obs_dir, np.ones(n), ids=np.arange(n) + 100)
    q_rows = list(range(n)) + [0]
    odd = _unit(rng.normal(size=(1, 64))), _unit(rng.normal(size=(1, 32)))
    qt, qs = np.vstack([dt[q_rows], odd[0]]), np.vstack([ds[q_rows], odd[1]])
    kp = np.c_[np.arange(len(qt), dtype=np.float32), np.zeros(len(qt), np.float32)]
    feats = Features(kp, np.ones(len(qt), np.float32), qt, qs, (640, 480))
    return points, feats, n_unique


@pytest.mark.parametrize("seed", range(3))
def test_only_twin_free_points_match_one_to_one(seed):
    points, feats, n_unique = _scene(np.random.default_rng(seed))
    g = GuidedConfig()
    assert distinct_matches(points, feats, g, DistinctSourceConfig(min_matches=4)) is None   # twins not indexed yet
    twins = points.twins(g.min_similarity, g.twin_separation)
    assert not twins[:n_unique].any() and twins[n_unique:].all()
    m = distinct_matches(points, feats, g, DistinctSourceConfig(min_matches=4))
    assert m is not None and m.image == DISTINCT_IMAGE
    assert sorted(m.pids.tolist()) == [100 + i for i in range(n_unique)]    # every twin-free point, no twin
    assert len(np.unique(m.q)) == len(m.q) == n_unique                        # one keypoint each
    assert set(m.q.tolist()) <= set(range(n_unique)) | {len(feats) - 2}       # point 0 by one of its two keypoints
    assert np.all(m.scores >= 0.8)


def test_too_few_matches_or_disabled_gives_none():
    points, feats, n_unique = _scene(np.random.default_rng(7), n_unique=5)
    g = GuidedConfig()
    points.twins(g.min_similarity, g.twin_separation)
    assert distinct_matches(points, feats, g, DistinctSourceConfig(min_matches=5)) is not None
    assert distinct_matches(points, feats, g, DistinctSourceConfig(min_matches=6)) is None
    assert distinct_matches(points, feats, g, DistinctSourceConfig(enabled=False, min_matches=4)) is None
    assert distinct_matches(points, feats, g, DistinctSourceConfig(min_matches=4, block_points=2)).pids.tolist() == \
        distinct_matches(points, feats, g, DistinctSourceConfig(min_matches=4)).pids.tolist()


def test_config_is_validated():
    for bad in ({"min_similarity": 1.5}, {"min_matches": 3}, {"block_points": 0}):
        with pytest.raises(ValueError):
            DistinctSourceConfig(**bad)
