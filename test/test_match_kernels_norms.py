"""The small route's norm bounds in one parallel region and its one-segment screen (issue #12, session 9):
every row of all four operands bounded as the serial pass does, in every chunk count; the screen equal to its
definition with ties; thin 256+256 pairs with planted near-ties, exact ties and duplicate rows identical to
the reference with one and two threads."""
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


def test_one_segment_screen_equals_its_definition():
    """The screen's one-segment branch (the small route): per row the arg-max when it is the only entry within
    the window (else -1), per column the best, second best (ties: equal) and first row of the best."""
    rng = np.random.default_rng(3)
    n0, n1 = 67, 1003
    gt = rng.standard_normal((n0, n1)).astype(np.float32)
    gs = rng.standard_normal((n0, n1)).astype(np.float32)
    top = int(np.argmax(gt[5] * gs[5]))
    far = 0 if top > n1 // 2 else n1 - 1
    gt[5, far], gs[5, far] = gt[5, top], gs[5, top]               # the row maximum tied far apart
    gt[9] = np.nextafter(gt[8], np.float32(9))                     # near-ties of whole rows: column ties
    gs[9] = gs[8]
    gt[40], gs[40] = gt[39], gs[39]                                # exact duplicate rows
    gt[20, 0] = gs[20, 0] = 10                                    # maxima at the segment's ends
    gt[21, n1 - 1] = gs[21, n1 - 1] = 10
    win = np.abs(rng.standard_normal(n0)).astype(np.float32) * 0.05
    win[5] = 0
    v = gt * gs
    m = v.max(1)
    alone = (v >= (m - win)[:, None]).sum(1) == 1
    want_rows = np.where(alone, v.argmax(1), -1)
    srt = np.sort(v, axis=0)
    row_arg = np.empty((n0, 1), np.int64)
    c1, c2 = np.full(n1, -np.inf, np.float32), np.full(n1, -np.inf, np.float32)
    ca = np.full(n1, -1, np.int32)
    mk.kernels()["screen"](gt, gs, True, 0, np.array([0, n1], np.int64), win, row_arg, c1, c2, ca)
    np.testing.assert_array_equal(row_arg[:, 0], want_rows)
    assert row_arg[5, 0] == -1 and (want_rows >= 0).sum() > n0 // 2
    np.testing.assert_array_equal(c1, srt[-1])
    np.testing.assert_array_equal(c2, srt[-2])
    np.testing.assert_array_equal(ca, v.argmax(0))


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
    two = min(2, mk.max_threads()) if n0 * n1 >= mm.SMALL_PARALLEL_MIN_ENTRIES else 1
    assert chunks == [1, two]                                   # one torch thread: serial
