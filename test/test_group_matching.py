"""Matching group by group with the group PnPs submitted during matching (``semcond_core.group_matching``) gives
bit-identical verdicts, poses and covariances to matching all images at once (``match_ahead="off"``) and to the
sequential path (``threads=1``), also when images get no matches and the covisibility groups change."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_verification import _assert_same_results, repeated_scene  # noqa: E402,F401  (the repeated scenes' maps)

from semcond_core.group_matching import matching_batches  # noqa: E402
from semcond_core.verification import VerificationConfig, Verifier, group_images  # noqa: E402


def _localizer(loc, **verification):
    from semcond_core.localization import Localizer

    out = Localizer(loc.bundle, loc.method, replace(loc.config, verification=VerificationConfig(**verification)))
    out._map_points = loc.map_points()
    return out


class _Spy:
    """Records the jobs submitted during matching and the jobs each ``prepare`` hands to the verification."""

    def __init__(self, loc) -> None:
        self.early: list = []
        self.prepared: list = []
        prepare_group, prepare = loc.verifier.prepare_group, loc.verifier.prepare

        def early(*args, **kwargs):
            out = prepare_group(*args, **kwargs)
            self.early += out
            return out

        def prepared(*args, **kwargs):
            out = prepare(*args, **kwargs)
            self.prepared += out.solves
            return out
        loc.verifier.prepare_group, loc.verifier.prepare = early, prepared

    def taken(self) -> int:
        """Early jobs that a ``prepare`` handed to the verification (the same objects)."""
        return sum(any(p is q for q in self.prepared) for p in self.early)


def test_matching_batches_put_the_best_retrieved_images_group_last():
    links = {1: {2: 40}, 2: {1: 40}, 3: {}, 4: {5: 20}, 5: {4: 20}}
    shared = links.__getitem__
    assert matching_batches([3, 1, 4, 2, 5], shared, 15, "groups") == [[1, 2], [4, 5], [3]]
    assert matching_batches([3, 1, 4, 2, 5], shared, 15, "others") == [[1, 2, 4, 5], [3]]
    assert matching_batches([3, 1, 4, 2, 5], shared, 15, "off") == [[3, 1, 4, 2, 5]]
    assert matching_batches([1, 2], shared, 15, "others") == [[1, 2]]            # one group: one call
    assert matching_batches([4, 5], shared, 30, "groups") == [[5], [4]]        # below min_shared: two groups


@pytest.mark.parametrize("mode", ["others", "groups"])
def test_overlapped_matching_gives_the_verdicts_of_one_matching_call(repeated_scene, mode):
    """Group PnPs submitted during matching, taken by ``prepare``: the same results as ``match_ahead="off"`` (the
    code before) and as one thread; and the early jobs are the ones the verification reads."""
    loc, test, feats, _ = repeated_scene
    ahead = _localizer(loc, match_ahead=mode)
    spy = _Spy(ahead)
    outcomes = _assert_same_results(_localizer(loc, match_ahead="off"), ahead, test, feats)
    assert any(outcomes)
    assert spy.early and spy.taken() == len(spy.early)      # every early job was used, none submitted twice
    _assert_same_results(_localizer(loc, threads=1), ahead, test, feats)


def test_images_without_matches_change_the_groups_with_the_same_verdicts(repeated_scene):
    """Every query loses the matches of one image of a group other than the best-retrieved image's (as if it had
    none): the up-front groups no longer are the groups of the matched images (a group shrinks, splits, or is
    gone, leaving one group — whose early job the verification does not read and which is cancelled); the results
    stay those of one matching call and of one thread on the same matches."""
    from semcond_core.retrieval import retrieve

    loc, test, feats, _ = repeated_scene
    k = loc.config.retrieval_k
    dropped: dict[str, int] = {}
    for im in test:
        cand = [int(c) for c in retrieve(feats[im.name].global_descriptor, loc.bundle.global_descriptors, k)]
        comps = group_images(cand, loc._shared_points, VerificationConfig().min_group_shared)
        others = [c for c in comps if cand[0] not in c]
        if others:
            dropped[im.name] = max(others, key=len)[len(max(others, key=len)) // 2]
    assert dropped

    def without(localizer):
        image_matches = localizer.image_matches
        current: list[str] = [""]

        def matches(features, candidates, ratio=False):
            skip = dropped.get(current[0])
            return [m for m in image_matches(features, candidates, ratio) if m.image != skip]
        localizer.image_matches = matches
        localize = localizer.localize_features

        def localize_features(features, camera, *args, **kwargs):
            current[0] = next(n for n, f in feats.items() if f is features)
            return localize(features, camera, *args, **kwargs)
        localizer.localize_features = localize_features
        return localizer

    ahead = without(_localizer(loc, match_ahead="groups"))
    spy = _Spy(ahead)
    _assert_same_results(without(_localizer(loc, match_ahead="off")), ahead, test, feats)
    _assert_same_results(without(_localizer(loc, threads=1)), ahead, test, feats)
    assert spy.early and spy.taken() <= len(spy.early)


def test_prepare_takes_the_early_jobs_of_the_same_matches_only(repeated_scene):
    """``Verifier.prepare`` reuses a job of ``prepare_group`` exactly when the group's images and match objects are
    the same; a group whose matches are other objects (recomputed) gets its own job."""
    from semcond_core.retrieval import retrieve

    loc, test, feats, _ = repeated_scene
    ver = Verifier(VerificationConfig(threads=1))
    for im in test:
        f = feats[im.name]
        cand = [int(c) for c in retrieve(f.global_descriptor, loc.bundle.global_descriptors, loc.config.retrieval_k)]
        groups = loc.image_matches(f, cand)
        comps = group_images([g.image for g in groups], loc._shared_points, ver.config.min_group_shared)
        if len(comps) < 2:
            continue
        first = [g for g in groups if g.image in comps[0]]
        known: dict = {}

        def solve(a, b, final, camera=im.camera):
            return loc._solve_pose(a, b, camera, final)
        early = ver.prepare_group(first, f.keypoints, loc.bundle.points_xyz, solve, loc._shared_points, known)
        prepared = ver.prepare(groups, f.keypoints, loc.bundle.points_xyz, solve, loc._shared_points, known=known)
        assert early and all(any(p is q for q in prepared.solves) for p in early)
        again = ver.prepare([replace(g) for g in groups], f.keypoints, loc.bundle.points_xyz, solve,
                            loc._shared_points, known=known)
        assert not any(p is q for p in early for q in again.solves)
        assert [p.result() is None for p in prepared.solves] == [p.result() is None for p in again.solves]
        return
    pytest.fail("no query with two covisibility groups")
