"""Verification before publishing (semcond_core.verification): the parts by hand, then the real pipeline
on the repeated-structure synthetic scene, where the localizer without verification publishes wrong poses."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from semcond_core.types import Camera, Features, Matches, Pose
from semcond_core.verification import (REFUSAL_KINDS, ImageMatches, VerificationConfig, filter_distinctive,
                                       group_images, merge_best, pose_distance, reprojection_errors, spread)


def test_merge_best_keeps_the_best_candidate_per_keypoint():
    a = ImageMatches(0, np.array([1, 2, 3]), np.array([10, 20, 30]), np.array([0.5, 0.9, 0.4], np.float32))
    b = ImageMatches(1, np.array([2, 3, 4]), np.array([21, 31, 41]), np.array([0.8, 0.6, 0.7], np.float32))
    q, p, s = merge_best([a, b])
    assert q.tolist() == [1, 2, 3, 4] and p.tolist() == [10, 20, 31, 41]
    assert np.allclose(s, [0.5, 0.9, 0.6, 0.7])
    assert len(merge_best([])[0]) == 0


@pytest.mark.parametrize("seed", range(5))
def test_merge_best_equals_the_stable_sort_with_ties_and_repeated_keypoints(seed):
    """The O(M) merge keeps exactly the rows of the stable sort by (keypoint, -score): on a tie the first
    image's candidate (scores drawn from a few values, so ties are frequent; keypoints repeat across images)."""
    from semcond_core.verification import _merge_best_sorted

    rng = np.random.default_rng(seed)
    groups = [ImageMatches(i, rng.choice(200, 80, replace=False), rng.integers(0, 10 ** 6, 80),
                           rng.choice(np.float32([0.5, 0.7, 0.7, 0.9]), 80)) for i in range(6)]
    cat = [np.concatenate([getattr(g, f) for g in groups]) for f in ("q", "pids", "scores")]
    ref = _merge_best_sorted(*cat)
    for got, want in zip(merge_best(groups), ref, strict=True):
        assert np.array_equal(got, want)
    nan = [ImageMatches(0, np.array([0, 0, 1]), np.array([5, 6, 7]), np.float32([np.nan, 0.5, 0.2]))]
    assert [x.tolist() for x in merge_best(nan)[:2]] == [x.tolist() for x in _merge_best_sorted(
        nan[0].q, nan[0].pids, nan[0].scores)[:2]]


def test_filter_distinctive_drops_near_ties_only_when_asked():
    g = ImageMatches(0, np.arange(4), np.arange(4), np.ones(4, np.float32), np.array([0.5, 0.95, 0.9, 1.0]))
    assert len(filter_distinctive([g], None)[0].q) == 4
    assert filter_distinctive([g], 0.9)[0].q.tolist() == [0, 2]


def test_group_images_connected_components():
    shared = {0: {1: 40, 2: 3}, 1: {0: 40, 3: 20}, 2: {0: 3}, 3: {1: 20}, 4: {}}
    comps = sorted(sorted(c) for c in group_images([0, 1, 2, 3, 4], lambda i: shared[i], 15))
    assert comps == [[0, 1, 3], [2], [4]]


def test_pose_distance_reprojection_and_spread_by_hand():
    cam = Camera("PINHOLE", 100, 80, (50.0, 50.0, 50.0, 40.0))
    a = Pose(np.eye(3), np.zeros(3))
    b = Pose(np.eye(3), np.array([0.0, 0.0, -2.0]))        # centre at z = +2
    assert pose_distance(a, b) == pytest.approx((2.0, 0.0))
    X = np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0], [0.0, 0.0, -1.0]])
    err = reprojection_errors(a, np.array([[50.0, 40.0], [61.0, 40.0], [0.0, 0.0]]), X, cam)
    assert err[0] == pytest.approx(0.0) and err[1] == pytest.approx(1.0) and err[2] == np.inf
    assert spread(np.array([[1.0, 1.0], [99.0, 79.0]]), cam) == pytest.approx(2 / 16)


def test_second_best_scores_match_brute_force():
    from semcond_core.matching import second_best_scores

    rng = np.random.default_rng(0)

    def feats(n):
        t = rng.standard_normal((n, 8)).astype(np.float32)
        s = rng.standard_normal((n, 4)).astype(np.float32)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        s /= np.linalg.norm(s, axis=1, keepdims=True)
        return Features(rng.uniform(0, 50, (n, 2)).astype(np.float32), np.ones(n, np.float32), t, s, (50, 50))

    q, r = feats(6), feats(9)
    m = Matches(np.array([0, 3, 5]), np.array([2, 7, 0]), np.zeros(3, np.float32))
    C = (q.desc_texture @ r.desc_texture.T) * (q.desc_semantic @ r.desc_semantic.T)
    for k, (i, j) in enumerate(zip(m.idx0, m.idx1)):
        row = C[i].copy()
        row[j] = -np.inf
        assert second_best_scores(q, r, m)[k] == pytest.approx(row.max(), abs=1e-5)
        far = np.linalg.norm(r.keypoints - r.keypoints[j], axis=1) > 10.0
        assert second_best_scores(q, r, m, exclude_px=10.0)[k] == pytest.approx(
            np.where(far, C[i], -np.inf).max(), abs=1e-5)


def test_config_validation():
    with pytest.raises(ValueError):
        VerificationConfig(min_margin=0.9)
    with pytest.raises(ValueError):
        VerificationConfig(covariance_scale=0)
    with pytest.raises(ValueError):
        VerificationConfig(max_ratio=1.5)
    with pytest.raises(ValueError):
        VerificationConfig(ignore_margin=1.2)
    with pytest.raises(ValueError):
        VerificationConfig(min_contradiction_rate=1.5)
    with pytest.raises(ValueError):
        VerificationConfig(min_rival_contradiction_rate=-0.1)
    with pytest.raises(ValueError):
        VerificationConfig(min_distinct=-1)


# ------------------------------------------------------------------------------------------- real pipeline

#: localized fraction measured with the default verification (README): 16 of 24, 4 of 12 — none wrong (18 and 7
#: before the distinct-evidence rule, which refuses views made of repeated structure only)
MIN_LOCALIZED = {"repeated": 0.65, "repeated-small": 0.3}


@pytest.fixture(scope="module", params=sorted(MIN_LOCALIZED))
def repeated_scene(tmp_path_factory, request):
    """Map of a repeated-structure preset's mapping frames (identical posters along every wall) + its
    queries. ``repeated-small`` has the sparser map where every retrieved image can show the wrong place."""
    import torch

    from semcond_core.datasets.synthetic import load_synthetic
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    torch.set_num_threads(2)
    cache = tmp_path_factory.mktemp("semcond_cache") / "synthetic"
    name = request.param
    train, test = load_synthetic(name, "train", cache=cache), load_synthetic(name, "test", cache=cache)
    out = tmp_path_factory.mktemp(f"{name}_map") / "map"
    settings = MethodSettings(name="conditioned", max_keypoints=1024, reasoning=False)
    build_map(train, out, settings.build(device="cpu"), MapBuildConfig(settings=settings, progress=False))
    loc = Localizer.from_map(out, LocalizerConfig(device="cpu"))
    feats = {im.name: loc.extract(im.load_image()) for im in test}
    yield loc, test, feats, name
    loc.bundle.close()


def _run(loc, test, feats, name: str, verification: VerificationConfig):
    from semcond_core.evaluation import evaluate_localization
    from semcond_core.localization import Localizer

    loc = Localizer(loc.bundle, loc.method, replace(loc.config, verification=verification))
    est, cov, why = {}, {}, {}
    for im in test:
        r = loc.localize_features(feats[im.name], im.camera)
        if r.success:
            est[im.name], cov[im.name] = r.pose, r.covariance
        else:
            why[im.name] = r.reason
    return evaluate_localization(est, {im.name: im.cam_from_world for im in test}, cov, why)


def test_repeated_scene_without_verification_publishes_wrong_poses(repeated_scene):
    m = _run(*repeated_scene, VerificationConfig(enabled=False))
    assert m.localized_fraction == 1.0 and m.wrong_count >= 2       # measured: 3 of 24 / 4 of 12, ~1 m off
    assert m.within_3sigma_fraction < 0.9


def test_repeated_scene_with_verification_has_no_wrong_pose(repeated_scene):
    m = _run(*repeated_scene, VerificationConfig())
    assert m.wrong_count == 0
    assert m.localized_fraction >= MIN_LOCALIZED[repeated_scene[3]]
    assert m.within_3sigma_fraction >= 0.9 and m.recall["0.05m,5deg"] == m.localized_fraction
    assert m.reasons and all(r.split(":")[0] in REFUSAL_KINDS for r in m.reasons.values())
    assert all(r.startswith("ambiguous: ") for r in m.reasons.values())


def test_support_margin_alone_publishes_a_wrong_pose_on_repeated_small(repeated_scene):
    """The whole-map test is what removes the last wrong pose: without it (the rule before) repeated-small
    publishes one ~0.8 m off (measured: frame 6, 344 vs 184 supporting keypoints for the true place)."""
    if repeated_scene[3] != "repeated-small":
        pytest.skip("measured on repeated-small")
    m = _run(*repeated_scene, VerificationConfig(whole_map=False))
    assert m.wrong_count >= 1


def test_refusal_evidence_lists_every_hypothesis_and_the_truth(repeated_scene):
    from benchmarks.bench_verification import explain

    loc, test, feats, _ = repeated_scene
    refused = [im for im in test if not loc.localize_features(feats[im.name], im.camera).success]
    assert refused
    im = refused[0]
    ev = explain(loc, feats[im.name], im.camera, im.cam_from_world)
    assert len(ev) >= 3 and ev[-1]["source"] == "ground truth" and ev[-1]["error_m"] == 0.0
    assert [h["support"] for h in ev[:-1]] == sorted((h["support"] for h in ev[:-1]), reverse=True)
    assert all(0.0 <= h["contradiction_rate"] <= 1.0 and h["map_predicted"] > 0 for h in ev)


#: repeated-track frames the previous default published ~1 m off without a prior (README: 47 lost on support to
#: an uncontradicted place, 83 / 84 had the true place retrieved but in no hypothesis: retrieval_misses.json)
TRACK_WRONG = (47, 83, 84)


def test_repeated_track_frames_once_published_wrong_are_not(repeated_scene, tmp_path_factory):
    """repeated-track is repeated-small's room and map with the test loop at video rate: the same map serves."""
    from semcond_core.datasets.synthetic import load_synthetic

    loc, _, _, name = repeated_scene
    if name != "repeated-small":
        pytest.skip("repeated-track shares repeated-small's map")
    track = load_synthetic("repeated-track", "test", cache=tmp_path_factory.mktemp("track_cache")).images
    frames = [track[i] for i in TRACK_WRONG]
    feats = {im.name: loc.extract(im.load_image()) for im in frames}
    before = _run(loc, frames, feats, name, VerificationConfig(min_rival_contradiction_rate=0.0, min_distinct=0))
    assert before.wrong_count >= 2                    # measured: all three
    now = _run(loc, frames, feats, name, VerificationConfig())
    assert now.wrong_count == 0 and all(r.startswith("ambiguous: ") for r in now.reasons.values())


def _assert_same_results(seq, par, test, feats) -> list[bool]:
    """Every query localized by both localizers: same outcome, reason, inliers, bit-equal pose and covariance."""
    outcomes = []
    for im in test:
        a, b = seq.localize_features(feats[im.name], im.camera), par.localize_features(feats[im.name], im.camera)
        assert (a.success, a.reason, a.num_inliers) == (b.success, b.reason, b.num_inliers), im.name
        if a.success:
            assert np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t), im.name
            assert np.array_equal(a.covariance, b.covariance), im.name
        outcomes.append(a.success)
    return outcomes


def test_threaded_verification_gives_the_sequential_verdicts(repeated_scene):
    """The group PnPs (submitted before the merged PnP), whole-map scores and re-solve on the verifier's
    threads (``threads=2``, the default) give bit-identical results to one thread, on queries where groups
    compete, rivals are scored and groups win; and the group PnPs do run on the pool's threads."""
    import threading

    from semcond_core.localization import Localizer

    loc, test, feats, _ = repeated_scene
    seq = Localizer(loc.bundle, loc.method, replace(loc.config, verification=VerificationConfig(threads=1)))
    par = Localizer(loc.bundle, loc.method, replace(loc.config, verification=VerificationConfig(threads=2)))
    seq._map_points = par._map_points = loc.map_points()
    where: list[str] = []
    solve_pose = par._solve_pose

    def recording(*args, **kwargs):
        where.append(threading.current_thread().name)
        return solve_pose(*args, **kwargs)

    par._solve_pose = recording
    outcomes = _assert_same_results(seq, par, test, feats)
    assert any(outcomes) and not all(outcomes)            # accepted and refused queries both compared
    assert any(n.startswith("semcond-verify") for n in where)


def test_early_leader_work_gives_the_sequential_verdicts(repeated_scene):
    """While group PnPs still run, the caller's thread scores the leading hypothesis on the whole map and submits
    a group leader's re-solve (``_Early``); the verdicts, poses and covariances stay bit-identical to one thread.
    The group PnPs are slowed here so that the waiting path is taken on every query that has groups."""
    import time

    import semcond_core.verification as verification
    from semcond_core.localization import Localizer

    loc, test, feats, _ = repeated_scene
    seq = Localizer(loc.bundle, loc.method, replace(loc.config, verification=VerificationConfig(threads=1)))
    par = Localizer(loc.bundle, loc.method, replace(loc.config, verification=VerificationConfig(threads=2)))
    seq._map_points = par._map_points = loc.map_points()
    solve_pose = par._solve_pose

    def slow_groups(p2d, p3d, camera, final=True):
        if not final:
            time.sleep(0.02)
        return solve_pose(p2d, p3d, camera, final)

    par._solve_pose = slow_groups
    begun: list[str] = []
    begin = verification._Early.begin

    def recording(self, verifier, leader, *args):
        begun.append(leader.source)
        return begin(self, verifier, leader, *args)

    verification._Early.begin = recording
    try:
        _assert_same_results(seq, par, test, feats)
    finally:
        verification._Early.begin = begin
    assert begun and "merged" in begun


def test_whole_map_score_equals_the_reference_on_the_weighed_poses(repeated_scene):
    """guided_score (shared keypoint grid, compiled pair search, mask counts) == guided_score_reference on every
    hypothesis the verifier weighs and on the true pose, real scene."""
    from semcond_core.guided import guided_score, guided_score_reference
    from semcond_core.keypoint_grid import KeypointGrid
    from semcond_core.retrieval import retrieve
    from semcond_core.verification import Candidates, merge_best

    loc, test, feats, _ = repeated_scene
    points, cfg = loc.map_points(), loc.config.verification.guided
    n = 0
    for im in test[:8]:
        f = feats[im.name]
        cand = retrieve(f.global_descriptor, loc.bundle.global_descriptors, loc.config.retrieval_k)
        groups = loc.image_matches(f, cand)
        q, p, _ = merge_best(groups)
        solve = lambda a, b, final: loc._solve_pose(a, b, im.camera, final)  # noqa: E731
        merged = solve(f.keypoints[q].astype(np.float64), loc.bundle.points_xyz(p), True)
        cands = Candidates.of(groups, f.keypoints, loc.bundle.points_xyz)
        hyps = loc.verifier.hypotheses(groups, cands, f.keypoints, im.camera, loc.bundle.points_xyz, solve,
                                       merged[0], loc._shared_points)
        grid = KeypointGrid(np.asarray(f.keypoints, np.float64), cfg.radius_px)
        for pose in [h.pose for h in hyps] + [im.cam_from_world]:
            ref = guided_score_reference(pose, im.camera, f, points, cfg)
            assert guided_score(pose, im.camera, f, points, cfg, grid=grid) == ref, im.name
            assert guided_score(pose, im.camera, f, points, cfg) == ref, im.name
            n += ref.matched > 0
    assert n >= 8


#: repeated-track frame the session-7 default refused although its true place is retrieved (rank 1): the group
#: holding it also holds the neighbouring places and its PnP lands a poster period off, so no hypothesis lies at
#: the true place (benchmarks/results/retrieval_misses.json); the distinct-points second pass adds one, and the
#: same rules accept it. Frame 3 of repeated-small is a view the map explains as well in two places: still refused.
TRACK_WON_BY_DISTINCT = 72


def test_distinct_points_pass_localizes_a_true_place_no_hypothesis_held(repeated_scene, tmp_path_factory):
    from semcond_core.datasets.synthetic import load_synthetic

    loc, test, feats, name = repeated_scene
    if name != "repeated-small":
        pytest.skip("repeated-track shares repeated-small's map")
    im = load_synthetic("repeated-track", "test", cache=tmp_path_factory.mktemp("track_cache2")).images[
        TRACK_WON_BY_DISTINCT]
    f = {im.name: loc.extract(im.load_image())}
    before = _run(loc, [im], f, name, VerificationConfig(distinct_pass=False))
    assert before.localized_fraction == 0 and before.reasons[im.name].startswith("ambiguous: ")
    now = _run(loc, [im], f, name, VerificationConfig())
    assert now.localized_fraction == 1 and now.wrong_count == 0
    assert now.errors[0][1] < 0.05


def test_distinct_points_pass_keeps_an_ambiguous_view_refused(repeated_scene):
    loc, test, feats, name = repeated_scene
    if name != "repeated-small":
        pytest.skip("measured on repeated-small")
    im = test[3]
    m = _run(loc, [im], {im.name: feats[im.name]}, name, VerificationConfig())
    assert m.localized_fraction == 0 and m.reasons[im.name].startswith("ambiguous: ")


def test_covisible_retry_localizes_a_view_whose_place_was_thinly_retrieved(repeated_scene):
    """repeated frame 22: the session-7 default (and the distinct-points pass) refuse it, the true place's group among
    the retrieved images too thin for its hypothesis to beat the rival places; localized once more with the 5 map
    images most covisible with the best 3 retrieved, the same rules accept the true pose."""
    loc, test, feats, name = repeated_scene
    if name != "repeated":
        pytest.skip("measured on repeated")
    im = test[22]
    f = {im.name: feats[im.name]}
    before = _run(loc, [im], f, name, VerificationConfig(expand_images=0))
    assert before.localized_fraction == 0 and before.reasons[im.name].startswith("ambiguous: ")
    now = _run(loc, [im], f, name, VerificationConfig())
    assert now.localized_fraction == 1 and now.wrong_count == 0 and now.errors[0][1] < 0.05


def test_covisible_expansion_adds_the_best_images_neighbours(repeated_scene):
    from semcond_core.retrieval import covisible_expansion

    loc = repeated_scene[0]
    top = [0, 5]
    more = covisible_expansion(loc.bundle, top, 4, seeds=1)
    shared = {j: c for j, c in loc.bundle.covisibility(0) if j not in top}
    assert len(more) == min(4, len(shared)) and not set(more.tolist()) & set(top)
    assert [shared[j] for j in more] == sorted(shared.values(), reverse=True)[:len(more)]   # the most shared first
    assert len(covisible_expansion(loc.bundle, top, 0)) == 0


def test_covisible_retry_reuses_the_first_attempts_work_with_the_same_results(repeated_scene):
    """The retry of an ``ambiguous`` query (query_reuse): only the added images are matched, groups of the same
    images keep their PnP, and every result — outcome, reason, inliers, pose and covariance bit for bit — is the
    one of a localizer that recomputes everything (the retry without the shared state)."""
    from semcond_core.localization import Localizer

    loc, test, feats, _ = repeated_scene
    locs, matched, groups = {}, {}, {}
    for k in ("fresh", "shared"):
        lo = locs[k] = Localizer(loc.bundle, loc.method, loc.config)
        lo._map_points = loc.map_points()
        matched[k], groups[k] = [], []
        image_matches, submit = lo.image_matches, lo.verifier.pool.submit
        lo.image_matches = lambda f, c, ratio=False, m=matched[k], im=image_matches: \
            m.extend(int(i) for i in c) or im(f, c, ratio)
        lo.verifier.pool.submit = lambda fn, *a, g=groups[k], sub=submit, **kw: \
            g.append(fn.__name__ == "_group_solve") or sub(fn, *a, **kw)
    attempt = locs["fresh"]._attempt
    locs["fresh"]._attempt = lambda *a, **k: attempt(*a[:8], reuse=None)      # every attempt from scratch
    outcomes = _assert_same_results(locs["fresh"], locs["shared"], test, feats)
    assert any(outcomes) and not all(outcomes)
    retried = [im for im in test if "expanded" in locs["shared"].localize_features(feats[im.name], im.camera).timings_ms]
    assert retried
    for im in retried:
        for k in locs:
            matched[k].clear()
            groups[k].clear()
            locs[k].localize_features(feats[im.name], im.camera)
        assert len(matched["shared"]) == len(set(matched["shared"])) < len(matched["fresh"])   # none matched twice
        assert sum(groups["shared"]) <= sum(groups["fresh"])
