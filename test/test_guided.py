"""Whole-map guided scoring (semcond_core.guided) and the verifier's rule built on it, by hand."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.guided import GuidedConfig, GuidedScore, MapPoints, pairs_within, guided_score
from semcond_core.types import Camera, Features, Pose
from semcond_core.verification import Hypothesis, VerificationConfig, Verifier

CAM = Camera("PINHOLE", 640, 480, (500.0, 500.0, 319.5, 239.5))


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _points():
    """Four points 5 m in front of the origin camera (looking +z), each seen from the origin; point 3 is
    seen only from far off to the side (x = +10 m), so it is not predicted visible from the origin."""
    xyz = np.array([[0, 0, 5], [1, 0, 5], [0, 1, 5], [-1, 0, 5]], float)
    dt = np.eye(4, 8, dtype=np.float32)              # orthonormal texture descriptors
    ds = np.eye(4, 3, dtype=np.float32) * 0 + 1.0    # one semantic class for all: C_s = 1
    cams = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [10, 0, 5]], float)
    ray = cams - xyz
    dist = np.linalg.norm(ray, axis=1)
    return MapPoints(xyz, dt, ds, np.arange(4), ray / dist[:, None], dist)


def _query(desc_rows, pixels):
    n = len(pixels)
    dt = np.zeros((n, 8), np.float32)
    for i, r in enumerate(desc_rows):
        dt[i] = _unit(r)
    return Features(np.asarray(pixels, np.float32), np.ones(n, np.float32), dt,
                    np.ones((n, 3), np.float32) / np.sqrt(3), (640, 480))


def testpairs_within_is_brute_force():
    rng = np.random.default_rng(0)
    uv, kp = rng.uniform(0, 60, (50, 2)), rng.uniform(0, 60, (70, 2))
    a, b = pairs_within(uv, kp, 4.0)
    d = np.linalg.norm(uv[:, None] - kp[None], axis=2)
    assert sorted(zip(a.tolist(), b.tolist())) == sorted(zip(*np.nonzero(d <= 4.0)))


def test_guided_score_counts_matches_and_contradictions_by_hand():
    pts = _points()
    proj = [CAM.project(p[None])[0] for p in pts.xyz]       # (319.5, 239.5), (419.5, 239.5), (319.5, 339.5), …
    # keypoint 0 sits on point 0 and looks like it (C_f = C_t · C_s = 1 · 1); keypoint 1 sits 2 px from
    # point 1 but looks like point 2 (C_t = 0): a contradiction; point 2 has no keypoint near: no evidence;
    # keypoint 2 sits on point 3, which is not predicted visible (only seen from the side).
    f = _query([[1, 0, 0, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0, 0, 0]],
               [proj[0], proj[1] + [2.0, 0.0], proj[3]])
    s = guided_score(Pose.identity(), CAM, f, pts, GuidedConfig())
    assert (s.predicted, s.matched, s.keypoints, s.contradicted) == (3, 1, 1, 1)
    assert s.contradiction_rate == pytest.approx(0.5)
    # a pose 1 m to the side: point 0 lands 100 px away from keypoint 0, point 3 is still unseen from there
    shifted = Pose(np.eye(3), np.array([-1.0, 0.0, 0.0]))
    s2 = guided_score(shifted, CAM, f, pts, GuidedConfig())
    # point 0 now lands on keypoint 2 and point 1 on keypoint 0, neither looks like them (C_t = 0)
    assert (s2.predicted, s2.matched, s2.contradicted) == (3, 0, 2)
    # distance out of range: from 20 m away nothing is predicted visible (scale ratio 4 > 2)
    far = Pose(np.eye(3), np.array([0.0, 0.0, 15.0]))
    assert guided_score(far, CAM, f, pts, GuidedConfig()).predicted == 0


def _hyp(x: float, support: int) -> Hypothesis:
    return Hypothesis(Pose(np.eye(3), np.array([x, 0.0, 0.0])), support, f"h{x}")


@pytest.mark.parametrize("win,rival,rates,accepted", [
    (400, 100, (0.3, 0.0), True),       # rival below 1/3 of the support: ignored whatever the map says
    (400, 200, (0.01, 0.05), True),     # margin 2 in support and the map contradicts the rival more
    (400, 200, (0.01, 0.0), False),     # margin 2 but the rival fits the whole map better: ambiguous
    (400, 380, (0.01, 0.10), True),     # near-tie in support, the map clearly contradicts the rival
    (400, 380, (0.06, 0.10), False),    # … but not twice as often as the winner
    (400, 380, (0.0, 0.05), False),     # … or not often enough (< 0.08)
    # repeated-track frame 47 (recorded): a pose 0.8 m / 90 deg off won 310 to 172 over the true one on the
    # 1.5x margin because the map contradicted the true pose at 1 of 82 points and the wrong one at 1 of 291:
    # neither is contradicted (< 0.02), so the margin is no evidence
    (310, 172, (1 / 291, 1 / 82), False),
    (310, 172, (1 / 291, 0.05), True),  # … the margin counts once the map does contradict the rival
])
def test_refusal_rule(win, rival, rates, accepted):
    w, r = _hyp(0.0, win), _hyp(1.0, rival)
    table = {0.0: rates[0], 1.0: rates[1]}

    def guided(pose: Pose) -> GuidedScore:
        c = int(round(1000 * table[float(pose.t[0])]))
        return GuidedScore(predicted=1000, matched=1000 - c, keypoints=1000 - c, contradicted=c)

    reason = Verifier(VerificationConfig())._refusal(w, [r], guided)
    assert (reason == "") == accepted


def _weighed(rates, supports=(400, 380, 100)):
    from semcond_core.verification import WeighedHypothesis

    return tuple(WeighedHypothesis(Pose(np.eye(3), np.array([float(i), 0.0, 0.0])), s, f"h{i}",
                                   near=400 < 3 * s, contradiction_rate=r if 400 < 3 * s else None)
                 for i, (s, r) in enumerate(zip(supports, rates)))


@pytest.mark.parametrize("index,rates,accepted", [
    (1, (0.02, 0.03, 0.0), True),    # the runner-up, about as (un)contradicted as the best: may be picked
    (0, (0.02, 0.03, 0.0), True),
    (1, (0.02, 0.10, 0.0), False),   # the whole map clearly contradicts the picked place (≥ 0.08 and ≥ 2x)
    (2, (0.02, 0.03, 0.0), False),   # below 1/3 of the best's support: never picked
    (5, (0.02, 0.03, 0.0), False),   # not a place
])
def test_a_callers_choice_needs_a_near_place_the_map_does_not_contradict(index, rates, accepted):
    from semcond_core.verification import Choice

    why = Verifier(VerificationConfig())._chosen(Choice(index, "test"), _weighed(rates))
    assert (why == "") == accepted, why


def test_places_group_agreeing_hypotheses():
    hyps = [_hyp(0.0, 400), _hyp(0.1, 390), _hyp(1.0, 380), _hyp(1.05, 100)]
    places = Verifier(VerificationConfig())._places(hyps)
    assert [[h.support for h in pl] for pl in places] == [[400, 390], [380, 100]]


def test_twins_are_look_alikes_elsewhere_not_duplicates_of_the_same_point():
    # points 0 and 1 look the same and lie 1 m apart (a repeated poster, seen from 5 m): twins; point 2 is
    # a duplicate of point 0's look 1 cm from it (the same surface point triangulated twice): not a twin of
    # it, but of point 1; point 3 looks like nothing else
    xyz = np.array([[0, 0, 5], [1, 0, 5], [0.01, 0, 5], [0, 1, 5]], float)
    dt = np.array([[1, 0], [1, 0], [1, 0], [0, 1]], np.float32)
    ray = -xyz
    dist = np.linalg.norm(ray, axis=1)
    pts = MapPoints(xyz, dt, np.ones((4, 1), np.float32), np.arange(4), ray / dist[:, None], dist)
    assert pts.twins(0.8, 0.1).tolist() == [True, True, True, False]
    assert pts.twins(0.8, 0.5).tolist() == [False, False, False, False]   # 1 m < 0.5 x 5 m: not elsewhere
    pts3 = MapPoints(xyz[[0, 2, 3]], dt[[0, 2, 3]], np.ones((3, 1), np.float32), np.arange(3),
                     ray[[0, 2, 3]] / dist[[0, 2, 3], None], dist[[0, 2, 3]])
    assert pts3.twins(0.8, 0.1).tolist() == [False, False, False]


def test_twins_of_some_rows_equal_the_whole_index_and_compute_only_those_rows():
    rng = np.random.default_rng(3)
    base = rng.standard_normal((20, 64)).astype(np.float32)
    dt = np.concatenate([base, base + 0.01 * rng.standard_normal((20, 64)).astype(np.float32),
                         rng.standard_normal((10, 64)).astype(np.float32)])       # 20 look-alike pairs + 10 loners
    xyz = np.concatenate([rng.uniform(-1, 1, (20, 3)), rng.uniform(-1, 1, (20, 3)) + [3, 0, 0],
                          rng.uniform(-1, 1, (10, 3))]) + [0, 0, 6]
    ray = -xyz
    dist = np.linalg.norm(ray, axis=1)

    def points():
        return MapPoints(xyz, dt, np.ones((50, 1), np.float32), np.arange(50), ray / dist[:, None], dist)

    whole = points().twins(0.8, 0.1)
    assert whole[:40].all() and not whole[40:].any()
    lazy = points()
    rows = np.array([45, 3, 3, 27, 41])
    assert lazy.twins(0.8, 0.1, rows).tolist() == whole[rows].tolist()
    _, done = lazy._twins[(0.8, 0.1)]
    assert np.flatnonzero(done).tolist() == [3, 27, 41, 45]             # only the rows asked for
    assert lazy.twins(0.8, 0.1, block_entries=60).tolist() == whole.tolist()   # the rest, in small blocks


def test_guided_score_counts_the_matched_points_without_a_twin():
    pts = _points()        # orthonormal descriptors: no point has a twin
    proj = [CAM.project(p[None])[0] for p in pts.xyz]
    f = _query([[1, 0, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0, 0]], [proj[0], proj[1]])
    assert guided_score(Pose.identity(), CAM, f, pts).distinct == 2
    twin = MapPoints(np.vstack([pts.xyz, [[5.0, 0, 5]]]), np.vstack([pts.dt, pts.dt[:1]]),
                     np.vstack([pts.ds, pts.ds[:1]]), np.arange(5), np.vstack([[[0, 0, -1.0]]] * 5), np.full(5, 5.0))
    s = guided_score(Pose.identity(), CAM, f, twin)   # point 0 now has a look-alike 5 m away
    assert (s.matched, s.distinct) == (2, 1)


@pytest.mark.parametrize("distinct,matched,refused", [
    (3, 345, True), (14, 345, True), (15, 345, False), (-1, 345, False),
    (6, 6, False),     # few whole-map matches, none of repeated structure (a small image): weak, not ambiguous
    (6, 13, True),     # … most of them repeated
])
def test_a_winner_whose_whole_map_evidence_is_repeated_structure_is_refused(distinct, matched, refused):
    # repeated-track frames 83 / 84 (recorded): the true place's images were not retrieved and a pose one
    # poster period (1 m) off won with 345 / 316 whole-map matched points, of which 12 / 5 have no twin
    win = _hyp(0.0, 400)
    reason = Verifier(VerificationConfig())._repeated_only(
        win, lambda pose: GuidedScore(predicted=600, matched=matched, keypoints=matched, contradicted=0,
                                      distinct=distinct))
    assert bool(reason) == refused, reason
