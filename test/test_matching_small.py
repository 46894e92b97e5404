"""The default matcher's small-problem route (``small_f32``: ``mnn_match`` → ``_small_match`` →
``_small_core``, issue #12): identical to the float64 definition across sizes and unequal shapes, with exact
ties, near-ties inside the float32 error bound, duplicate rows, NaN/inf rows, empty inputs, ``min_score``,
a float32 matmul precision that lets torch use bf16 inside float32 GEMMs, and results that do not alias the
reused GEMM workspace; the route is chosen by size as documented (``auto_path``). No timing here."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import semcond_core.match_kernels as mk
import semcond_core.matching as mm
from semcond_core.matching import MatcherConfig, auto_path, mnn_match, mnn_reference
from test_match_kernels import assert_same, near_ties

pytestmark = pytest.mark.skipif(not mk.available(), reason="numba is not installed")
torch.set_num_threads(1)


@pytest.fixture
def route(monkeypatch):
    """Counts of the direct small route (``_small_core``) and of the general path (``_run``)."""
    calls = {"small": 0, "run": 0}
    real_small, real_run = mm._small_core, mm._run

    def small(*a):
        calls["small"] += 1
        return real_small(*a)

    def run(*a):
        calls["run"] += 1
        return real_run(*a)
    monkeypatch.setattr(mm, "_small_core", small)
    monkeypatch.setattr(mm, "_run", run)
    return calls


def with_duplicate_rows(t0, s0):
    """A third of the query rows repeated exactly: column ties (the lowest row wins)."""
    t0, s0 = t0.copy(), s0.copy()
    k = len(t0) // 3
    t0[:k], s0[:k] = t0[k:2 * k], s0[k:2 * k]
    return t0, s0


@pytest.mark.parametrize("n0,n1", [(1, 1), (1, 9), (9, 1), (64, 64), (130, 97), (300, 1000), (1000, 300),
                                   (256, 4096), (1024, 1024)])
def test_small_route_identical_to_reference(route, n0, n1):
    rng = np.random.default_rng(7 * n0 + n1)
    t0, t1, s0, s1 = near_ties(rng, n0, n1)
    t0, s0 = with_duplicate_rows(t0, s0)
    assert auto_path(n0, n1, 1) == "small_f32"
    assert_same(mnn_match(t0, t1, s0, s1), mnn_reference(t0, t1, s0, s1))
    assert route == {"small": 1, "run": 0}                     # the direct route, no general bookkeeping
    for mode, args in (("texture", (t0, t1)), ("semantic", (None, None, s0, s1))):
        assert_same(mnn_match(*args, config=MatcherConfig(mode=mode)), mnn_reference(*args, mode=mode))
    assert route == {"small": 3, "run": 0}


def test_near_ties_inside_the_float32_bound_are_decided_exactly():
    """Twins whose similarities differ by far less than the float32 GEMM's error bound: the float32 values
    cannot decide them (checked: many rows have another entry inside their window), the exact values do."""
    rng = np.random.default_rng(21)
    t0, t1, s0, s1 = near_ties(rng, 400, 500)
    t1 = t1.copy()
    t1[1::2] = t1[0::2]                                        # every column has a twin ...
    s1[1::2] = s1[0::2]
    t1[1::2, 3] += np.float32(3e-7)                           # ... a few ulps away in one entry
    G = (t0 @ t1.T) * (s0 @ s1.T)
    width = 2 * 64 * 2.0 ** -24 * 4                            # ~ the windows' scale for unit rows
    inside = (G >= G.max(1, keepdims=True) - width).sum(1)
    assert (inside > 1).sum() > 100                            # the undecided branch is exercised
    assert_same(mnn_match(t0, t1, s0, s1), mnn_reference(t0, t1, s0, s1))


def test_exact_ties_go_to_the_lowest_index():
    rng = np.random.default_rng(3)
    t0, t1, s0, s1 = near_ties(rng, 50, 40)
    t1, s1 = np.repeat(t1[:1], 40, 0), np.repeat(s1[:1], 40, 0)   # every column identical
    t0, s0 = np.repeat(t0[:1], 50, 0), np.repeat(s0[:1], 50, 0)   # every row identical
    m = mnn_match(t0, t1, s0, s1)
    assert_same(m, mnn_reference(t0, t1, s0, s1))
    assert (m.idx0.tolist(), m.idx1.tolist()) == ([0], [0])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_rows_take_part_in_nothing(route, bad):
    rng = np.random.default_rng(5)
    t0, t1, s0, s1 = near_ties(rng, 200, 180)
    t0, t1, s0, s1 = (x.copy() for x in (t0, t1, s0, s1))
    t0[[3, 50]], s1[[7, 100], 2], t1[0, 0] = bad, bad, bad
    ref = mnn_reference(t0, t1, s0, s1)
    m = mnn_match(t0, t1, s0, s1)
    assert_same(m, ref)
    assert not set(m.idx0.tolist()) & {3, 50} and not set(m.idx1.tolist()) & {0, 7, 100}
    assert route == {"small": 2, "run": 1}                     # found by the kernel, redone without the rows


def test_empty_inputs():
    rng = np.random.default_rng(1)
    t0, t1, s0, s1 = near_ties(rng, 20, 30)
    for args in ((t0[:0], t1, s0[:0], s1), (t0, t1[:0], s0, s1[:0]), (t0[:0], t1[:0], s0[:0], s1[:0])):
        m = mnn_match(*args)
        assert len(m) == 0 and m.idx0.dtype == np.int64 and m.idx1.dtype == np.int64 and m.scores.dtype == np.float32


def test_min_score_on_the_small_route(route):
    rng = np.random.default_rng(8)
    t0, t1, s0, s1 = near_ties(rng, 150, 160)
    cut = float(np.median(mnn_reference(t0, t1, s0, s1).scores))
    ref = mnn_reference(t0, t1, s0, s1, min_score=cut)
    assert 0 < len(ref) < len(mnn_reference(t0, t1, s0, s1))
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(min_score=cut)), ref)
    assert route["small"] == 1


def test_bf16_inside_float32_gemms_is_covered_by_the_bound():
    """``torch.set_float32_matmul_precision("medium")`` lets oneDNN run float32 GEMMs in bf16 (errors ~1e-3
    instead of ~1e-6): the certificate must widen its windows (without that, near-ties come out wrong)."""
    rng = np.random.default_rng(17)
    t0, t1, s0, s1 = near_ties(rng, 300, 280)
    before = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("medium")
    try:
        assert_same(mnn_match(t0, t1, s0, s1), mnn_reference(t0, t1, s0, s1))
    finally:
        torch.set_float32_matmul_precision(before)


def test_results_do_not_alias_the_workspace():
    """The GEMM outputs live in a buffer reused by the next call: the matches must not."""
    rng = np.random.default_rng(4)
    a, b = near_ties(rng, 120, 110), near_ties(rng, 120, 110)
    m1 = mnn_match(*a)
    kept = (m1.idx0.copy(), m1.idx1.copy(), m1.scores.copy())
    mnn_match(*b)
    for x, y in zip((m1.idx0, m1.idx1, m1.scores), kept):
        np.testing.assert_array_equal(x, y)


def test_path_chosen_by_size(monkeypatch):
    """Single pairs up to ``SMALL_KERNEL_MAX_ENTRIES`` similarities (any shape) take ``small_f32``; above it
    the fast path; one-vs-many, no numba or CUDA never take it."""
    lim = mm.SMALL_KERNEL_MAX_ENTRIES
    assert lim == 1024 * 1024
    for n0, n1 in ((1, 1), (64, 64), (1024, 1024), (256, 4096), (4096, 256), (1, lim)):
        assert auto_path(n0, n1, 1) == "small_f32"
    fast = f"fast_{mm._resolve_approx('auto', torch.device('cpu'))}"
    for n0, n1 in ((1025, 1024), (1536, 1536), (512, 2049), (4096, 4096)):
        assert auto_path(n0, n1, 1) == fast
    assert auto_path(64, 64, 2) != "small_f32"
    assert auto_path(64, 64, 1, "cuda") == "fast_fp32"
    monkeypatch.setattr(mk, "available", lambda: False)
    assert auto_path(64, 64, 1) == "exact"


@pytest.mark.parametrize("n0,n1", [(100, 90), (1100, 1000)])       # small_f32, then the fast path
def test_workspace_made_in_inference_mode_serves_calls_outside_it(n0, n1):
    """A first call inside ``torch.inference_mode()`` (as an extractor's caller may make it) must not leave
    buffers that a later call outside it cannot write (``out=`` into an inference tensor raises)."""
    rng = np.random.default_rng(n0)
    x = near_ties(rng, n0, n1)
    ref = mnn_reference(*x)
    mm.clear_workspace()
    with torch.inference_mode():
        assert_same(mnn_match(*x), ref)
    assert_same(mnn_match(*x), ref)
    with torch.inference_mode():
        assert_same(mnn_match(*x), ref)
