"""The small route's parallel screen (``match_kernels`` ``screen_par``: row chunks on threads, per-chunk
column statistics folded in row order by ``merge_columns``): identical to the serial ``screen`` entry for
entry — row winners, column best / second best / first row of the best — for 1 to 4 chunks, across sizes
and thin shapes, with exact ties on both sides of a chunk boundary; and the matcher's small route with it
equals the float64 definition (``mnn_reference``) and itself at 1 and 2 torch threads. No timing here."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import semcond_core.match_kernels as mk
import semcond_core.matching as mm
from semcond_core.matching import MatcherConfig, mnn_match, mnn_reference
from test_match_kernels import near_ties

pytestmark = pytest.mark.skipif(not mk.available(), reason="numba is not installed")

# (n0, n1): square, thin both ways, fewer rows than chunks would want, odd sizes
SHAPES = [(1, 7), (3, 50), (37, 41), (64, 1500), (1500, 64), (257, 513), (600, 600)]


def boundary_ties(g: np.ndarray) -> np.ndarray:
    """Copies of rows across every chunk boundary of 2 and 3 chunks (and of row 0 into the last row), so
    that columns have exact ties whose rows lie in different chunks: the lowest row must stay the best."""
    g = g.copy()
    n0 = g.shape[0]
    for P in (2, 3):
        for p in range(1, P):
            b = n0 * p // P
            if 0 < b < n0:
                g[b] = g[b - 1]
    if n0 > 2:
        g[-1] = g[0]
    return g


def planted_ties(rng, n0: int, n1: int) -> tuple[np.ndarray, np.ndarray]:
    """Two continuous (n0, n1) GEMM outputs with exact ties of their product planted: in every even row
    its best entry copied half a row away; in every third column its best entry copied half the rows away
    (into another chunk); rows copied across every chunk boundary (``boundary_ties``)."""
    gt = rng.standard_normal((n0, n1)).astype(np.float32)
    gs = rng.standard_normal((n0, n1)).astype(np.float32)
    if n1 > 1:
        for i in range(0, n0, 2):
            j1 = int(np.argmax(gt[i] * gs[i]))
            j2 = (j1 + n1 // 2) % n1
            gt[i, j2], gs[i, j2] = gt[i, j1], gs[i, j1]
    if n0 > 1:
        for j in range(0, n1, 3):
            i1 = int(np.argmax(gt[:, j] * gs[:, j]))
            i2 = (i1 + n0 // 2) % n0
            gt[i2, j], gs[i2, j] = gt[i1, j], gs[i1, j]
    return boundary_ties(gt), boundary_ties(gs)


def run_screen(gt: np.ndarray, gs: np.ndarray, two: bool, win: np.ndarray, P: int):
    n0, n1 = gt.shape
    seg = np.array([0, n1], np.int64)
    row_arg = np.full((n0, 1), -7, np.int64)
    c1, c2 = np.full(n1, -np.inf, np.float32), np.full(n1, -np.inf, np.float32)
    ca = np.full(n1, -1, np.int32)
    if P == 0:                                                # the serial kernel
        mk.kernels()["screen"](gt, gs, two, 0, seg, win, row_arg, c1, c2, ca)
    else:
        mk.kernels()["screen_par"](gt, gs, two, seg, win, row_arg, c1, c2, ca, P)
    return row_arg, c1, c2, ca


@pytest.mark.parametrize("n0,n1", SHAPES)
@pytest.mark.parametrize("two", [True, False])
def test_parallel_screen_equals_serial_screen(n0, n1, two):
    rng = np.random.default_rng(n0 * 31 + n1)
    gt, gs = planted_ties(rng, n0, n1)
    if not two:                                               # one branch: the product's ties as its values
        gt = gt * gs
    win = np.abs(rng.standard_normal(n0)).astype(np.float32) * 1e-4
    want = run_screen(gt, gs, two, win, 0)
    assert (want[0] < 0).any() and ((want[0] >= 0).any() or n0 < 8)   # undecided (tied) and decided rows
    assert (want[1] == want[2]).any() or n0 < 2               # columns whose best is tied
    for P in (1, 2, 3, 4):
        got = run_screen(gt, gs, two, win, min(P, n0))
        for w, g in zip(want, got):
            np.testing.assert_array_equal(g, w)


def test_merge_columns_keeps_the_earlier_row_on_ties_and_counts_ties_as_second_best():
    inf = np.float32(np.inf)
    c1 = np.array([1, 1, 2, -inf, 3, 0], np.float32)         # rows before (running statistics)
    c2 = np.array([0, 1, 1, -inf, 3, -inf], np.float32)
    ca = np.array([4, 2, 0, -1, 1, 5], np.int32)
    p1 = np.array([1, 2, 1, 5, 2, 0], np.float32)            # a later chunk's
    p2 = np.array([-1, 2, 1, 4, 2, 0], np.float32)
    pa = np.array([9, 8, 7, 6, 9, 9], np.int32)
    mk.kernels()["merge_columns"](c1, c2, ca, p1, p2, pa)
    np.testing.assert_array_equal(c1, [1, 2, 2, 5, 3, 0])
    np.testing.assert_array_equal(c2, [1, 2, 1, 4, 3, 0])    # equal bests: a tie shows as equal values
    np.testing.assert_array_equal(ca, [4, 8, 0, 6, 1, 5])    # equal bests: the earlier (lower) row stays


def ties(rng, n0: int, n1: int) -> list[np.ndarray]:
    """``test_match_kernels.near_ties`` (image 1: noisy copies of image 0's rows, a third of them with a twin
    one float32 ulp away — inside the float32 bound — or identical) plus duplicate image-0 rows (column
    ties), one pair across the middle (the 2-chunk boundary)."""
    t0, t1, s0, s1 = near_ties(rng, n0, n1)
    if n0 >= 4:
        k = n0 // 4
        t0[:k], s0[:k] = t0[k:2 * k], s0[k:2 * k]
        t0[n0 // 2], s0[n0 // 2] = t0[n0 // 2 - 1], s0[n0 // 2 - 1]
    return [np.ascontiguousarray(x) for x in (t0, t1, s0, s1)]


@pytest.mark.parametrize("n0,n1", [(20, 30), (300, 200), (256, 4096), (4096, 256), (512, 1100), (1024, 1024)])
def test_small_kernel_any_chunk_count_equals_reference(n0, n1):
    rng = np.random.default_rng(n0 + 7 * n1)
    t0, t1, s0, s1 = ties(rng, n0, n1)
    ref = mnn_reference(t0, t1, s0, s1)
    assert len(ref) > 3
    gt, gs = t0 @ t1.T, s0 @ s1.T
    g = [mm._gamma(t0.shape[1]), mm._gamma(s0.shape[1])]
    for P in (1, 2, 3):
        i, j, sc, status = mk.kernels()["small_mnn"](t0, t1, s0, s1, gt, gs, True, g[0], g[1], P)
        assert status == 0
        np.testing.assert_array_equal(i, ref.idx0)
        np.testing.assert_array_equal(j, ref.idx1)
        np.testing.assert_array_equal(sc, ref.scores)


@pytest.mark.parametrize("n0,n1", [(256, 4096), (4096, 256), (1024, 1024)])
def test_small_route_one_and_two_threads_identical_to_reference(monkeypatch, n0, n1):
    rng = np.random.default_rng(n0 * 3 + n1)
    t0, t1, s0, s1 = ties(rng, n0, n1)
    chunks = []
    real = mm._screen_chunks
    monkeypatch.setattr(mm, "_screen_chunks", lambda *a: chunks.append(real(*a)) or chunks[-1])
    ref = mnn_reference(t0, t1, s0, s1)
    ref_t = mnn_reference(t0, t1, mode="texture")
    cur = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for got, want in ((mnn_match(t0, t1, s0, s1), ref),
                              (mnn_match(t0, t1, s0, s1, MatcherConfig(mode="texture")), ref_t)):
                np.testing.assert_array_equal(got.idx0, want.idx0)
                np.testing.assert_array_equal(got.idx1, want.idx1)
                np.testing.assert_array_equal(got.scores, want.scores)
    finally:
        torch.set_num_threads(cur)
    assert chunks[:2] == [1, 1]                                # one torch thread: the serial screen
    assert chunks[2:] == [min(2, mk.max_threads()) if mk.passive_wait() else 1] * 2


def test_screen_chunks_by_size_threads_and_wait_policy(monkeypatch):
    big = mm.SMALL_PARALLEL_MIN_ENTRIES
    monkeypatch.setattr(mk, "passive_wait", lambda: False)   # spinning OpenMP threads: always serial
    assert mm._screen_chunks(64, 4 * big, 2) == 1
    monkeypatch.setattr(mk, "passive_wait", lambda: True)
    assert mm._screen_chunks(64, big // 64 - 1, 2) == 1       # below the crossover: serial
    assert mm._screen_chunks(64, big // 64, 1) == 1           # the caller asked for one thread
    assert mm._screen_chunks(64, big // 64, 2) == min(2, mk.max_threads())
    assert mm._screen_chunks(1, 4 * big, 8) == 1              # never more chunks than rows


@pytest.mark.parametrize("n0,n1", [(256, 2048), (200, 2700)])
def test_wide_pairs_solved_transposed_equal_reference(monkeypatch, n0, n1):
    """Wide pairs run as B vs A and are swapped back: ties on both sides (duplicate rows of either image),
    one-ulp near-ties, one branch and ``min_score`` all come out as the definition says."""
    rng = np.random.default_rng(n0 + n1)
    t0, t1, s0, s1 = ties(rng, n0, n1)
    seen = []
    real = mm._small_oriented
    monkeypatch.setattr(mm, "_small_oriented",
                        lambda A, B, *a: seen.append((A[0].shape[0], B[0].shape[0])) or real(A, B, *a))
    assert mm._small_transposed(n0, n1)
    ref = mnn_reference(t0, t1, s0, s1)
    cut = float(np.median(ref.scores))
    cases = [(mnn_match(t0, t1, s0, s1), ref),
             (mnn_match(t0, t1, s0, s1, MatcherConfig(min_score=cut)), mnn_reference(t0, t1, s0, s1, min_score=cut)),
             (mnn_match(t0, t1, config=MatcherConfig(mode="texture")),
              mnn_reference(t0, t1, mode="texture"))]
    for got, want in cases:
        assert len(want) > 3
        np.testing.assert_array_equal(got.idx0, want.idx0)
        np.testing.assert_array_equal(got.idx1, want.idx1)
        np.testing.assert_array_equal(got.scores, want.scores)
    assert seen == [(n1, n0)] * len(cases)


def test_orientation_by_shape():
    assert mm._small_transposed(256, 4096) and mm._small_transposed(512, 2048)
    assert not mm._small_transposed(4096, 256)                # tall already
    assert not mm._small_transposed(128, 4096)                # too few rows (measured no faster)
    assert not mm._small_transposed(1024, 1024) and not mm._small_transposed(600, 1100)
    assert not mm._small_transposed(192, 400)                 # too few entries (unmeasured)
