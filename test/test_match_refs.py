"""Prepared map images (semcond_core.match_refs): the one-vs-many matcher gives the same matches with
them as without, and only read-only features are prepared."""
from __future__ import annotations

import numpy as np
import pytest

import semcond_core.match_refs as mr
import semcond_core.matching as mm
from semcond_core.matching import MatcherConfig, match_one_to_many, mnn_reference
from semcond_core.types import Features


def feats(t: np.ndarray, s: np.ndarray) -> Features:
    return Features(np.zeros((len(t), 2), np.float32), np.ones(len(t), np.float32), t, s, (640, 480))


def unit(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def assert_same(a, b) -> None:
    np.testing.assert_array_equal(a.idx0, b.idx0)
    np.testing.assert_array_equal(a.idx1, b.idx1)
    np.testing.assert_array_equal(a.scores, b.scores)


@pytest.fixture(autouse=True)
def _fresh_cache():
    mr.clear()
    yield
    mr.clear()


@pytest.mark.parametrize("approx", ["auto", "bf16", "int8", "fp32"])
def test_prepared_refs_give_the_same_matches(approx):
    rng = np.random.default_rng(3)
    q_t, q_s = unit(rng, 900, 64), unit(rng, 900, 40)
    refs = []
    for n in (301, 64, 517, 33):
        t, s = unit(rng, n, 64), unit(rng, n, 40)
        t[:20] = q_t[:20] + 1e-3 * unit(rng, 20, 64)        # some true matches and near-ties
        s[:20] = q_s[:20]
        refs.append((t, s))
    refs[2][0][5] = np.nan                                    # a non-finite row in a map image
    q = feats(q_t, q_s)
    cfg = MatcherConfig(approx=approx)
    plain = match_one_to_many(q, [feats(t.copy(), s.copy()) for t, s in refs], cfg)
    frozen = [mr.freeze(feats(t.copy(), s.copy())) for t, s in refs]
    assert all(mr.cacheable(f) for f in frozen)
    first = match_one_to_many(q, frozen, cfg)
    again = match_one_to_many(q, frozen[::-1], cfg)          # from the cache, in another order
    for p, f, g, (t, s) in zip(plain, first, again[::-1], refs):
        assert_same(p, f)
        assert_same(p, g)
        assert_same(p, mnn_reference(q_t, t, q_s, s))


def test_only_read_only_features_are_prepared(monkeypatch):
    rng = np.random.default_rng(4)
    q = feats(unit(rng, 700, 32), unit(rng, 700, 16))
    writable = feats(unit(rng, 800, 32), unit(rng, 800, 16))
    frozen = mr.freeze(feats(unit(rng, 800, 32), unit(rng, 800, 16)))
    built = []
    real = mr.PreparedReference.__init__

    def spy(self, idx1, B):
        built.append(len(idx1))
        real(self, idx1, B)
    monkeypatch.setattr(mr.PreparedReference, "__init__", spy)
    assert not mr.cacheable(writable)
    for _ in range(3):
        match_one_to_many(q, [writable, frozen])
    assert built == [800]                                    # once, and only the read-only one
    with pytest.raises(ValueError):
        frozen.desc_texture[0, 0] = 1.0                      # it cannot change under the cache


def test_prepared_blocks_equal_the_concatenated_layout():
    """The bf16 first stage reads the same B̃ᵀ and norm bounds from the prepared blocks as from padding and
    converting the concatenation."""
    import torch

    rng = np.random.default_rng(5)
    parts = [torch.from_numpy(unit(rng, n, 24)) for n in (40, 64, 7)]
    preps = [mr.PreparedReference(torch.arange(len(p)), [p]) for p in parts]
    blocks = [p.bf16_block(0, mm._side_norms) for p in preps]
    widths = [-(-len(p) // 32) * 32 for p in parts]
    Bp = torch.zeros((sum(widths), 24))
    pos = 0
    for p, w in zip(parts, widths):
        Bp[pos:pos + len(p)] = p
        pos += w
    want = mm._Bf16Branch(torch.zeros((16, 24)), Bp)
    got = torch.cat([b[0] for b in blocks], dim=1)
    assert torch.equal(got.view(torch.int16), want.bT.view(torch.int16))
    for c in range(3):
        assert torch.equal(torch.cat([b[1][c] for b in blocks]), mm._side_norms(Bp, Bp.to(torch.bfloat16).float()
                                                                               .sub_(Bp))[c])


def test_cache_is_bounded_and_identity_checked(monkeypatch):
    monkeypatch.setattr(mr, "_CACHE", mr._Cache(2))
    rng = np.random.default_rng(6)
    q = feats(unit(rng, 600, 16), unit(rng, 600, 8))
    fs = [mr.freeze(feats(unit(rng, 700, 16), unit(rng, 700, 8))) for _ in range(3)]
    for f in fs:
        match_one_to_many(q, [f])
    assert len(mr._CACHE._d) == 2
    del fs[0]                                                # a dead entry never answers for a new object
    g = mr.freeze(feats(unit(rng, 700, 16), unit(rng, 700, 8)))
    assert_same(match_one_to_many(q, [g])[0], mnn_reference(q.desc_texture, g.desc_texture, q.desc_semantic,
                                                            g.desc_semantic))


def test_prepare_references_ahead_of_the_first_query(monkeypatch):
    """prepare_references (the node's warm-up) builds what the first query would: the query then prepares
    nothing, and its matches are the unprepared ones."""
    from semcond_core.matching import prepare_references

    rng = np.random.default_rng(7)
    q = feats(unit(rng, 900, 32), unit(rng, 900, 16))
    refs = [mr.freeze(feats(unit(rng, n, 32), unit(rng, n, 16))) for n in (400, 500, 300)]
    writable = feats(unit(rng, 200, 32), unit(rng, 200, 16))
    assert prepare_references(refs + [writable]) == 3
    built = []
    real = mr.PreparedReference.__init__
    monkeypatch.setattr(mr.PreparedReference, "__init__", lambda self, *a: built.append(1) or real(self, *a))
    got = match_one_to_many(q, refs)
    assert built == []
    for g, r in zip(got, refs, strict=True):
        assert_same(g, mnn_reference(q.desc_texture, r.desc_texture, q.desc_semantic, r.desc_semantic))
