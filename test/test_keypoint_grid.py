"""The keypoint grid of the whole-map score: the compiled pair search lists exactly the numpy search's pairs."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.guided import pairs_within
from semcond_core.keypoint_grid import KeypointGrid, compiled


def _as_set(a: np.ndarray, b: np.ndarray) -> set[tuple[int, int]]:
    return set(zip(a.tolist(), b.tolist()))


def _brute(uv: np.ndarray, kps: np.ndarray, radius: float) -> set[tuple[int, int]]:
    d2 = ((uv[:, None, :] - kps[None, :, :]) ** 2).sum(-1)
    i, j = np.nonzero(d2 <= radius ** 2)
    return _as_set(i, j)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("radius", [4.0, 6.5])
def test_unordered_pairs_are_the_ordered_pairs(seed, radius):
    rng = np.random.default_rng(seed)
    kps = rng.uniform(0, 640, (2048, 2))
    uv = np.concatenate([rng.uniform(-20, 660, (3000, 2)),              # some outside every cell
                         kps[:200] + rng.normal(0, radius / 2, (200, 2))])  # many close pairs
    grid = KeypointGrid(kps, radius)
    a, b = grid.pairs(uv)
    ua, ub = grid.pairs_unordered(uv)
    assert len(a) == len(ua) and _as_set(a, b) == _as_set(ua, ub) == _brute(uv, kps, radius)
    assert len(a) > 200
    ra, rb = pairs_within(uv, kps, radius)            # the prior source's ordered search is unchanged
    assert np.array_equal(ra, a) and np.array_equal(rb, b)


def test_pairs_exactly_at_the_radius_count_and_just_beyond_do_not():
    kps = np.array([[10.0, 10.0], [100.0, 50.0], [300.0, 300.0]])
    r = 4.0
    uv = np.array([[14.0, 10.0], [10.0, 6.0], [np.nextafter(14.0, 15.0), 10.0],   # on, on, just beyond
                   [102.0, 53.0], [103.0, 54.0],                                   # inside (13 px²), beyond (25)
                   [300.0, np.nextafter(296.0, 0.0)]])                             # just beyond
    grid = KeypointGrid(kps, r)
    expect = {(0, 0), (1, 0), (3, 1)}
    assert _as_set(*grid.pairs(uv)) == expect
    assert _as_set(*grid.pairs_unordered(uv)) == expect


def test_empty_inputs():
    grid = KeypointGrid(np.zeros((0, 2)), 4.0)
    assert len(grid.pairs_unordered(np.ones((3, 2)))[0]) == 0
    grid = KeypointGrid(np.ones((3, 2)), 4.0)
    assert len(grid.pairs_unordered(np.zeros((0, 2)))[0]) == 0


def test_the_compiled_kernel_is_used_when_numba_is_installed():
    pytest.importorskip("numba")
    assert compiled()
