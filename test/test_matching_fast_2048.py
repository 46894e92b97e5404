"""The fast matcher at the bench's 2048-keypoint size (issue #12 round 7): the compiled bf16 operand pass
(``match_kernels`` ``bf16_side``), the recheck's single-thread pair dots (``pair_dots_serial``) and the
default block size (one 2048-row block) must leave the matches identical to the float64 definition —
with near-ties planted inside the bf16 error bound, exact ties and duplicate rows on both sides. No timing."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import semcond_core.match_kernels as mk
import semcond_core.matching as mm
from semcond_core.errors import InputError
from semcond_core.matching import MatcherConfig, mnn_match, mnn_reference
from semcond_core.types import Matches

pytestmark = pytest.mark.skipif(not mk.available(), reason="numba is not installed")


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def planted(rng: np.random.Generator, n0: int, n1: int, dt: int = 64, ds: int = 48) -> tuple[np.ndarray, ...]:
    """Image 1 = noisy copies of image 0's rows; then, in image 1, twins of a quarter of its rows that differ
    by ~1e-4 relative (inside the bf16 window, far outside float32 rounding), by one ulp, or not at all
    (exact ties); duplicate rows in image 0 too (column ties)."""
    t0, s0 = unit(rng.standard_normal((n0, dt))), unit(rng.standard_normal((n0, ds)))
    src = rng.integers(0, n0, n1)
    t1 = unit(t0[src] + 0.05 * rng.standard_normal((n1, dt)))
    s1 = unit(s0[src] + 0.05 * rng.standard_normal((n1, ds)))
    tw = rng.choice(n1, n1 // 2, replace=False)
    a, b = tw[: len(tw) // 2], tw[len(tw) // 2:]
    t1[b], s1[b] = t1[a], s1[a]
    k = len(b) // 3
    t1[b[:k]] = unit(t1[b[:k]] + 1e-4 * rng.standard_normal((k, dt)))          # near-ties in the bf16 window
    t1[b[k:2 * k], 0] = np.nextafter(t1[b[k:2 * k], 0], np.float32(2))          # one-ulp near-ties
    # b[2k:]: exact duplicates (ties: the lowest index wins)
    d = n0 // 8
    t0[:d], s0[:d] = t0[d:2 * d], s0[d:2 * d]                                   # duplicate query rows
    return t0, t1, s0, s1


def assert_same(a: Matches, b: Matches) -> None:
    np.testing.assert_array_equal(a.idx0, b.idx0)
    np.testing.assert_array_equal(a.idx1, b.idx1)
    np.testing.assert_array_equal(a.scores, b.scores)


def test_bf16_side_bits_equal_torch_and_bounds_hold():
    rng = np.random.default_rng(1)
    X = rng.standard_normal((300, 37)).astype(np.float32)
    X[0, :4] = np.array([1 + 2 ** -8, 1 + 3 * 2 ** -8, -(1 + 2 ** -8), 3.4e38], np.float32)   # ties to even, overflow
    X[1, :3] = [np.inf, -np.inf, np.nan]
    X[2] *= 1e-30
    got, (n, g, e) = mm._bf16_side(torch.from_numpy(X))
    want = torch.from_numpy(X).to(torch.bfloat16)
    fin = np.isfinite(X).all(1)
    np.testing.assert_array_equal(got.view(torch.int16).numpy()[fin], want.view(torch.int16).numpy()[fin])
    assert torch.isnan(got[1, 2]) and got[1, 0] == np.inf and got[1, 1] == -np.inf and got[0, 3] == np.inf
    xt = got.float().double().numpy()
    for r in np.flatnonzero(fin)[1:]:                        # (row 0 rounds to inf: its residual is inf)
        x = X[r].astype(np.float64)
        assert n[r] >= math.sqrt(math.fsum(x * x))
        assert e[r] >= math.sqrt(math.fsum((xt[r] - x) ** 2))
        assert g[r] >= math.sqrt(math.fsum(xt[r] ** 2))
    assert not np.isfinite(e[0].item()) and not np.isfinite(n[1].item())


def test_bf16_branch_with_the_kernel_has_torch_operands_and_valid_bounds(monkeypatch):
    rng = np.random.default_rng(2)
    A, B = (torch.from_numpy(unit(rng.standard_normal((n, 40)))) for n in (130, 96))
    fast = mm._Bf16Branch(A, B)
    monkeypatch.setattr(mk, "available", lambda: False)
    slow = mm._Bf16Branch(A, B)
    assert torch.equal(fast.a.view(torch.int16), slow.a.view(torch.int16))
    assert torch.equal(fast.bT.view(torch.int16), slow.bT.view(torch.int16))
    G = (fast.a.double() @ fast.bT.double()).numpy()         # the exact product of the bf16 operands
    err = np.abs(A.double().numpy() @ B.double().numpy().T - G)
    assert (err <= fast.err_row.numpy()[:, None]).all() and (err <= fast.err_col.numpy()[None, :]).all()
    for x, y in zip(fast.v0 + fast.v1, slow.v0 + slow.v1):   # both valid; the float64 norms are no looser
        assert np.allclose(x.numpy(), y.numpy(), rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_pair_dots_serial_equals_within_the_bound_and_matches_parallel(dtype):
    rng = np.random.default_rng(3)
    a = rng.standard_normal((60, 152)).astype(np.float32)
    b = rng.standard_normal((80, 152)).astype(np.float32)
    i, j = rng.integers(0, 60, 500), rng.integers(0, 80, 500)
    out, par = np.empty(500, dtype), np.empty(500, dtype)
    mk.kernels()["pair_dots_serial"](a, b, i, j, out)
    mk.kernels()["pair_dots"](a, b, i, j, par)
    u = np.finfo(dtype).eps / 2
    gamma = 152 * u / (1 - 152 * u)
    for k in range(500):
        x, y = a[i[k]].astype(np.float64), b[j[k]].astype(np.float64)
        exact = math.fsum(x * y)
        bound = gamma * float(np.abs(x * y).sum()) + 1e-300
        assert abs(float(out[k]) - exact) <= bound and abs(float(par[k]) - exact) <= bound


def test_default_blocks_hold_the_whole_2048_pair_and_bigger_ones_split():
    assert mm._fast_chunk(None, 2048) == 2048
    assert mm._fast_chunk(None, 4096) == 1024
    assert mm._fast_chunk(None, 20480) == 1024                # one-vs-many: at least 1024 rows
    assert mm._fast_chunk(700, 2048) == 700
    with pytest.raises(InputError, match="chunk_size must be >= 1"):
        MatcherConfig(chunk_size=0)


@pytest.mark.parametrize("n0,n1,dims", [(2048, 2048, (64, 152)), (2048, 1900, (256, 256)), (1300, 2100, (64, 48))])
def test_fast_path_at_2048_equals_reference_with_planted_ties(monkeypatch, n0, n1, dims):
    rng = np.random.default_rng(n0 + n1 + dims[1])
    t0, t1, s0, s1 = planted(rng, n0, n1, *dims)
    ref = mnn_reference(t0, t1, s0, s1)
    assert len(ref) > n0 // 4
    assert mm.auto_path(n0, n1, 1).startswith("fast_")
    blocks, real = [], mm._bf16_blocks
    monkeypatch.setattr(mm, "_bf16_blocks", lambda *args: blocks.append(args[1]) or real(*args))
    assert_same(mnn_match(t0, t1, s0, s1), ref)               # default: one block up to 2048² entries
    if mm.auto_path(n0, n1, 1) == "fast_bf16":
        assert len(blocks) == 1                               # (padded rows included: no 16-row tail block)
    for chunk in (1024, 700):
        assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(chunk_size=chunk, approx="bf16")), ref)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(approx="int8")), ref)
    with mm._threads(1):
        assert_same(mnn_match(t0, t1, s0, s1), ref)            # one thread: the same
