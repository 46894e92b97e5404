"""The post-SfM view-graph check (semcond_core/pair_consistency.py) on a real reconstruction.

A map triangulated with the synthetic ground-truth poses (real SIFT features, real pycolmap) agrees with
its verified pairs; a false pair — real keypoints of two images with the correspondences of another pair,
the way a doppelgänger pair is real matches under a wrong relative pose — is contradicted, dropped, and
the count is the evidence the build records.
"""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.mapbundle import MethodSettings
from semcond_core.mapping import MapBuildConfig, build_map
from semcond_core.pair_consistency import (ConsistencyConfig, check_reconstruction, describe_consistency,
                                           refine_view_graph)


@pytest.fixture(scope="module")
def posed(tmp_path_factory, synthetic_small):
    """(sfm dir, keypoints per dataset index, verified inliers by index pair) of a GT-posed map."""
    import pycolmap

    train, _ = synthetic_small
    ds = train
    settings = MethodSettings(name="sift", max_keypoints=1024)
    out = tmp_path_factory.mktemp("consistency") / "map"
    build_map(ds, out, settings.build(device="cpu"),
              MapBuildConfig(settings=settings, pairs="sequential=3", progress=False))
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        ims = sorted(db.read_all_images(), key=lambda im: im.image_id)
        kps = [db.read_keypoints(im.image_id)[:, :2] - 0.5 for im in ims]
        pair_ids, tvgs = db.read_two_view_geometries()
        inliers = {}
        for pid, tvg in zip(pair_ids, tvgs):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            inliers[(a - 1, b - 1)] = np.asarray(tvg.inlier_matches)
    finally:
        db.close()
    assert [im.image_id for im in ims] == list(range(1, len(ims) + 1))
    return out / "sfm", kps, inliers, ds


def _rec(sfm):
    import pycolmap

    return pycolmap.Reconstruction(str(sfm))


def _false_pair(kps, inliers):
    """Image pair that was not verified, given the inlier correspondences of a verified pair."""
    (a, b), m = next(iter(inliers.items()))
    n = len(kps)
    c = next(k for k in range(n - 1, -1, -1) if k not in (a, b) and (min(a, k), max(a, k)) not in inliers)
    m = m[(m[:, 1] < len(kps[c]))]
    return (min(a, c), max(a, c)), (m if a < c else m[:, ::-1])


def test_a_correct_map_agrees_with_its_pairs(posed):
    sfm, kps, inliers, _ = posed
    rep = check_reconstruction(_rec(sfm), kps, inliers, range(1, len(kps) + 1))
    assert rep.num_checked == len(inliers) >= 5 and rep.num_unregistered == 0
    assert rep.num_contradicted == 0 and not rep.suspicious


def test_a_false_pair_is_contradicted_and_dropped(posed):
    sfm, kps, inliers, _ = posed
    fake, m = _false_pair(kps, inliers)
    pairs = {**inliers, fake: m}
    ids = range(1, len(kps) + 1)
    rep = check_reconstruction(_rec(sfm), kps, pairs, ids)
    assert rep.contradicted == (fake,)
    assert rep.contradicted_fraction == pytest.approx(1 / len(pairs))

    calls = []

    def rebuild(dropped):          # the build deletes the pairs from the database and re-runs SfM
        calls.append(tuple(dropped))
        return _rec(sfm)

    res = refine_view_graph(_rec(sfm), kps, pairs, ids, rebuild)
    assert calls == [(fake,)] and res.dropped == (fake,) and res.rounds == 1
    assert res.final.num_contradicted == 0 and res.final.num_checked == len(inliers)
    d = res.to_dict()
    assert d["pairs_contradicted"] == 1 and d["pairs_dropped"] == [list(fake)] and d["agrees"]
    assert "MAY BE WRONG" not in describe_consistency(d)
    res0 = refine_view_graph(_rec(sfm), kps, pairs, ids, rebuild, ConsistencyConfig(max_rounds=0))
    assert res0.rounds == 0 and res0.final.contradicted == (fake,) and len(calls) == 1


def test_many_contradicted_pairs_say_the_map_may_be_wrong(posed):
    """A reconstruction that contradicts more than ``warn_fraction`` of its pairs is flagged."""
    sfm, kps, inliers, _ = posed
    rec = _rec(sfm)
    some = list(inliers)[: max(2, len(inliers) // 2)]
    moved = {}                      # swapped indices: real keypoints, wrong correspondences
    for (a, b), m in inliers.items():
        if (a, b) in some:
            w = m[:, ::-1]
            moved[(a, b)] = w[(w[:, 0] < len(kps[a])) & (w[:, 1] < len(kps[b]))]
    rep = check_reconstruction(rec, kps, {**inliers, **moved}, range(1, len(kps) + 1))
    assert rep.num_contradicted >= len(some) - 1 and rep.suspicious
    res = refine_view_graph(rec, kps, {**inliers, **moved}, range(1, len(kps) + 1), lambda dropped: None)
    assert res.suspicious and "MAY BE WRONG" in describe_consistency(res.to_dict())


def test_a_rebuild_that_loses_images_does_not_replace_a_sound_map(posed):
    sfm, kps, inliers, _ = posed
    fake, m = _false_pair(kps, inliers)
    pairs = {**inliers, fake: m}

    def rebuild_smaller(dropped):
        rec = _rec(sfm)
        rec.deregister_frame(rec.images[1].frame_id)
        return rec

    res = refine_view_graph(_rec(sfm), kps, pairs, range(1, len(kps) + 1), rebuild_smaller)
    assert res.reconstruction.num_reg_images() == len(kps) and res.dropped == (fake,)


def test_benchmark_labels_pairs_with_the_ground_truth(posed):
    """bench sfm-accuracy's pair labels: every pair of a map triangulated with the true poses is real, and
    the precision / recall of dropped pairs are counted against those labels."""
    from benchmarks.bench_sfm_accuracy import pair_labels, view_graph_filter_score

    sfm, _, inliers, ds = posed
    labels = pair_labels(sfm.parent, ds)
    assert len(labels) == len(inliers) and all(labels.values())
    (a, b), *_ = labels
    labels[(a, b)] = False
    score = view_graph_filter_score(labels, {"pairs_dropped": [[b, a], list(next(iter(list(labels)[1:])))]})
    assert score["gt_false_pairs"] == 1 and score["dropped"] == 2 and score["dropped_gt_false"] == 1
    assert score["precision"] == 0.5 and score["recall"] == 1.0
