"""The small route's norm bounds in one parallel region (issue #12, session 9) and the thread rule of the
norm-heavy thin shapes: every row of all four operands bounded as the serial pass does, in every chunk count,
and thin 256+256 pairs with planted near-ties, exact ties and duplicate rows identical to the reference with
one and two threads."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from semcond_core import match_kernels as mk
from semcond_core import matching as mm
from semcond_core.matching import mnn_match, mnn_reference
from test_match_kernels import near_ties

pytestmark = pytest.mark.skipif(not mk.available(), reason="numba is not installed")


@pytest.mark.parametrize("P", [1, 2, 3, 5])
@pytest.mark.parametrize("two", [True, False])
def test_norms_in_one_region_bound_every_row_like_the_serial_pass(P, two):
    rng = np.random.default_rng(P + 10 * two)
    at, bt = (rng.standard_normal((n, 40)).astype(np.float32) for n in (7, 1001))
    as_, bs = (rng.standard_normal((n, 24)).astype(np.float32) * 3 for n in (7, 1001))
    k = mk.kernels()
    na, nb, sa, sb = k["norms_sides_par"](at, bt, as_, bs, 1.5, 2.5, two, P)
    for got, X, f in ((na, at, 1.5), (nb, bt, 1.5)) + (((sa, as_, 2.5), (sb, bs, 2.5)) if two else ()):
        want = k["norm_bounds"](X, f)
        np.testing.assert_allclose(got, want, rtol=1e-13)       # every row written (np.empty otherwise)
        exact = np.sqrt((X.astype(np.float64) ** 2).sum(1)) * f
        np.testing.assert_allclose(got, exact, rtol=1e-13)
    if not two:
        assert sa.shape == (0,) and sb.shape == (0,)


def test_norm_heavy_thin_shapes_take_two_threads(monkeypatch):
    monkeypatch.setattr(mk, "passive_wait", lambda: True)
    two = min(2, mk.max_threads())
    assert mm._screen_chunks(128, 4096, 2, 512) == two          # 256+256: the norm passes pay on 2 threads
    assert mm._screen_chunks(128, 4096, 2, 216) == 1            # 64+152: serial
    assert mm._screen_chunks(768, 768, 2, 512) == 1             # too few norm multiply-adds
    assert mm._screen_chunks(64, 4096, 2, 4096) == 1            # too few entries
    assert mm._screen_chunks(128, 4096, 1, 512) == 1            # the caller asked for one thread
    monkeypatch.setattr(mk, "passive_wait", lambda: False)
    assert mm._screen_chunks(128, 4096, 2, 512) == 1            # spinning OpenMP threads: serial


def _thin(rng, n0: int, n1: int) -> list[np.ndarray]:
    """256+256 near ties (twins one ulp apart, exact twins), duplicate rows of image 0 (column ties), and a
    row maximum tied across the two chunks' column halves / row halves."""
    t0, t1, s0, s1 = near_ties(rng, n0, n1, dt=256, ds=256)
    k = n0 // 4
    t0[:k], s0[:k] = t0[k:2 * k], s0[k:2 * k]
    t0[n0 // 2], s0[n0 // 2] = t0[n0 // 2 - 1], s0[n0 // 2 - 1]            # duplicates across the row split
    t1[n1 - 1], s1[n1 - 1] = t1[3], s1[3]                                   # a column tie across the halves
    return [np.ascontiguousarray(x) for x in (t0, t1, s0, s1)]


@pytest.mark.parametrize("n0,n1", [(128, 4096), (4096, 128), (256, 4096)])
def test_thin_256_dims_one_and_two_threads_identical_to_reference(monkeypatch, n0, n1):
    rng = np.random.default_rng(n0 + n1)
    x = _thin(rng, n0, n1)
    ref = mnn_reference(*x)
    assert len(ref) > 10
    monkeypatch.setattr(mk, "passive_wait", lambda: True)
    chunks = []
    real = mm._screen_chunks
    monkeypatch.setattr(mm, "_screen_chunks", lambda *a: chunks.append(real(*a)) or chunks[-1])
    cur = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            got = mnn_match(*x)
            np.testing.assert_array_equal(got.idx0, ref.idx0)
            np.testing.assert_array_equal(got.idx1, ref.idx1)
            np.testing.assert_array_equal(got.scores, ref.scores)
    finally:
        torch.set_num_threads(cur)
    assert chunks[0] == 1 and chunks[1] == min(2, mk.max_threads())
