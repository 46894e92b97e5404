"""The compiled chunk kernel of the fast matcher (numba, ``semcond_core.match_kernels``): its outputs equal
the torch ops it replaces entry for entry, and the matcher gives the definition's matches with the kernel,
without it (numba "absent") and on the exact path — across sizes that exercise padded rows and columns,
one-vs-many segments of odd widths, chunking, ties and near-ties. No timing here."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import semcond_core.match_kernels as mk
import semcond_core.matching as mm
from semcond_core.matching import MatcherConfig, match_one_to_many, mnn_match, mnn_reference
from semcond_core.types import Features, Matches

pytestmark = pytest.mark.skipif(not mk.available(), reason="numba is not installed")
torch.set_num_threads(1)


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def near_ties(rng, n0: int, n1: int, dt: int = 64, ds: int = 24) -> tuple[np.ndarray, ...]:
    """Image 1 = noisy copies of image 0 plus, for a third of its rows, a twin that differs by one float32
    ulp in one entry (a near-tie far below the bf16 bound) or not at all (an exact tie)."""
    t0, s0 = unit(rng.standard_normal((n0, dt))), unit(rng.standard_normal((n0, ds)))
    src = rng.integers(0, n0, n1)
    t1 = unit(t0[src] + 0.05 * rng.standard_normal((n1, dt)))
    s1 = unit(s0[src] + 0.05 * rng.standard_normal((n1, ds)))
    twins = rng.choice(n1, n1 // 3, replace=False)
    half = len(twins) // 2
    t1[twins[half:]] = t1[twins[:len(twins) - half]]
    s1[twins[half:]] = s1[twins[:len(twins) - half]]
    t1[twins[half:], 0] = np.nextafter(t1[twins[half:], 0], np.float32(2))
    t1[twins[:half // 2]] = t1[twins[half // 2:2 * (half // 2)]]          # exact duplicates as well
    s1[twins[:half // 2]] = s1[twins[half // 2:2 * (half // 2)]]
    return t0, t1, s0, s1


def assert_same(a: Matches, b: Matches) -> None:
    np.testing.assert_array_equal(a.idx0, b.idx0)
    np.testing.assert_array_equal(a.idx1, b.idx1)
    np.testing.assert_array_equal(a.scores, b.scores)


def feats(t: np.ndarray, s: np.ndarray) -> Features:
    return Features(np.zeros((len(t), 2), np.float32), np.ones(len(t), np.float32), t, s, (640, 480))


def test_product_blocks_equals_torch_ops():
    rng = np.random.default_rng(0)
    ch, n1, cb, rb, nreal = 48, 96, 16, 32, 37
    a = torch.from_numpy(rng.standard_normal((ch, 8)).astype(np.float32)).bfloat16()
    b = torch.from_numpy(rng.standard_normal((n1, 8)).astype(np.float32)).bfloat16()
    c = torch.from_numpy(rng.standard_normal((ch, 5)).astype(np.float32)).bfloat16()
    d = torch.from_numpy(rng.standard_normal((n1, 5)).astype(np.float32)).bfloat16()
    rt, rs = a @ b.T, c @ d.T
    pad = np.array([3, 40, 95], np.int64)
    G = rt.float() * rs.float()                               # what matching._fast_core does in torch
    G[:, torch.from_numpy(pad)] = float("-inf")
    G[nreal:] = float("-inf")
    want_c = G.view(ch // cb, cb, n1).amax(dim=1)
    want_m = G[:nreal].view(nreal, n1 // rb, rb).amax(dim=2)
    out = np.empty((ch, n1), np.float32)
    got_c, got_m = np.empty((ch // cb, n1), np.float32), np.empty((nreal, n1 // rb), np.float32)
    u = [x.contiguous().view(torch.int16).numpy().view(np.uint16) for x in (rt, rs)]
    seg_block = np.array([0, 0, 1], np.int64)                 # two segments: columns 0..63, 64..95
    w_row = np.full(nreal, 0.5, np.float32)
    slots, counts = np.full((nreal, 40, 4), -7, np.int64), np.empty(nreal, np.int64)
    mk.kernels()["product_blocks"](u[0], u[1], nreal, pad, out, got_c, cb, got_m, rb, seg_block, w_row, slots, counts)
    np.testing.assert_array_equal(out, G.numpy())
    Gn = G.numpy()
    for r in range(nreal):                                    # rows' candidates: within w of the segment max
        want = np.concatenate([s0 + np.flatnonzero(Gn[r, s0:s1] >= Gn[r, s0:s1].max() - np.float32(0.5))
                               for s0, s1 in ((0, 64), (64, 96))])
        assert counts[r] == len(want) <= 40
        np.testing.assert_array_equal(slots[r, :counts[r], 0], want)
        np.testing.assert_array_equal(slots[r, :counts[r], 1].astype(np.uint32).view(np.float32), Gn[r, want])
        np.testing.assert_array_equal(slots[r, :counts[r], 2], u[0][r, want])
        np.testing.assert_array_equal(slots[r, :counts[r], 3], u[1][r, want])
    np.testing.assert_array_equal(got_m, want_m.numpy())
    real = np.setdiff1d(np.arange(n1), pad)                   # padded columns' column maxima: unused
    np.testing.assert_array_equal(got_c[:, real], want_c.numpy()[:, real])


@pytest.mark.parametrize("n0,n1", [(17, 23), (200, 333), (700, 650), (1030, 900)])
def test_kernel_torch_and_exact_paths_agree_across_sizes(monkeypatch, n0, n1):
    rng = np.random.default_rng(n0 * 7 + n1)
    t0, t1, s0, s1 = near_ties(rng, n0, n1)
    ref = mnn_reference(t0, t1, s0, s1)
    assert len(ref) > 5
    used = []
    real = mm._bf16_blocks

    def spy(*args):
        used.append(args[1])
        return real(*args)

    monkeypatch.setattr(mm, "_bf16_blocks", spy)
    bf16 = MatcherConfig(approx="bf16")
    assert_same(mnn_match(t0, t1, s0, s1, bf16), ref)                        # compiled kernel
    assert used, "the bf16 fast path did not use the compiled kernel"
    for chunk in (16, 100):
        assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(approx="bf16", chunk_size=chunk)), ref)
    monkeypatch.setattr(mk, "available", lambda: False)                      # numba "absent": torch ops
    n_used = len(used)
    assert_same(mnn_match(t0, t1, s0, s1, bf16), ref)
    assert len(used) == n_used
    assert_same(mnn_match(t0, t1, s0, s1), ref)                              # default, torch only
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(fast=False)), ref)


def test_one_to_many_segments_with_kernel_equal_per_image_reference():
    rng = np.random.default_rng(5)
    t0, t1, s0, s1 = near_ties(rng, 600, 1400)
    cuts = [0, 33, 250, 251, 700, 1101, 1400]                 # odd widths: padding inside the concatenation
    refs = [feats(t1[a:b], s1[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    got = match_one_to_many(feats(t0, s0), refs, MatcherConfig(approx="bf16"))
    for r, m in zip(refs, got, strict=True):
        assert_same(m, mnn_reference(t0, r.desc_texture, s0, r.desc_semantic))


@pytest.mark.parametrize("n0,n1,path", [(5, 9, "small_f32"), (130, 120, "small_f32"), (300, 240, "small_f32"),
                                         (700, 650, "small_f32"), (1000, 1040, "small_f32")])
def test_small_path_is_exact_and_chosen_by_size(monkeypatch, n0, n1, path):
    """auto on a single pair up to 1536²: float32 GEMMs + compiled screening (``small_f32``: everything
    after the GEMMs in one compiled call, up to 1024²; ``screen_f32`` beyond) + the certificate; exact ties
    (duplicates) and one-ulp near-ties must come out as the definition says."""
    rng = np.random.default_rng(n0 + 3 * n1)
    t0, t1, s0, s1 = near_ties(rng, n0, n1)
    t0[: n0 // 3] = t0[n0 // 3: 2 * (n0 // 3)]                 # duplicate query rows: column ties
    s0[: n0 // 3] = s0[n0 // 3: 2 * (n0 // 3)]
    calls = []
    name = "_small_core" if path == "small_f32" else "_screen_core"
    real = getattr(mm, name)
    monkeypatch.setattr(mm, name, lambda *a: calls.append(1) or real(*a))
    assert mm.auto_path(n0, n1, 1) == path
    assert_same(mnn_match(t0, t1, s0, s1), mnn_reference(t0, t1, s0, s1))
    assert calls == [1]
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(mode="texture")), mnn_reference(t0, t1, mode="texture"))
    monkeypatch.setattr(mk, "available", lambda: False)
    assert mm.auto_path(n0, n1, 1) in ("exact", "fast_bf16", "fast_int8", "fast_fp32")
    assert_same(mnn_match(t0, t1, s0, s1), mnn_reference(t0, t1, s0, s1))
    assert calls == [1, 1]                                    # (the texture-only call above)


def test_screen_core_segments_equal_per_image_reference():
    """The float32 screen with several reference segments (row winners per segment, columns shared)."""
    rng = np.random.default_rng(9)
    t0, t1, s0, s1 = near_ties(rng, 150, 420)
    cuts = [0, 7, 200, 201, 420]
    A = [torch.from_numpy(t0), torch.from_numpy(s0)]
    B = [torch.from_numpy(t1), torch.from_numpy(s1)]
    core = mm._screen_core(A, B, list(zip(cuts[:-1], cuts[1:])))
    for (a, b), (i, j, sc) in zip(zip(cuts[:-1], cuts[1:]), core, strict=True):
        assert_same(Matches(i.astype(np.int64), j.astype(np.int64), sc),
                    mnn_reference(t0, t1[a:b], s0, s1[a:b]))


@pytest.mark.parametrize("n0,sizes,noise", [(1030, [300, 517, 64, 211], 0.3), (700, [900], 0.0),
                                            (257, [40, 33, 500], 1.0)])
def test_compiled_candidates_equal_torch_candidates(monkeypatch, n0, sizes, noise):
    """The fast path's candidate entries from the compiled passes (rows found in product_blocks, columns by
    ``candidates``; chunks of 512 rows) are the torch ops' sets: same matches, and the same entries reach
    the exact recheck (rows with many near-ties overflow their slots: the serial row pass takes over)."""
    rng = np.random.default_rng(n0)
    d = lambda n, k: rng.standard_normal((n, k)).astype(np.float32)
    t0, s0 = d(n0, 16), d(n0, 12)
    refs = [feats(d(n, 16), d(n, 12)) for n in sizes]
    if noise:                                                 # near-duplicates: many candidates per row
        rt, rs = refs[0].desc_texture, refs[0].desc_semantic  # (and > 4K + 16 in some rows: slots overflow)
        rt[:40] = rt[:1] + noise * 1e-3 * d(40, 16)
        rs[:40] = rs[:1]
        t0[::3] = np.repeat(rt[:1], len(t0[::3]), 0) + noise * 1e-3 * d(len(t0[::3]), 16)
        s0[::3] = rs[:1]
    q = feats(t0, s0)
    seen = {}
    real = mm._resolve

    def spy(*args):                                           # (R_i, R_j, C_i, C_j): sets of entries
        R_i, R_j, C_i, C_j = args[2:6]
        seen.setdefault("calls", []).append((np.sort(R_i * 10 ** 6 + R_j), np.sort(C_i * 10 ** 6 + C_j)))
        return real(*args)
    monkeypatch.setattr(mm, "_resolve", spy)
    cfg = MatcherConfig(approx="bf16", chunk_size=512)
    got = match_one_to_many(q, refs, cfg)
    monkeypatch.setattr(mk, "available", lambda: False)
    want = match_one_to_many(q, refs, cfg)
    assert len(seen["calls"]) == 2
    for a, b in zip(*seen["calls"]):
        np.testing.assert_array_equal(a, b)
    for g, w, r in zip(got, want, refs, strict=True):
        assert_same(g, w)
        assert_same(g, mnn_reference(t0, r.desc_texture, s0, r.desc_semantic))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_pair_dots_within_the_bound_of_its_accumulation(dtype):
    """pair_dots (used by the exact recheck): float32 rows, products exact in float64, sums within
    γ_D·Σ|x·y| of the exact dot (math.fsum) — the bound the matcher's certificate assumes."""
    import math

    rng = np.random.default_rng(8)
    a = rng.standard_normal((50, 152)).astype(np.float32)
    b = rng.standard_normal((70, 152)).astype(np.float32)
    i, j = rng.integers(0, 50, 400), rng.integers(0, 70, 400)
    out = np.empty(400, dtype)
    mk.kernels()["pair_dots"](a, b, i, j, out)
    u = np.finfo(dtype).eps / 2
    gamma = 152 * u / (1 - 152 * u)
    for k in range(400):
        x, y = a[i[k]].astype(np.float64), b[j[k]].astype(np.float64)
        exact = math.fsum(x * y)
        assert abs(float(out[k]) - exact) <= gamma * float(np.abs(x * y).sum()) + 1e-300


def test_kernel_threads_follow_the_callers_and_are_restored():
    numba = pytest.importorskip("numba")
    before = numba.get_num_threads()
    with mk.threads(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    with mk.threads(10 ** 6):                                 # capped at numba's pool
        assert numba.get_num_threads() == numba.config.NUMBA_NUM_THREADS
    assert numba.get_num_threads() == before
