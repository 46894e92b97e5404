"""Product-similarity MNN: the fast path equals the brute-force definition (random, clustered and
duplicate-descriptor inputs, every mode, min_score, chunking, one-vs-many), inputs are validated,
and the semantic term vetoes matches. No timing here (see benchmarks/bench_matching.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from semcond_core.errors import InputError
from semcond_core.matching import (MatcherConfig, match_features, match_one_to_many, mnn_match,
                                   mnn_reference)
from semcond_core.types import Features, Matches

torch.set_num_threads(1)
MODES = ("product", "texture", "semantic")
APPROX = ("int8", "bf16", "fp32")


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def random_pair(rng, n0=300, n1=260, dt=64, ds=48):
    return unit(rng.standard_normal((n0, dt))), unit(rng.standard_normal((n1, dt))), \
        unit(rng.standard_normal((n0, ds))), unit(rng.standard_normal((n1, ds)))


def clustered_pair(rng, n0=320, n1=290, dt=64, ds=32, clusters=6, noise=0.08):
    """Few semantic clusters, image 1 = a noisy permuted copy of part of image 0 plus outliers:
    many near-ties in the semantic branch and realistic true matches."""
    centres = unit(rng.standard_normal((clusters, ds)))
    lab0 = rng.integers(0, clusters, n0)
    t0 = unit(rng.standard_normal((n0, dt)))
    s0 = unit(centres[lab0] + 0.05 * rng.standard_normal((n0, ds)))
    k = min(n0, n1) * 3 // 4
    src = rng.permutation(n0)[:k]
    t1 = np.concatenate([unit(t0[src] + noise * rng.standard_normal((k, dt))),
                         unit(rng.standard_normal((n1 - k, dt)))])
    s1 = np.concatenate([unit(s0[src] + 0.05 * rng.standard_normal((k, ds))),
                         unit(centres[rng.integers(0, clusters, n1 - k)] + 0.05 * rng.standard_normal((n1 - k, ds)))])
    perm = rng.permutation(n1)
    return t0, t1[perm].astype(np.float32), s0, s1[perm].astype(np.float32)


def duplicate_pair(rng, n0=200, n1=180, dt=32, ds=16):
    """Exact duplicates on both sides (and a quantised grid of values): ties everywhere."""
    t0, t1, s0, s1 = random_pair(rng, n0, n1, dt, ds)
    t0, s0 = t0.copy(), s0.copy()
    t1, s1 = t1.copy(), s1.copy()
    for _ in range(30):                       # duplicate rows inside each image
        a, b = rng.integers(0, n0, 2)
        t0[b], s0[b] = t0[a], s0[a]
        a, b = rng.integers(0, n1, 2)
        t1[b], s1[b] = t1[a], s1[a]
    for _ in range(30):                       # the same descriptor in both images (+ a twin in image 1)
        a, b, c = rng.integers(0, n0), rng.integers(0, n1), rng.integers(0, n1)
        t1[b], s1[b] = t0[a], s0[a]
        t1[c], s1[c] = t0[a], s0[a]
    # coarse grid: many exactly equal similarities between different descriptors
    q = lambda x: unit(np.round(x * 4) / 4 + 1e-3)
    return q(t0), q(t1), s0, s1


def assert_same(a: Matches, b: Matches) -> None:
    assert a.idx0.dtype == np.int64 and a.idx1.dtype == np.int64 and a.scores.dtype == np.float32
    np.testing.assert_array_equal(a.idx0, b.idx0)
    np.testing.assert_array_equal(a.idx1, b.idx1)
    np.testing.assert_array_equal(a.scores, b.scores)


def feats(t, s) -> Features:
    n = len(t)
    return Features(np.zeros((n, 2), np.float32), np.ones(n, np.float32), t, s, (640, 480))


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("maker", [random_pair, clustered_pair, duplicate_pair])
@pytest.mark.parametrize("mode", MODES)
def test_fast_equals_reference(maker, mode):
    rng = np.random.default_rng(hash((maker.__name__, mode)) % 2 ** 32)
    t0, t1, s0, s1 = maker(rng)
    ref = mnn_reference(t0, t1, s0, s1, mode=mode)
    assert len(ref) > 10
    for approx in APPROX:
        assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(mode=mode, approx=approx)), ref)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(mode=mode, fast=False)), ref)


def test_reference_semantics_by_hand():
    """The definition itself on a tiny case: mutual check, lowest-index ties, product scores."""
    t0 = np.array([[1, 0], [0, 1], [1, 0]], np.float32)            # rows 0 and 2 identical
    t1 = np.array([[1, 0], [1, 0], [0.6, 0.8]], np.float32)        # cols 0 and 1 identical
    s0 = np.ones((3, 1), np.float32)
    s1 = np.array([[1.0], [1.0], [0.5]], np.float32)
    m = mnn_reference(t0, t1, s0, s1)
    # C = [[1, 1, .3], [0, 0, .4], [1, 1, .3]] -> row 0 -> col 0 (tie -> 0), col 0 -> row 0 (tie -> 0);
    # row 1 -> col 2 (0.4) and col 2 -> row 1 (0.4 > 0.3): two matches
    np.testing.assert_array_equal(m.idx0, [0, 1])
    np.testing.assert_array_equal(m.idx1, [0, 2])
    np.testing.assert_allclose(m.scores, [1.0, 0.4], rtol=1e-6)
    for approx in APPROX:
        assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(approx=approx)), m)


def test_duplicates_pick_lowest_index():
    rng = np.random.default_rng(3)
    t0, t1, s0, s1 = random_pair(rng, 50, 40, 16, 8)
    t1[7], s1[7] = t0[5], s0[5]
    t1[3], s1[3] = t0[5], s0[5]               # twin with a lower index: wins the tie
    t0[20], s0[20] = t0[5], s0[5]             # twin of the query row with a higher index: loses
    m = mnn_match(t0, t1, s0, s1)
    assert_same(m, mnn_reference(t0, t1, s0, s1))
    pairs = set(zip(m.idx0.tolist(), m.idx1.tolist()))
    assert (5, 3) in pairs and (5, 7) not in pairs and 20 not in m.idx0


@pytest.mark.parametrize("mode", MODES)
def test_min_score(mode):
    rng = np.random.default_rng(11)
    t0, t1, s0, s1 = clustered_pair(rng)
    full = mnn_reference(t0, t1, s0, s1, mode=mode)
    thr = float(np.median(full.scores))
    ref = mnn_reference(t0, t1, s0, s1, mode=mode, min_score=thr)
    assert 0 < len(ref) < len(full)
    assert np.all(ref.scores >= np.float32(thr))
    keep = full.scores >= np.float32(thr)
    np.testing.assert_array_equal(ref.idx0, full.idx0[keep])       # filter after the mutual check
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(mode=mode, min_score=thr)), ref)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(mode=mode, min_score=thr, fast=False)), ref)


@pytest.mark.parametrize("maker", [clustered_pair, duplicate_pair])
@pytest.mark.parametrize("chunk", [1, 3, 16, 37, 100000])
def test_chunking_does_not_change_results(chunk, maker):
    rng = np.random.default_rng(5)
    t0, t1, s0, s1 = maker(rng, 130, 150)
    ref = mnn_reference(t0, t1, s0, s1)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(chunk_size=chunk)), ref)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(chunk_size=chunk, approx="bf16")), ref)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(chunk_size=chunk, fast=False)), ref)


@pytest.mark.parametrize("mode", MODES)
def test_one_to_many_equals_loop(mode):
    rng = np.random.default_rng(8)
    t0, _, s0, _ = clustered_pair(rng, 200, 10)
    refs = []
    for k, n in enumerate([150, 0, 37, 200, 1, 64]):        # includes an empty ref and sizes not /32
        _, t1, _, s1 = clustered_pair(rng, 200, max(n, 1))
        if k == 3:                                             # a ref that shares descriptors with the query
            t1[:50], s1[:50] = t0[:50], s0[:50]
        refs.append(feats(t1[:n], s1[:n]))
    q = feats(t0, s0)
    for cfg in (MatcherConfig(mode=mode), MatcherConfig(mode=mode, chunk_size=7),
                MatcherConfig(mode=mode, approx="fp32"), MatcherConfig(mode=mode, fast=False)):
        many = match_one_to_many(q, refs, cfg)
        assert len(many) == len(refs)
        for r, m in zip(refs, many):
            assert_same(m, match_features(q, r, cfg))
            assert_same(m, mnn_reference(q.desc_texture, r.desc_texture, q.desc_semantic, r.desc_semantic, mode=mode))
    assert len(match_one_to_many(q, refs, MatcherConfig(mode=mode))[3]) >= 50
    assert match_one_to_many(q, []) == []


def test_semantic_veto():
    """Two candidates with the same texture similarity: the product picks the one whose semantics agree,
    texture alone cannot tell them apart (lowest index wins), and the product's score carries the veto."""
    q_t = np.array([[1.0, 0.0, 0.0]], np.float32)
    q_s = np.array([[1.0, 0.0]], np.float32)
    c_t = unit(np.array([[0.9, np.sqrt(1 - 0.81), 0.0], [0.9, 0.0, np.sqrt(1 - 0.81)]]))
    c_s = np.array([[0.1, np.sqrt(1 - 0.01)],               # wrong semantics, lower index
                    [0.95, np.sqrt(1 - 0.95 ** 2)]], np.float32)
    tex = mnn_match(q_t, c_t, q_s, c_s, MatcherConfig(mode="texture"))
    prod = mnn_match(q_t, c_t, q_s, c_s)
    assert tex.idx1.tolist() == [0]
    assert prod.idx1.tolist() == [1]
    np.testing.assert_allclose(prod.scores, [0.9 * 0.95], rtol=1e-5)
    # with a single candidate of low semantic similarity the match survives MNN but min_score removes it
    lone = mnn_match(q_t, c_t[:1], q_s, c_s[:1], MatcherConfig(min_score=0.5))
    assert len(lone) == 0
    assert len(mnn_match(q_t, c_t[:1], q_s, c_s[:1], MatcherConfig(mode="texture", min_score=0.5))) == 1


def test_empty_inputs():
    rng = np.random.default_rng(0)
    t0, t1, s0, s1 = random_pair(rng, 20, 15, 8, 4)
    for a, b, c, d in [(t0[:0], t1, s0[:0], s1), (t0, t1[:0], s0, s1[:0]), (t0[:0], t1[:0], s0[:0], s1[:0])]:
        for fast in (True, False):
            m = mnn_match(a, b, c, d, MatcherConfig(fast=fast))
            assert len(m) == 0 and m.idx0.dtype == np.int64 and m.scores.dtype == np.float32
        assert len(mnn_reference(a, b, c, d)) == 0
    assert len(match_features(feats(t0[:0], s0[:0]), feats(t1, s1))) == 0
    assert [len(m) for m in match_one_to_many(feats(t0[:0], s0[:0]), [feats(t1, s1)])] == [0]


def test_nan_rows_are_unmatched():
    rng = np.random.default_rng(1)
    t0, t1, s0, s1 = clustered_pair(rng, 120, 110)
    t0, s1, t1 = t0.copy(), s1.copy(), t1.copy()
    t0[[3, 50]] = np.nan
    s1[7, 2] = np.nan
    t1[9, 0] = np.inf
    ref = mnn_reference(t0, t1, s0, s1)
    assert not set(ref.idx0.tolist()) & {3, 50} and not set(ref.idx1.tolist()) & {7, 9}
    for approx in APPROX:
        assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(approx=approx)), ref)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(fast=False)), ref)
    # the reference equals matching the finite rows only, indices mapped back
    ok0 = np.isfinite(t0).all(1) & np.isfinite(s0).all(1)
    ok1 = np.isfinite(t1).all(1) & np.isfinite(s1).all(1)
    sub = mnn_reference(t0[ok0], t1[ok1], s0[ok0], s1[ok1])
    np.testing.assert_array_equal(np.nonzero(ok0)[0][sub.idx0], ref.idx0)
    np.testing.assert_array_equal(np.nonzero(ok1)[0][sub.idx1], ref.idx1)
    # texture mode ignores the NaN in the semantic descriptors of image 1
    tex = mnn_match(t0, t1, s0, s1, MatcherConfig(mode="texture"))
    assert_same(tex, mnn_reference(t0, t1, mode="texture"))
    assert_same(tex, mnn_reference(t0, t1, s0, s1, mode="texture"))
    # everything NaN: no matches, no crash
    assert len(mnn_match(np.full_like(t0, np.nan), t1, s0, s1)) == 0


def test_zero_descriptors_tie_everywhere():
    rng = np.random.default_rng(2)
    t0, t1, s0, s1 = random_pair(rng, 40, 30, 8, 4)
    t0, t1 = t0.copy(), t1.copy()
    t0[:5] = 0.0                               # zero rows: C_f = 0 against every column
    t1[:3] = 0.0
    ref = mnn_reference(t0, t1, s0, s1)
    for approx in APPROX:
        assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(approx=approx)), ref)


def test_degenerate_all_identical_falls_back_exactly():
    """Thousands of identical descriptors: candidate sets explode, the exact path takes over."""
    t = np.tile(unit(np.ones((1, 8))), (400, 1))
    s = np.tile(unit(np.ones((1, 4))), (400, 1))
    ref = mnn_reference(t, t, s, s)
    assert ref.idx0.tolist() == [0] and ref.idx1.tolist() == [0]
    assert_same(mnn_match(t, t, s, s), ref)


def test_dimension_and_shape_errors():
    rng = np.random.default_rng(4)
    t0, t1, s0, s1 = random_pair(rng, 10, 12, 8, 4)
    with pytest.raises(InputError, match="different sizes"):
        mnn_match(t0, t1[:, :6], s0, s1)
    with pytest.raises(InputError, match="different sizes"):
        mnn_match(t0, t1, s0, s1[:, :3])
    with pytest.raises(InputError, match="keypoint counts"):
        mnn_match(t0, t1, s0[:5], s1)
    with pytest.raises(InputError, match="2-D"):
        mnn_match(t0[0], t1, s0, s1)
    with pytest.raises(InputError, match="required"):
        mnn_match(t0, t1)                                   # product mode needs semantics
    with pytest.raises(InputError, match="mode='texture'"):
        mnn_match(t0, t1, s0[:, :0], s1[:, :0])
    with pytest.raises(InputError):
        MatcherConfig(mode="bogus")
    with pytest.raises(InputError):
        MatcherConfig(chunk_size=0)
    with pytest.raises(InputError):
        match_features(t0, t1)
    # texture mode needs no semantics at all
    assert_same(mnn_match(t0, t1, config=MatcherConfig(mode="texture")), mnn_reference(t0, t1, mode="texture"))


def test_torch_and_numpy_inputs_agree():
    rng = np.random.default_rng(6)
    t0, t1, s0, s1 = clustered_pair(rng, 150, 140)
    ref = mnn_reference(t0, t1, s0, s1)
    tt = [torch.from_numpy(x) for x in (t0, t1, s0, s1)]
    assert_same(mnn_match(*tt), ref)
    assert_same(mnn_match(tt[0], t1, tt[2], s1), ref)                      # mixed
    half = [x.half() for x in tt]                                          # float16 upcasts exactly
    assert_same(mnn_match(*half), mnn_reference(*[x.numpy() for x in half]))
    req = [x.clone().requires_grad_(True) for x in tt]
    assert_same(mnn_match(*req), ref)
    assert_same(mnn_reference(*tt), ref)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_inputs():
    rng = np.random.default_rng(7)
    t0, t1, s0, s1 = clustered_pair(rng, 300, 280)
    ref = mnn_reference(t0, t1, s0, s1)
    tt = [torch.from_numpy(x).cuda() for x in (t0, t1, s0, s1)]
    assert_same(mnn_match(*tt), ref)
    assert_same(mnn_match(*tt, config=MatcherConfig(fast=False)), ref)


def test_match_features_uses_texture_and_semantic():
    rng = np.random.default_rng(9)
    t0, t1, s0, s1 = clustered_pair(rng, 100, 90)
    f0, f1 = feats(t0, s0), feats(t1, s1)
    assert_same(match_features(f0, f1), mnn_reference(t0, t1, s0, s1))
    assert_same(match_features(f0, f1, MatcherConfig(mode="semantic")), mnn_reference(t0, t1, s0, s1, mode="semantic"))
    # an extractor without semantics (N, 0): texture mode works, product explains what to do
    g0, g1 = feats(t0, s0[:, :0]), feats(t1, s1[:, :0])
    assert_same(match_features(g0, g1, MatcherConfig(mode="texture")), mnn_reference(t0, t1, mode="texture"))
    with pytest.raises(InputError, match="texture"):
        match_features(g0, g1)


@pytest.mark.parametrize("dims", [(1, 1), (2, 3), (5, 1), (3, 7)])
def test_tiny_descriptor_sizes(dims):
    """Descriptor sizes 1..7 (torch's CPU int8 GEMM is wrong for K == 1; the matcher pads K)."""
    rng = np.random.default_rng(sum(dims))
    t0, t1, s0, s1 = random_pair(rng, 60, 50, *dims)
    for mode in MODES:
        ref = mnn_reference(t0, t1, s0, s1, mode=mode)
        for approx in APPROX:
            assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(mode=mode, approx=approx)), ref)


def test_extreme_magnitudes_match_reference():
    """Unnormalised descriptors: huge (float32 products overflow) and tiny (products underflow)."""
    rng = np.random.default_rng(12)
    t0, t1, s0, s1 = clustered_pair(rng, 80, 70)
    for scale in (1e17, 1e-18, 300.0):
        a, b = t0 * np.float32(scale), t1 * np.float32(scale)
        ref = mnn_reference(a, b, s0, s1)
        assert len(ref) > 10
        for approx in APPROX:
            assert_same(mnn_match(a, b, s0, s1, MatcherConfig(approx=approx)), ref)


def test_huge_finite_values_are_not_mistaken_for_nan():
    """Rows whose float32 sum overflows are finite and take part (the reference says so too)."""
    rng = np.random.default_rng(13)
    t0, t1, s0, s1 = clustered_pair(rng, 60, 50)
    t0 = t0.copy()
    t0[4] = 3e37                                        # sum over the row overflows float32
    ref = mnn_reference(t0, t1, s0, s1)
    assert_same(mnn_match(t0, t1, s0, s1), ref)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(fast=False)), ref)


def test_auto_path_by_size_and_cpu(monkeypatch):
    """"auto" on CPU: small problems go to the exact path (or, with numba, single pairs up to 1536² to the
    float32 screen), larger ones to the fast path with the first stage this CPU does best (bf16 with AMX,
    int8 with VNNI, else fp32); results equal the definition either way."""
    import semcond_core.matching as mm

    rng = np.random.default_rng(11)
    small = clustered_pair(rng, 200, 180)
    big = clustered_pair(rng, 1600, 1500)
    used = []
    real_fast = mm._fast_core

    def spy(A, B, seg, chunk, approx, threads=1, preps=None, **kw):
        used.append(mm._resolve_approx(approx, A[0].device))
        return real_fast(A, B, seg, chunk, approx, threads, preps, **kw)

    monkeypatch.setattr(mm, "_fast_core", spy)
    assert_same(mnn_match(*small), mnn_reference(*small))
    assert used == []                                     # 200 × 180: exact (or the float32 screen)
    assert_same(mnn_match(*big), mnn_reference(*big))
    want = mm.cpu_first_stage(mm._cpu_flags())
    assert used == [want]
    assert_same(mnn_match(*small, config=MatcherConfig(approx="fp32")), mnn_reference(*small))
    assert used == [want, "fp32"]                         # an explicit first stage is always honoured


def test_cpu_first_stage_by_flags():
    """int8 GEMMs only where VNNI makes them fast: without it (AVX2 only, e.g. AMD Zen 3) they were 20× slower
    than fp32, so such a CPU gets fp32."""
    import semcond_core.matching as mm

    assert mm.cpu_first_stage(frozenset({"avx2", "avx512f", "avx512_vnni", "amx_bf16", "amx_tile"})) == "bf16"
    assert mm.cpu_first_stage(frozenset({"avx2", "avx512f", "avx512_vnni", "avx512_bf16"})) == "int8"   # Zen 4
    assert mm.cpu_first_stage(frozenset({"avx2", "avx_vnni"})) == "int8"                                # Alder Lake
    assert mm.cpu_first_stage(frozenset({"avx2", "fma", "f16c"})) == "fp32"                              # Zen 3
    assert mm.cpu_first_stage(frozenset()) == "fp32"


def test_config_device_moves_numpy_inputs():
    rng = np.random.default_rng(12)
    t0, t1, s0, s1 = clustered_pair(rng, 120, 110)
    assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(device="cpu")), mnn_reference(t0, t1, s0, s1))
    f0, f1 = feats(t0, s0), feats(t1, s1)
    assert_same(match_one_to_many(f0, [f1, f1], MatcherConfig(device="cpu"))[1], mnn_reference(t0, t1, s0, s1))
    if torch.cuda.is_available():
        assert_same(mnn_match(t0, t1, s0, s1, MatcherConfig(device="cuda")), mnn_reference(t0, t1, s0, s1))
