"""Exactness with tiny-but-nonzero descriptor rows (issue #12, session 9b): rows whose entries are so small
that their float32 squares underflow (2^-80), denormal entries (2^-130), mixed with normal rows, in the
texture and in the semantic branch, on the query and on the reference side, with exact ties and near-ties
planted so that a rigorous-looking but wrong error bound changes the matches — every first stage and route
must still equal :func:`mnn_reference`. Also the bounds themselves: every norm bound the matcher computes
is >= the float64 norm of its row, and the certificate's bound of a float32 GEMM entry
(``γ_D·‖a‖‖b‖`` from those norm bounds) covers the entry's true error even where the GEMM's products are
subnormal or flushed to zero (bf16 GEMMs on AMX flush: checked). No timing here."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import semcond_core.match_kernels as mk
import semcond_core.matching as mm
from semcond_core.matching import APPROX, MatcherConfig, mnn_match, mnn_reference
from test_matching import assert_same

TINY = (2.0 ** -80, 2.0 ** -130)   # squares underflow float32 (to 0); denormal entries


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def planted(rng, tiny_branch: str, scale: float, dt: int = 64, ds: int = 152, groups: int = 12, per: int = 5,
            n_rows: int = 40, n_cols: int = 40):
    """(t0, t1, s0, s1): ``n_rows`` normal query rows (texture entries all < 0, semantic all > 0, so their
    C_f with the planted columns is negative), ``n_cols`` normal random columns, and per group one query row
    whose ``tiny_branch`` descriptor is ``scale`` × a normal one, facing ``per`` planted columns. Half of the
    groups plant exact ties: the row's texture is constant, the columns' textures are permutations of one
    positive vector (equal exact C_t, different float32 roundings in any GEMM order) and share one semantic
    vector. The other half plant near-ties: columns ``v + 1e-3·noise`` (int8/bf16 first stages misorder
    them). The semantic vectors of a group live on the group's own coordinate block, so a tiny row's best
    columns are its group's and each planted column's best row is its group's tiny row."""
    blk = ds // groups
    t0 = [-np.abs(rng.standard_normal((n_rows, dt)))]
    s0 = [np.abs(rng.standard_normal((n_rows, ds)))]
    t1 = [rng.standard_normal((n_cols, dt))]
    s1 = [rng.standard_normal((n_cols, ds))]
    for g in range(groups):
        sem = np.zeros(ds)
        sem[g * blk:(g + 1) * blk] = 0.5 + rng.random(blk)
        v = 0.5 + rng.random(dt)
        if g % 2 == 0:                                        # exact ties
            row_t = np.ones(dt)
            cols_t = np.stack([rng.permutation(v) for _ in range(per)])
            cols_s = np.repeat(sem[None], per, 0)
        else:                                                 # near-ties
            row_t = 0.5 + rng.random(dt)
            cols_t = v[None] + 1e-3 * rng.standard_normal((per, dt))
            cols_s = sem[None] + 1e-3 * np.abs(rng.standard_normal((per, ds))) * (sem[None] > 0)
        t0.append(row_t[None])
        s0.append(sem[None])
        t1.append(cols_t)
        s1.append(cols_s)
    t0, t1, s0, s1 = (np.concatenate(x) for x in (t0, t1, s0, s1))
    t0, t1, s0, s1 = (_unit(x) for x in (t0, t1, s0, s1))
    tiny = slice(n_rows, None)
    x = t0 if tiny_branch == "texture" else s0
    x[tiny] = (x[tiny].astype(np.float64) * scale).astype(np.float32)
    return t0, t1, s0, s1


CASES = [(b, s) for b in ("texture", "semantic") for s in TINY]


@pytest.mark.parametrize("tiny_branch,scale", CASES)
@pytest.mark.parametrize("approx", APPROX)
@pytest.mark.parametrize("swap", [False, True])
def test_tiny_rows_match_reference(tiny_branch, scale, approx, swap):
    rng = np.random.default_rng(int(1e6 * np.log2(scale)) % 1000 + (tiny_branch == "semantic"))
    t0, t1, s0, s1 = planted(rng, tiny_branch, scale)
    if swap:                                                  # the tiny rows on the reference side
        t0, t1, s0, s1 = t1, t0, s1, s0
    ref = mnn_reference(t0, t1, s0, s1)
    got = mnn_match(t0, t1, s0, s1, MatcherConfig(approx=approx))
    assert_same(got, ref)
    if tiny_branch == "texture" or scale > 2.0 ** -100:       # (C_f of a denormal semantic row: ~0, no pairs)
        assert len(ref) >= 12                                 # the planted groups take part


@pytest.mark.parametrize("tiny_branch,scale", CASES)
def test_tiny_rows_screen_route(tiny_branch, scale):
    """``_screen_core`` (float32 GEMMs + certificate from ``_Fp32Branch``'s norm bounds), called directly."""
    if not mk.available():
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(5 + (tiny_branch == "semantic"))
    t0, t1, s0, s1 = planted(rng, tiny_branch, scale)
    ref = mnn_reference(t0, t1, s0, s1)
    A = [torch.from_numpy(t0), torch.from_numpy(s0)]
    B = [torch.from_numpy(t1), torch.from_numpy(s1)]
    (i, j, sc), = mm._screen_core(A, B, [(0, len(t1))])
    np.testing.assert_array_equal(i, ref.idx0)
    np.testing.assert_array_equal(j, ref.idx1)
    np.testing.assert_array_equal(sc, ref.scores)


def _rows(rng) -> np.ndarray:
    """Rows of every magnitude the matcher may see: normal, tiny, denormal, mixed within a row, zero."""
    D = 152
    base = rng.standard_normal((8, D))
    rows = [base[k] * s for k, s in enumerate((1.0, 2.0 ** -60, 2.0 ** -75, 2.0 ** -80, 2.0 ** -100,
                                                2.0 ** -126, 2.0 ** -135, 2.0 ** -149))]
    mixed = base[0] * 2.0 ** -140
    mixed[:3] = (1e-20, -3e-25, 2.0 ** -128)
    rows += [mixed, np.zeros(D)]
    return np.stack(rows).astype(np.float32)


def test_every_norm_bound_covers_the_float64_norm():
    X = _rows(np.random.default_rng(1))
    t = torch.from_numpy(X)
    true = np.linalg.norm(X.astype(np.float64), axis=1)
    n, g, e = (v.numpy() for v in mm._side_norms(t, None))
    assert (n >= true).all() and (g >= true).all()
    Xq = t.to(torch.bfloat16)
    resid = Xq.float() - t
    n, g, e = (v.numpy() for v in mm._side_norms(t, resid))
    r_true = np.linalg.norm(resid.double().numpy(), axis=1)
    assert (n >= true).all() and (e >= r_true).all() and (g >= np.linalg.norm(Xq.double().numpy(), axis=1)).all()
    q8, scale, (n, g, e) = mm._quantize_int8(t)
    xq = q8.double() * scale.double()[:, None]
    assert (n.numpy() >= true).all() and (g.numpy() >= np.linalg.norm(xq.numpy(), axis=1)).all()
    assert (e.numpy() >= np.linalg.norm((xq - t.double()).numpy(), axis=1)).all()
    if mk.available():
        _, (n, g, e) = mm._bf16_side(t)
        assert (n.numpy() >= true).all() and (e.numpy() >= r_true).all()
        k = mk.kernels()
        f = 1 + 2 * X.shape[1] * 2.0 ** -24 + 1e-6
        assert (k["norm_bounds"](X, f) >= true).all()
        na, nb, sa, sb = k["norms_sides_par"](X, X, X, X, f, f, True, 2)
        for v in (na, nb, sa, sb):
            assert (v >= true).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_gemm_entry_bound_holds_with_subnormal_products(dtype):
    """|fl(a·b) − a·b| <= γ·ā·b̄ (ā, b̄ the matcher's norm bounds; γ the GEMM's relative bound: γ_D for
    float32, the bf16 branch's ``extra`` for bf16 inputs already in bf16) for rows whose products are
    subnormal or flushed (AMX bf16 GEMMs flush subnormal products and results to zero)."""
    X = _rows(np.random.default_rng(2))
    Y = np.abs(_rows(np.random.default_rng(3)))
    D = X.shape[1]
    if dtype == torch.bfloat16:                               # inputs exactly bf16: no residual
        X = torch.from_numpy(X).to(dtype).float().numpy()
        Y = torch.from_numpy(Y).to(dtype).float().numpy()
        gamma = (2.0 ** -8 + mm._gamma(D)) * (1 + 2.0 ** -8)
    else:
        gamma = mm._gamma(D)
    G = torch.mm(torch.from_numpy(X).to(dtype), torch.from_numpy(Y).to(dtype).T).double().numpy()
    exact = X.astype(np.float64) @ Y.astype(np.float64).T
    na, _, _ = mm._side_norms(torch.from_numpy(X), None)
    nb, _, _ = mm._side_norms(torch.from_numpy(Y), None)
    bound = gamma * na.numpy()[:, None] * nb.numpy()[None, :]
    assert (np.abs(G - exact) <= bound).all()


@pytest.mark.parametrize("tiny_branch", ["texture", "semantic"])
def test_tiny_rows_one_to_many_with_prepared_references(tiny_branch):
    """The node's call: read-only references (their bf16 blocks and norm bounds prepared once,
    ``semcond_core.match_refs``), tiny rows on the query side and in a reference, equal to the reference
    definition per image."""
    from semcond_core.matching import match_one_to_many
    from semcond_core.types import Features

    def feat(t, s):
        t, s = np.ascontiguousarray(t), np.ascontiguousarray(s)
        t.setflags(write=False)
        s.setflags(write=False)
        return Features(np.zeros((len(t), 2), np.float32), np.ones(len(t), np.float32), t, s, (640, 480))
    rng = np.random.default_rng(11 + (tiny_branch == "semantic"))
    t0, t1, s0, s1 = planted(rng, tiny_branch, TINY[0])
    u0, u1, v0, v1 = planted(rng, tiny_branch, TINY[0])
    q = feat(t0, s0)
    refs = [feat(t1, s1), feat(u0, v0)]                       # the second: tiny rows on the reference side
    for _ in range(2):                                        # (the second call reads the prepared blocks)
        got = match_one_to_many(q, refs)
        for m, r in zip(got, refs, strict=True):
            assert_same(m, mnn_reference(t0, r.desc_texture, s0, r.desc_semantic))


def test_descriptors_wider_than_the_derivation_are_refused():
    """The NORM_FLOOR derivation covers D <= 2^20: one dimension more is a clear InputError, not silent matches."""
    from semcond_core.errors import InputError
    rng = np.random.default_rng(0)
    wide = _unit(rng.standard_normal((2, mk.MAX_DIM + 1)))
    with pytest.raises(InputError, match="at most 1048576 dimensions"):
        mnn_match(wide, wide, config=MatcherConfig(mode="texture"))


def test_the_width_limit_is_the_only_refusal(monkeypatch):
    """At the limit the matcher answers (equal to the reference); one above it, it refuses."""
    from semcond_core.errors import InputError
    monkeypatch.setattr(mk, "MAX_DIM", 16)
    rng = np.random.default_rng(1)
    a, b = _unit(rng.standard_normal((9, 16))), _unit(rng.standard_normal((11, 16)))
    cfg = MatcherConfig(mode="texture")
    assert_same(mnn_match(a, b, config=cfg), mnn_reference(a, b, mode="texture"))
    with pytest.raises(InputError, match="at most 16 dimensions"):
        mnn_match(np.pad(a, ((0, 0), (0, 1))), np.pad(b, ((0, 0), (0, 1))), config=cfg)
