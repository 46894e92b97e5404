"""2D–3D matching strategies (semcond_core.correspondence) against brute-force definitions, on the session's
synthetic:small map (real XFeat + EfficientNet-Lite0 features, real triangulated points)."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.correspondence import STRATEGIES, CorrespondenceMatcher, best_per_query
from semcond_core.errors import InputError
from semcond_core.localization import Localizer, LocalizerConfig
from semcond_core.mapbundle import MapBundle
from semcond_core.matching import mnn_reference
from semcond_core.retrieval import retrieve

from test_mapping import small_map  # noqa: E402  (the session's map, built once)


@pytest.fixture(scope="module")
def setup(tmp_path_factory, synthetic_small):
    smap = small_map(tmp_path_factory, synthetic_small)
    bundle = MapBundle.load(smap.path)
    feats = smap.method.extract(smap.test[2].load_image())
    from dataclasses import replace

    from semcond_core.retrieval import tiny_image_descriptor

    if feats.global_descriptor is None:
        feats = replace(feats, global_descriptor=tiny_image_descriptor(smap.test[2].load_image()))
    cand = [int(c) for c in retrieve(feats.global_descriptor, bundle.global_descriptors, 4)]
    yield smap, bundle, feats, cand
    bundle.close()


def _with_points(bundle, cand):
    rows, pids, dt, ds = [], [], [], []
    for j in cand:
        p = np.asarray(bundle.point3D_ids(j))
        keep = p >= 0
        f = bundle.features(j)
        pids.append(p[keep])
        dt.append(f.desc_texture[keep])
        ds.append(f.desc_semantic[keep])
    return np.concatenate(pids), np.concatenate(dt), np.concatenate(ds)


def test_union_is_mnn_over_the_keypoints_with_points(setup):
    smap, bundle, feats, cand = setup
    q, p, s = CorrespondenceMatcher(bundle, smap.method, "union")(feats, cand)
    pids, dt, ds = _with_points(bundle, cand)
    ref = mnn_reference(feats.desc_texture, dt, feats.desc_semantic, ds)
    assert len(q) > 100
    np.testing.assert_array_equal(q, ref.idx0)
    np.testing.assert_array_equal(p, pids[ref.idx1])
    np.testing.assert_array_equal(s, ref.scores)


def test_segments_is_per_image_mnn_without_pointless_keypoints(setup):
    smap, bundle, feats, cand = setup
    got = CorrespondenceMatcher(bundle, smap.method, "segments")(feats, cand)
    qs, ps, ss = [], [], []
    for j in cand:
        table = np.asarray(bundle.point3D_ids(j))
        keep = np.flatnonzero(table >= 0)
        f = bundle.features(j)
        m = mnn_reference(feats.desc_texture, f.desc_texture[keep], feats.desc_semantic, f.desc_semantic[keep])
        qs.append(m.idx0)
        ps.append(table[keep][m.idx1])
        ss.append(m.scores)
    want = best_per_query(np.concatenate(qs), np.concatenate(ps), np.concatenate(ss))
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    # segments keeps at least what per_image keeps (the same mutual pairs, minus pointless competitors)
    per_image = CorrespondenceMatcher(bundle, smap.method, "per_image")(feats, cand)
    assert len(got[0]) >= len(per_image[0]) * 0.98


def test_points_uses_one_mean_descriptor_per_point(setup):
    smap, bundle, feats, cand = setup
    q, p, s = CorrespondenceMatcher(bundle, smap.method, "points")(feats, cand)
    pids, dt, ds = _with_points(bundle, cand)
    uniq = np.unique(pids)
    mt = np.stack([dt[pids == u].astype(np.float64).sum(0) for u in uniq])
    ms = np.stack([ds[pids == u].astype(np.float64).sum(0) for u in uniq])
    mt /= np.linalg.norm(mt, axis=1, keepdims=True)
    ms /= np.linalg.norm(ms, axis=1, keepdims=True)
    ref = mnn_reference(feats.desc_texture, mt.astype(np.float32), feats.desc_semantic, ms.astype(np.float32))
    assert len(uniq) < len(pids) and len(q) > 50
    np.testing.assert_array_equal(q, ref.idx0)
    np.testing.assert_array_equal(p, uniq[ref.idx1])
    np.testing.assert_allclose(s, ref.scores, rtol=1e-6)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_localizes(setup, strategy):
    smap, bundle, feats, cand = setup
    loc = Localizer(bundle, smap.method, LocalizerConfig(retrieval_k=4, matching=strategy))
    im = smap.test[2]
    res = loc.localize_features(feats, im.camera)
    assert res.success, res.reason
    c_err = np.linalg.norm(res.pose.center - im.cam_from_world.center)
    assert c_err < 0.05
    q, _, _ = loc.correspondences(feats, cand)
    assert len(np.unique(q)) == len(q)            # one 3D point per query keypoint


def test_bad_strategy_and_pairwise_methods(setup):
    smap, bundle, _, _ = setup
    with pytest.raises(InputError, match="matching strategy"):
        CorrespondenceMatcher(bundle, smap.method, "nearest")

    class Pairwise:
        pairwise_only = True

    assert CorrespondenceMatcher(bundle, Pairwise(), "union").strategy == "per_image"


def test_best_per_query_keeps_the_best_score():
    q = np.array([3, 1, 3, 1, 2])
    p = np.array([10, 11, 12, 13, 14])
    s = np.array([0.5, 0.9, 0.7, 0.2, 0.1], np.float32)
    bq, bp, bs = best_per_query(q, p, s)
    np.testing.assert_array_equal(bq, [1, 2, 3])
    np.testing.assert_array_equal(bp, [11, 14, 12])
    np.testing.assert_array_equal(bs, np.float32([0.9, 0.1, 0.7]))
