"""The fast path's single pair without the finite-row filtering (issue #12, session 9): its norm pass finds a
NaN/inf row and the general path redoes the call without it; finite pairs — planted ties included, a huge but
finite entry, ``min_score``, explicit first stages, degenerate candidate sets — equal the reference in one
fast-core call."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core import match_kernels as mk
from semcond_core import matching as mm
from semcond_core.matching import MatcherConfig, mnn_match, mnn_reference
from test_matching_fast_2048 import assert_same, planted


@pytest.fixture
def calls(monkeypatch):
    """How often the fast core and the general path's finite-row filter ran."""
    seen = {"fast": 0, "prepare": 0}
    real_fast, real_prep = mm._fast_core, mm._prepare

    def fast(*a, **k):
        seen["fast"] += 1
        return real_fast(*a, **k)

    def prep(*a, **k):
        seen["prepare"] += 1
        return real_prep(*a, **k)
    monkeypatch.setattr(mm, "_fast_core", fast)
    monkeypatch.setattr(mm, "_prepare", prep)
    return seen


def _pair(seed: int, n0: int = 1100, n1: int = 1052):
    t0, t1, s0, s1 = planted(np.random.default_rng(seed), n0, n1)
    assert mm.auto_path(n0, n1, 1).startswith("fast_")
    return [np.ascontiguousarray(x) for x in (t0, t1, s0, s1)]


def test_finite_pair_takes_one_fast_call_and_equals_reference(calls):
    x = _pair(1)
    assert_same(mnn_match(*x), mnn_reference(*x))
    assert calls == {"fast": 1, "prepare": 0}
    cut = float(np.median(mnn_reference(*x).scores))
    assert_same(mnn_match(*x, config=MatcherConfig(min_score=cut)), mnn_reference(*x, min_score=cut))
    for approx in ("int8", "bf16", "fp32"):
        assert_same(mnn_match(*x, config=MatcherConfig(approx=approx)), mnn_reference(*x))
    assert calls == {"fast": 5, "prepare": 0}


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", ["query", "reference", "semantic"])
def test_non_finite_rows_are_found_and_dropped(calls, bad, where):
    t0, t1, s0, s1 = _pair(2)
    bad0, bad1 = {"query": ({5, 600}, set()), "reference": (set(), {0, 1051}), "semantic": ({1099}, {77})}[where]
    if where == "query":
        t0[[5, 600], 3] = bad
    elif where == "reference":
        t1[[0, 1051], 0] = bad
    else:
        s1[77, 10] = s0[1099, 0] = bad
    ref = mnn_reference(t0, t1, s0, s1)
    m = mnn_match(t0, t1, s0, s1)
    assert_same(m, ref)
    assert not set(m.idx0.tolist()) & bad0 and not set(m.idx1.tolist()) & bad1
    assert calls["prepare"] == 1 and calls["fast"] == 2     # found by the norm pass, redone without the rows


def test_huge_finite_entries_are_not_dropped(calls):
    t0, t1, s0, s1 = _pair(3)
    t0[9] *= np.float32(1e20)                               # its float32 squares overflow; the row is finite
    assert np.isfinite(t0[9]).all() and np.abs(t0[9]).max() > np.sqrt(np.finfo(np.float32).max)
    ref = mnn_reference(t0, t1, s0, s1)
    assert_same(mnn_match(t0, t1, s0, s1), ref)


@pytest.mark.skipif(not mk.available(), reason="numba is not installed")
def test_degenerate_candidates_go_to_the_exact_route_without_a_second_fast_call(calls, monkeypatch):
    x = _pair(4)
    real = mk.kernels()["candidates"]
    monkeypatch.setitem(mk.kernels(), "candidates", lambda *a: (*real(*a)[:2], False))   # "overflowed"
    assert_same(mnn_match(*x), mnn_reference(*x))
    assert calls == {"fast": 1, "prepare": 0}
