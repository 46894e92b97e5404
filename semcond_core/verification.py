"""Verification of a localization before it is published: no confidently wrong pose.

Repeated structure (identical posters, windows, shelves) makes a query keypoint match several map
points equally well; merging all retrieved images' matches then mixes places and PnP may lock onto
the wrong one with many inliers. The stages here, each switchable in :class:`VerificationConfig`:

* **distinctiveness** — ``second-best / best`` product similarity ``C_f`` of each matched query
  keypoint within its map image (:func:`semcond_core.matching.second_best_scores`); matches above
  ``max_ratio`` are dropped as near-ties. Off by default: measured, it removes mostly good matches.
* **competing hypotheses** — the retrieved map images are grouped by covisibility (map images sharing
  3D points); PnP runs per group and on all matches merged; every hypothesis is scored on *all*
  candidate correspondences (a keypoint counts when any of its candidate 3D points reprojects within
  ``support_px``). Hypotheses more than ``agree_m`` / ``agree_deg`` apart and sharing less than
  ``agree_overlap`` of their consistent correspondences (the scale-free test for maps without metric
  scale) disagree. The best-supported hypothesis wins only when every disagreeing one with at least
  ``1/ignore_margin`` of its support is beaten: either by ``min_margin`` in support *and* a whole-map
  contradiction rate higher than the winner's and at least ``min_rival_contradiction_rate`` (a margin over a
  place the map does not contradict is no evidence: both may be the view), or — whatever the supports — by a
  contradiction rate of at least ``min_contradiction_rate`` and ``contradiction_margin`` × the winner's. The
  contradiction rate comes from :func:`semcond_core.guided.guided_score`: the share of the map points predicted visible at
  the pose (from the *whole* map, not only the retrieved images) that land on query keypoints that look
  nothing like them. Otherwise the query is refused as ``ambiguous``: a view that exists in two places
  is not guessed. A winner is also refused as ``ambiguous`` when its whole-map evidence is repeated
  structure: fewer than ``min_distinct`` of the map points it matches lack a *twin* — a look-alike point
  elsewhere in the map (:meth:`semcond_core.guided.MapPoints.twins`) — and they are a minority
  (``min_distinct_fraction``) of its matched points, so another place explains the view as
  well, whether or not that place's images were retrieved. With ``whole_map=False`` only the support margin
  is used (the rule before). The winner is re-solved on its own consistent correspondences.
* **second passes** (the localizer's, same rules): a query refused as ``ambiguous`` is weighed again with one
  more hypothesis from the map's twin-free points (``distinct_pass``, :mod:`semcond_core.distinct_hypothesis`,
  through ``Verifier.verify``'s ``added``) and, still refused, localized once more with ``expand_images`` more map
  images, the covisible neighbours of the best retrieved (:func:`semcond_core.retrieval.covisible_expansion`).
* **geometric sanity** of the winner — inlier spread over the image (``min_spread``, share of a
  4×4 grid of cells holding an inlier), median reprojection residual (``max_median_residual_px``),
  viewing-direction consistency with the map images whose points are inliers
  (``max_view_angle_deg``), and the parallax of the inliers' map points (``min_parallax_deg``, on by default:
  points seen from nearly one direction do not fix their depths, so neither the pose; :mod:`semcond_core.parallax`).
* **camera fit** of the winner — its inliers refined with the focal length free must put it within
  ``focal.max_deviation`` of the camera's, unless they do not determine it (``focal.min_sigmas``); else
  ``camera_mismatch`` (:mod:`semcond_core.focal_check`): a wrong CameraInfo focal length moves the pose, not
  the inlier count.
* **honest covariance** — the Jacobian covariance of the final refinement, plus the focal length's share
  (``focal.prior_sigma``: the camera's focal length right to 2 %, :func:`semcond_core.focal_check.focal_uncertainty`),
  times ``covariance_scale`` (calibrated on the dev scenes, README), further inflated by the runner-up's pull:
  when a disagreeing hypothesis has support ``s2`` against the winner's ``s1`` the covariance grows by
  ``1 + ambiguity_inflation · s2 / s1``; then ``shift shiftᵀ`` is added, the pose shift that the inliers with the
  focal length free (and that prior) point to; and then the map's floor (``consistency``): what the map's own
  images, left out one at a time, disagree with their poses beyond their own uncertainty
  (:mod:`semcond_core.map_consistency`), at the pose's depth — no query is placed in the map's frame better than
  the map's images are.

**Cost**: the group PnPs need neither the merged pose nor each other, so the localizer submits them
(:meth:`Verifier.prepare`) to the verifier's :class:`~semcond_core.solve_pool.SolvePool` (``threads``) before its
merged PnP; the near rivals' whole-map scores and a winning group's re-solve go there as soon as the winner is
known. Results are read in the sequential order: the verdict is bit-identical to ``threads=1``. A caller that waits
computes the pool's unstarted jobs itself, and re-solves the verdict does not read are cancelled
(:mod:`semcond_core.solve_pool`). No group PnP is skipped for its size: a group's support counts all candidates, so a
group of a few matches can propose the deciding pose (``test_verify_group_skip``).

A refusal is ``Verdict(accepted=False, reason=...)`` whose ``reason`` starts with one of
:data:`REFUSAL_KINDS`; the localizer turns it into a failed ``LocalizationResult``. An ``ambiguous``
verdict carries the places it weighed (``Verdict.hypotheses``, :class:`WeighedHypothesis`); a caller's
``choose`` (the node's tracking prior, :meth:`semcond_core.gating.PoseGate.choose`) may pick one of them,
which is then accepted like a winner (``Verdict.disambiguated`` says why) when it is a near place the whole
map does not clearly contradict.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .correspondence import best_per_query
from .evaluation import pose_error
from .focal_check import CameraFit, FocalCheckConfig, camera_fit, mismatch_reason
from .guided import GuidedConfig, GuidedScore
from .map_consistency import ConsistencyConfig
from .pair_evidence import inlier_coverage
from .solve_pool import Pending, SolvePool
from .types import Camera, Pose

log = logging.getLogger(__name__)

#: the first word of every refusal reason (counted per kind in the node's diagnostics)
REFUSAL_KINDS = ("ambiguous", "low_distinctiveness", "low_spread", "high_residual", "view_direction",
                 "low_parallax", "camera_mismatch", "degenerate")


@dataclass(frozen=True)
class VerificationConfig:
    enabled: bool = True
    # distinctiveness (ratio test on C_f within each map image)
    max_ratio: float | None = None        # drop matches with second-best/best above this; None = off
    ratio_exclude_px: float = 4.0         # second best ignores ref keypoints this close to the best one
    # competing hypotheses
    hypotheses: bool = True
    min_group_shared: int = 15            # map images sharing ≥ this many 3D points are one group
    min_group_matches: int = 12           # a group needs this many 2D–3D matches for its own PnP
    hypothesis_max_trials: int = 2000     # RANSAC trials of a group's PnP (no refinement: it is only scored)
    threads: int = 2                      # the group PnPs run on this many threads (solve_pool; 1 = inline),
                                          # submitted before the merged PnP: same hypotheses, in the same order
    refine_hypotheses: bool = False       # … refined (the caller's solve; a rival's whole-map score fits its place)
    extra_images: int = 0                 # map images of retrieval ranks k+1..k+this: hypotheses of their own
                                          # covisibility groups (never merged with the first k's), scored like all
    support_px: float = 6.0               # reprojection error for a keypoint to support a hypothesis
    agree_m: float = 0.25                 # hypotheses closer than this (and agree_deg) agree
    agree_deg: float = 5.0
    agree_overlap: float = 0.5            # … or share this fraction of their consistent correspondences
    min_margin: float = 1.5               # winner support / disagreeing support, with less contradiction
    ignore_margin: float = 3.0            # rivals with less than 1/this of the winner's support are ignored
    whole_map: bool = True                # score the winner and its near rivals against the whole map …
    guided: GuidedConfig = GuidedConfig()  # … with these settings (False: support counts only, as before)
    min_contradiction_rate: float = 0.08  # … a rival the map contradicts this much (and contradiction_margin×
    contradiction_margin: float = 2.0     #     the winner's rate) loses whatever its support
    min_rival_contradiction_rate: float = 0.02  # the support margin wins only over a rival the map contradicts
                                          # at least this much (below it, neither place is contradicted)
    min_distinct: int = 15                # the winner needs this many whole-map matched points without a twin
                                          # (guided.MapPoints.twins) …
    min_distinct_fraction: float = 0.5    # … unless they are at least this share of its matched points (few
                                          # matches, but not of repeated structure: weak evidence, not ambiguous)
    distinct_pass: bool = True            # an ``ambiguous`` refusal is weighed again with one more hypothesis from
                                          # the map's twin-free points (semcond_core.distinct_hypothesis)
    expand_images: int = 5                # … and, still refused, localized once more with this many more map images:
                                          # the covisible neighbours of the best 3 retrieved (0 = off)
    # geometric sanity
    min_spread: float = 0.0               # share of 4×4 image cells holding an inlier; 0 = off
    max_median_residual_px: float | None = None
    max_view_angle_deg: float | None = None
    min_parallax_deg: float | None = 5.0  # the median parallax of the inliers' map points (semcond_core.parallax)
                                          # must reach this: below, their depths do not determine the pose (None: off)
    focal: FocalCheckConfig = FocalCheckConfig()   # the inliers' own focal length must fit the camera's
                                          # (camera_mismatch, semcond_core.focal_check; max_deviation=None: off)
    # covariance
    covariance_scale: float = 2.5         # measured: median correct-pose NEES 3.4 / 6.1 / 3.9 (rep / fern / beer) at 1
    ambiguity_inflation: float = 0.0
    consistency: ConsistencyConfig | None = ConsistencyConfig()   # + the map's own images' disagreement with their
                                          # points beyond their own uncertainty (semcond_core.map_consistency; None: off)

    def __post_init__(self) -> None:
        if self.min_margin < 1.0:
            raise ValueError(f"VerificationConfig.min_margin must be ≥ 1, got {self.min_margin}")
        if self.ignore_margin < self.min_margin or self.contradiction_margin < 1.0 or \
                not 0.0 <= self.min_contradiction_rate <= 1.0:
            raise ValueError(f"VerificationConfig needs ignore_margin >= min_margin, contradiction_margin >= 1 and "
                             f"min_contradiction_rate in [0, 1], got {self.ignore_margin}, "
                             f"{self.contradiction_margin}, {self.min_contradiction_rate}")
        if not 0.0 <= self.min_rival_contradiction_rate <= 1.0 or self.min_distinct < 0 or \
                not 0.0 <= self.min_distinct_fraction <= 1.0:
            raise ValueError(f"VerificationConfig needs min_rival_contradiction_rate in [0, 1] and min_distinct >= 0, "
                             f"got {self.min_rival_contradiction_rate}, {self.min_distinct}")
        if self.threads < 1:
            raise ValueError(f"VerificationConfig.threads must be >= 1, got {self.threads}")
        if self.expand_images < 0:
            raise ValueError(f"VerificationConfig.expand_images must be >= 0, got {self.expand_images}")
        if self.covariance_scale <= 0:
            raise ValueError(f"VerificationConfig.covariance_scale must be > 0, got {self.covariance_scale}")
        if self.max_ratio is not None and not 0 < self.max_ratio <= 1:
            raise ValueError(f"VerificationConfig.max_ratio must be in (0, 1], got {self.max_ratio}")


@dataclass(frozen=True)
class ImageMatches:
    """2D–3D candidates from one retrieved map image."""

    image: int              # map image index
    q: np.ndarray           # (M,) query keypoint indices
    pids: np.ndarray        # (M,) point3D ids
    scores: np.ndarray      # (M,) C_f of the match
    ratio: np.ndarray | None = None  # (M,) second-best / best C_f (None when not computed)


@dataclass(frozen=True)
class PreparedHypotheses:
    """The group PnPs of one query, submitted ahead (:meth:`Verifier.prepare`): one source and one pending
    ``(pose, inlier mask) | None`` per covisibility group with enough matches, in group order."""

    sources: tuple[str, ...] = ()
    solves: tuple[Pending, ...] = ()


@dataclass(frozen=True)
class Hypothesis:
    pose: Pose
    support: int                           # query keypoints consistent with the pose (all candidates)
    source: str                            # "merged" or "group:<map image indices>"
    rows: frozenset = frozenset()          # the consistent candidate correspondences (row indices)


@dataclass(frozen=True)
class WeighedHypothesis:
    """One *place* the verifier weighed for a query: the best-supported of the hypotheses that agree
    with each other (``members`` of them). ``near``: in the decision (the best place, or at least
    ``1/ignore_margin`` of its support); ``contradiction_rate``: whole-map score (None when not scored)."""

    pose: Pose
    support: int
    source: str
    members: int = 1
    near: bool = False
    contradiction_rate: float | None = None


@dataclass(frozen=True)
class Choice:
    """A caller's pick among the places of an ambiguous query (:attr:`Verdict.hypotheses` order)."""

    index: int
    reason: str


#: the caller's pick among an ambiguous query's places (e.g. the one place consistent with the tracking
#: prior, :meth:`semcond_core.gating.PoseGate.choose`), or None to let the refusal stand
Chooser = Callable[[tuple[WeighedHypothesis, ...]], "Choice | None"]


@dataclass(frozen=True)
class Verdict:
    """Outcome of :meth:`Verifier.verify`. ``pose``/``p2d``/``p3d`` are the winner and its inliers."""

    accepted: bool
    reason: str = ""
    pose: Pose | None = None
    q: np.ndarray | None = None          # winner's consistent correspondences (query kp idx, point ids)
    pids: np.ndarray | None = None
    covariance_factor: float = 1.0
    winner_support: int = 0
    runner_up_support: int = 0
    num_hypotheses: int = 0
    stats: dict[str, float] = field(default_factory=dict)
    hypotheses: tuple[WeighedHypothesis, ...] = ()   # the places weighed, best supported first
    disambiguated: str = ""              # accepted by the caller's Choice of an ambiguous query: its reason


def merge_best(groups: Sequence[ImageMatches]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One row per query keypoint over all groups: the best-scoring candidate (query idx, point id, score)."""
    groups = [g for g in groups if len(g.q)]
    if not groups:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    q = np.concatenate([g.q for g in groups])
    p = np.concatenate([g.pids for g in groups])
    s = np.concatenate([g.scores for g in groups])
    if not np.all(np.isfinite(s)):         # the sort's order for NaN scores
        return _merge_best_sorted(q, p, s)
    # O(M): per keypoint the best score, then the first row (concatenation order) that reaches it — the rows
    # the stable sort by (keypoint, -score) keeps, ~5x faster at 3000 rows (test_verification)
    k = int(q.max()) + 1
    best = np.full(k, -np.inf, s.dtype)
    np.maximum.at(best, q, s)
    top = np.flatnonzero(s == best[q])
    first = np.full(k, len(q), np.int64)
    np.minimum.at(first, q[top], top)
    rows = first[first < len(q)]
    return q[rows], p[rows], s[rows]


def _merge_best_sorted(q: np.ndarray, p: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`merge_best` by a stable sort (by query keypoint, best score first): the reference, which is
    :func:`~semcond_core.correspondence.best_per_query`."""
    return best_per_query(q, p, s)


def filter_distinctive(groups: Sequence[ImageMatches], max_ratio: float | None) -> list[ImageMatches]:
    """Drop matches whose second-best/best ratio exceeds ``max_ratio`` (near-ties)."""
    if max_ratio is None:
        return list(groups)
    out = []
    for g in groups:
        if g.ratio is None:
            out.append(g)
            continue
        keep = g.ratio <= max_ratio
        out.append(ImageMatches(g.image, g.q[keep], g.pids[keep], g.scores[keep], g.ratio[keep]))
    return out


def pose_distance(a: Pose, b: Pose) -> tuple[float, float]:
    """(camera-centre distance m, rotation angle deg) between two cam_from_world poses: the evaluation's
    :func:`~semcond_core.evaluation.pose_error`, the same numbers to the bit."""
    return pose_error(a, b)


def reprojection_errors(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixel reprojection error per point; ``inf`` for points behind the camera."""
    pc = pose.transform(p3d)
    err = np.full(len(p2d), np.inf)
    front = pc[:, 2] > 1e-6
    if np.any(front):
        err[front] = np.linalg.norm(camera.project(pc[front]) - p2d[front], axis=1)
    return err


def group_images(images: Sequence[int], shared: Callable[[int], dict[int, int]], min_shared: int) -> list[list[int]]:
    """Connected components of ``images`` linked when they share ≥ ``min_shared`` 3D points."""
    images = [int(i) for i in images]
    parent = {i: i for i in images}

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    members = set(images)
    for i in images:
        for j, n in shared(i).items():
            if j in members and n >= min_shared:
                parent[find(i)] = find(j)
    comps: dict[int, list[int]] = {}
    for i in images:
        comps.setdefault(find(i), []).append(i)
    return list(comps.values())


def spread(p2d: np.ndarray, camera: Camera, cells: int = 4) -> float:
    """Share of a ``cells``×``cells`` grid over the image that holds at least one of ``p2d``."""
    return inlier_coverage(p2d, camera.width, camera.height, cells)


@dataclass(frozen=True)
class Candidates:
    """All candidate 2D–3D correspondences of a query (one row per image match)."""

    q: np.ndarray           # (M,) query keypoint index
    p: np.ndarray           # (M,) point3D id
    p2d: np.ndarray         # (M, 2)
    p3d: np.ndarray         # (M, 3)

    @classmethod
    def of(cls, groups: Sequence[ImageMatches], keypoints: np.ndarray,
           points_xyz: Callable[[np.ndarray], np.ndarray]) -> "Candidates":
        groups = [g for g in groups if len(g.q)]
        q = np.concatenate([g.q for g in groups]) if groups else np.zeros(0, np.int64)
        p = np.concatenate([g.pids for g in groups]) if groups else np.zeros(0, np.int64)
        return cls(q, p, keypoints[q].astype(np.float64), points_xyz(p))

    def support(self, pose: Pose, camera: Camera, support_px: float) -> tuple[int, np.ndarray]:
        """(query keypoints with a candidate reprojecting within ``support_px``, error per row)."""
        err = reprojection_errors(pose, self.p2d, self.p3d, camera)
        return int(np.count_nonzero(np.bincount(self.q[err <= support_px]))), err

    def hypothesis(self, pose: Pose, source: str, camera: Camera, support_px: float) -> Hypothesis:
        n, err = self.support(pose, camera, support_px)
        return Hypothesis(pose, n, source, frozenset(np.flatnonzero(err <= support_px).tolist()))


def _cached(guided: Callable[[Pose], GuidedScore], pool: SolvePool | None = None,
            ahead: Sequence[Pose] = (), known: dict[int, tuple[Pose, Pending]] | None = None
            ) -> Callable[[Pose], GuidedScore]:
    """``guided`` computed once per pose object (the refusal rule and the places share the scores); the
    scores of ``ahead`` are submitted to ``pool`` at once (they run on its threads while others are used);
    ``known``: scores already computed or submitted (``id(pose)`` → (pose, pending)), e.g. while waiting."""
    scores: dict[int, tuple[Pose, Pending]] = dict(known or {})
    for pose in ahead:
        if pool is not None and id(pose) not in scores:
            scores[id(pose)] = (pose, pool.submit(guided, pose))

    def score(pose: Pose) -> GuidedScore:
        if id(pose) not in scores:
            scores[id(pose)] = (pose, Pending(call=lambda: guided(pose)))
        return scores[id(pose)][1].result()
    return score


def _group_solve(matches: Sequence[ImageMatches], keypoints: np.ndarray,
                 points_xyz: Callable[[np.ndarray], np.ndarray],
                 solve: Callable[[np.ndarray, np.ndarray, bool], tuple[Pose, np.ndarray] | None],
                 min_matches: int) -> tuple[Pose, np.ndarray] | None:
    """A covisibility group's hypothesis PnP on its merged matches (None with fewer than ``min_matches``): a
    pool job, so that the merge runs off the caller's thread, which solves the merged PnP meanwhile."""
    q, p = merge_best(matches)[:2]
    if len(q) < min_matches:
        return None
    return solve(keypoints[q].astype(np.float64), points_xyz(p), False)


class _Early:
    """What the verifier's caller thread started for the leading hypothesis while it waited for the group
    PnPs (:meth:`Verifier.hypotheses`' ``waiting``): its whole-map score and, for a group, its re-solve —
    pure functions of the hypothesis, read by the decision only when that hypothesis wins or is weighed."""

    def __init__(self) -> None:
        self.start: Callable[[Hypothesis], None] | None = None
        self.scores: dict[int, tuple[Pose, Pending]] = {}
        self.resolved: dict[int, Pending] = {}

    def begin(self, verifier: "Verifier", leader: Hypothesis, cands: "Candidates", camera: Camera,
              keypoints: np.ndarray, points_xyz: Callable[[np.ndarray], np.ndarray],
              solve: Callable[[np.ndarray, np.ndarray, bool], tuple[Pose, np.ndarray] | None],
              guided: Callable[[Pose], GuidedScore] | None) -> None:
        if leader.source != "merged":     # to a pool thread, the first that frees up
            self.resolved[id(leader)] = verifier._resolve(leader, cands, camera, keypoints, points_xyz, solve)
        if guided is not None:            # on this thread, now
            score = guided(leader.pose)
            self.scores[id(leader.pose)] = (leader.pose, Pending(call=lambda: score))


class Verifier:
    """Runs the stages of :class:`VerificationConfig` on one query's candidate correspondences.

    ``solve(p2d, p3d, final)`` is the caller's PnP → ``(pose, inlier mask)`` or None, so the hypotheses
    use the localizer's estimator; ``final=False`` for a hypothesis (cheap), True for the winner's re-solve.
    """

    def __init__(self, config: VerificationConfig = VerificationConfig()) -> None:
        self.config = config
        self.pool = SolvePool(config.threads)

    def verify(self, groups: Sequence[ImageMatches], keypoints: np.ndarray, camera: Camera,
               points_xyz: Callable[[np.ndarray], np.ndarray],
               solve: Callable[[np.ndarray, np.ndarray, bool], tuple[Pose, np.ndarray] | None],
               merged_pose: Pose, shared: Callable[[int], dict[int, int]],
               guided: Callable[[Pose], GuidedScore] | None = None, choose: Chooser | None = None,
               extra: Sequence[ImageMatches] = (), prepared: PreparedHypotheses | None = None,
               prior: ImageMatches | None = None, idle: Callable[[], None] | None = None,
               added: Sequence[tuple[str, ImageMatches]] = ()) -> Verdict:
        """Score the merged pose and one PnP hypothesis per covisibility group of the retrieved images
        on all candidate correspondences; accept the best only when it clearly beats every disagreeing
        one (see module doc); ``guided`` scores a pose against the whole map (:mod:`semcond_core.guided`).
        An ambiguous query's places go to ``choose`` (when given): a place it picks is accepted instead
        of the refusal, provided it is a near one the whole map does not clearly contradict (:meth:`_chosen`).
        ``prepared``: the group PnPs of these ``groups`` / ``extra`` submitted ahead (:meth:`prepare`).
        ``prior``: 2D–3D matches guided by the tracking prior (:mod:`semcond_core.prior_hypothesis`): candidates
        like the others, and one more hypothesis (source ``prior``) weighed next to the retrieval-based ones.
        ``idle``: the caller's own work for the merged pose (its covariance), run while this thread would wait for
        running group PnPs when the merged pose leads (after the leader's work; not at all when nothing has to be
        waited for or a group leads, which would likely waste it). ``added``: more (source, matches) of the same kind as
        ``prior`` — candidates, and one hypothesis each named by its source (the localizer's second pass of an
        ``ambiguous`` refusal: the map's distinct points, :mod:`semcond_core.distinct_hypothesis`)."""
        cfg = self.config
        added = ([("prior", prior)] if prior is not None else []) + list(added)
        cands = Candidates.of(list(groups) + list(extra) + [m for _, m in added], keypoints, points_xyz)
        early = _Early()
        if self.pool.threads > 1:   # while group PnPs are still running, the caller's idle thread starts the
            # leader's work (its whole-map score, a group leader's re-solve): used only if it still wins
            def start(leader: Hypothesis) -> None:
                early.begin(self, leader, cands, camera, keypoints, points_xyz, solve, guided)
                if idle is not None and leader.source == "merged":
                    idle()
            early.start = start
        hyps = self.hypotheses(groups, cands, keypoints, camera, points_xyz, solve, merged_pose, shared, extra,
                               prepared, early.start, added)
        hyps.sort(key=lambda h: -h.support)
        win = hyps[0]
        rivals = [h for h in hyps[1:] if not self._agree(h, win)]
        s2 = rivals[0].support if rivals else 0
        stats = {"hypotheses": float(len(hyps)), "winner_support": float(win.support), "runner_up_support": float(s2)}
        common = dict(winner_support=win.support, runner_up_support=s2, num_hypotheses=len(hyps), stats=stats)
        # what the decision may need, submitted at once to the pool's threads (read in the sequential order)
        # while the caller's thread scores the winner on the whole map: the near rivals' whole-map scores and
        # the re-solve of a winning group
        near = [r for r in rivals if win.support < cfg.ignore_margin * r.support]
        scored = None if guided is None else _cached(guided, self.pool, [h.pose for h in near], early.scores)
        resolved = {id(win): early.resolved.get(id(win)) or self._resolve(win, cands, camera, keypoints, points_xyz,
                                                                          solve)} if win.source != "merged" else {}
        reason = self._refusal(win, rivals, scored)
        repeated = "" if reason else self._repeated_only(win, scored)
        note = ""
        if reason or repeated:
            reason = f"ambiguous: {len(hyps)} pose hypotheses, {reason or repeated}"
            places = self._places(hyps)
            weighed = self._weighed(places, scored)
            choice = choose(weighed) if choose is not None and (len(places) > 1 or repeated) else None
            why_not = self._chosen(choice, weighed) if choice is not None else "no choice"
            if why_not:
                if choice is not None:
                    reason = f"{reason}; {choice.reason}, but {why_not}"
                for pending in list(resolved.values()) + list(early.resolved.values()):
                    pending.cancel()      # refused: a re-solve no thread has started is not needed
                return Verdict(False, reason, hypotheses=weighed, **common)
            win, note = places[choice.index][0], f"{choice.reason} ({reason})"
        else:
            weighed = ()
        # the winner's own correspondences: per keypoint its best-fitting candidate
        pose = win.pose
        if win.source != "merged":
            pending = resolved.get(id(win)) or early.resolved.get(id(win)) or \
                self._resolve(win, cands, camera, keypoints, points_xyz, solve)
            for other in list(resolved.values()) + list(early.resolved.values()):
                if other is not pending:
                    other.cancel()    # another hypothesis' re-solve (a leader that lost, a place not chosen)
            qq, pp, ret = pending.result()
            if ret is None:
                return Verdict(False, "ambiguous: the winning hypothesis does not re-solve", hypotheses=weighed,
                               **common)
            pose, inl = ret
            q_w, p_w = qq[inl], pp[inl]
        else:
            q_w = p_w = None
            for other in early.resolved.values():
                other.cancel()        # a group leader's re-solve, started while it led
        factor = cfg.covariance_scale * (1.0 + cfg.ambiguity_inflation * s2 / max(win.support, 1))
        return Verdict(True, "", pose, q_w, p_w, factor, hypotheses=weighed, disambiguated=note, **common)

    def _resolve(self, win: Hypothesis, cands: Candidates, camera: Camera, keypoints: np.ndarray,
                 points_xyz: Callable[[np.ndarray], np.ndarray],
                 solve: Callable[[np.ndarray, np.ndarray, bool], tuple[Pose, np.ndarray] | None]) -> Pending:
        """The winner's own correspondences — per keypoint its best-fitting candidate within ``support_px`` —
        and the final solve on them, submitted to the pool: pending ``(query idx, point ids, solve's result)``."""
        _, err = cands.support(win.pose, camera, self.config.support_px)
        ok = err <= self.config.support_px
        order = np.lexsort((err[ok], cands.q[ok]))
        qq, pp = cands.q[ok][order], cands.p[ok][order]
        first = np.r_[True, qq[1:] != qq[:-1]] if len(qq) else np.zeros(0, bool)
        qq, pp = qq[first], pp[first]
        if len(qq) < 4:
            return Pending(call=lambda: (qq, pp, None))
        p2d, p3d = keypoints[qq].astype(np.float64), points_xyz(pp)
        return self.pool.submit(lambda: (qq, pp, solve(p2d, p3d, True)), optional=True)   # cancelled when refused

    def _places(self, hyps: Sequence[Hypothesis]) -> list[list[Hypothesis]]:
        """Hypotheses (best supported first) grouped into places: each joins the first place whose best
        hypothesis it agrees with (:meth:`_agree`)."""
        places: list[list[Hypothesis]] = []
        for h in hyps:
            for pl in places:
                if self._agree(h, pl[0]):
                    pl.append(h)
                    break
            else:
                places.append([h])
        return places

    def _weighed(self, places: Sequence[Sequence[Hypothesis]],
                 scored: Callable[[Pose], GuidedScore] | None) -> tuple[WeighedHypothesis, ...]:
        best = places[0][0].support
        out = []
        for pl in places:
            h = pl[0]
            near = best < self.config.ignore_margin * h.support
            rate = scored(h.pose).contradiction_rate if scored is not None and near else None
            out.append(WeighedHypothesis(h.pose, h.support, h.source, len(pl), near, rate))
        return tuple(out)

    def _chosen(self, choice: Choice, weighed: Sequence[WeighedHypothesis]) -> str:
        """'' when the caller's ``choice`` may be accepted: a near place that the whole map does not
        contradict clearly more than another near place (``min_contradiction_rate`` and
        ``contradiction_margin``× its rate); else why not."""
        cfg = self.config
        if not 0 <= choice.index < len(weighed):
            return f"choice {choice.index} is not one of the {len(weighed)} places"
        c = weighed[choice.index]
        if not c.near:
            return (f"its hypothesis has {c.support} supporting keypoints, less than 1/{cfg.ignore_margin:g} "
                    f"of the best's {weighed[0].support}")
        if c.contradiction_rate is None:
            return ""
        rates = [w.contradiction_rate for w in weighed if w.near and w is not c and w.contradiction_rate is not None]
        low = min(rates, default=None)
        if low is not None and c.contradiction_rate >= cfg.min_contradiction_rate and \
                c.contradiction_rate >= cfg.contradiction_margin * low:
            return f"the whole map contradicts it ({c.contradiction_rate:.3f} vs {low:.3f})"
        return ""

    def hypotheses(self, groups: Sequence[ImageMatches], cands: "Candidates", keypoints: np.ndarray,
                   camera: Camera, points_xyz: Callable[[np.ndarray], np.ndarray],
                   solve: Callable[[np.ndarray, np.ndarray, bool], tuple[Pose, np.ndarray] | None],
                   merged_pose: Pose, shared: Callable[[int], dict[int, int]],
                   extra: Sequence[ImageMatches] = (), prepared: PreparedHypotheses | None = None,
                   waiting: Callable[[Hypothesis], None] | None = None,
                   added: Sequence[tuple[str, ImageMatches]] = ()) -> list[Hypothesis]:
        """The merged pose and one PnP pose per covisibility group of ``groups``' map images (and, apart,
        of ``extra``'s, and of each ``added`` source's matches), each scored on all candidate correspondences
        ``cands`` (``prepared``: the group PnPs already submitted by :meth:`prepare` for the same arguments).
        The group results are scored as they finish (the list keeps the group order); ``waiting(leader)`` is
        called once, with the best hypothesis so far, when the first wait for a running PnP begins. ``added``: (source,
        matches) whose PnP is one more hypothesis each (source ``prior``: the tracking prior's guided matches)."""
        cfg = self.config
        if prepared is None:
            prepared = self.prepare(groups, keypoints, points_xyz, solve, shared, extra)
        merged = cands.hypothesis(merged_pose, "merged", camera, cfg.support_px)
        slots: list[Hypothesis | None] = [None] * len(prepared.solves)
        todo = list(range(len(prepared.solves)))
        while todo:
            ready = [i for i in todo if prepared.solves[i].done()] or todo[:1]
            if waiting is not None and not prepared.solves[ready[0]].done():
                known = [merged] + [h for h in slots if h is not None]
                waiting(min(known, key=lambda h: -h.support))    # the first best, as the stable sort picks it
                waiting = None
            for i in ready:
                ret = prepared.solves[i].result()
                if ret is not None:
                    slots[i] = cands.hypothesis(ret[0], prepared.sources[i], camera, cfg.support_px)
            todo = [i for i in todo if i not in ready]
        hyps = [merged] + [h for h in slots if h is not None]
        for source, m in added:
            if len(m.q) >= cfg.min_group_matches:
                ret = solve(keypoints[m.q].astype(np.float64), points_xyz(m.pids), False)
                if ret is not None:
                    hyps.append(cands.hypothesis(ret[0], source, camera, cfg.support_px))
        return hyps

    def prepare(self, groups: Sequence[ImageMatches], keypoints: np.ndarray,
                points_xyz: Callable[[np.ndarray], np.ndarray],
                solve: Callable[[np.ndarray, np.ndarray, bool], tuple[Pose, np.ndarray] | None],
                shared: Callable[[int], dict[int, int]], extra: Sequence[ImageMatches] = (),
                known: dict[tuple, tuple[list[ImageMatches], Pending]] | None = None) -> PreparedHypotheses:
        """Submit the PnP of every covisibility group of ``groups``' map images (and, apart, of ``extra``'s)
        with at least ``min_group_matches`` matches to the verifier's :class:`SolvePool`. They need neither
        the merged pose nor each other, so the localizer calls this before its merged PnP. ``known``: the same
        query's group PnPs of an earlier attempt (filled in here), reused for a group of the same images in the same
        order with the same match objects — the same inputs to the same seeded solve (the covisible retry)."""
        cfg = self.config
        if not cfg.hypotheses:
            return PreparedHypotheses()
        comps: list[tuple[list[int], dict[int, ImageMatches]]] = []
        for gs, alone_ok in (([g for g in groups if len(g.q)], False), ([g for g in extra if len(g.q)], True)):
            by_image = {g.image: g for g in gs}
            cs = group_images(list(by_image), shared, cfg.min_group_shared)
            if len(cs) > 1 or alone_ok:                      # one group of the first k = the merged hypothesis
                comps += [(c, by_image) for c in cs]
        jobs = [(comp, by_image) for comp, by_image in comps
                if sum(len(by_image[i].q) for i in comp) >= cfg.min_group_matches]   # (merge_best: ≤ 1 per row)
        solves: list[Pending] = []
        for comp, by_image in jobs:
            key = tuple((i, id(by_image[i])) for i in comp)
            hit = None if known is None else known.get(key)
            if hit is not None and all(m is by_image[i] for m, i in zip(hit[0], comp)):
                solves.append(hit[1])
                continue
            solves.append(self.pool.submit(_group_solve, [by_image[i] for i in comp], keypoints, points_xyz, solve,
                                           cfg.min_group_matches))
            if known is not None:      # the match objects are kept with it: their ids are not reused
                known[key] = ([by_image[i] for i in comp], solves[-1])
        return PreparedHypotheses(tuple("group:" + ",".join(map(str, sorted(c))) for c, _ in jobs), tuple(solves))

    def _refusal(self, win: Hypothesis, rivals: Sequence[Hypothesis],
                 guided: Callable[[Pose], GuidedScore] | None) -> str:
        """'' when ``win`` beats every disagreeing hypothesis, else why not (see the module doc)."""
        cfg = self.config
        near = [r for r in rivals if win.support < cfg.ignore_margin * r.support]
        if not near:
            return ""
        if guided is None:    # support counts only
            r = near[0]
            if win.support >= cfg.min_margin * r.support:
                return ""
            return f"best {win.support} vs competing {r.support} supporting keypoints (margin < {cfg.min_margin:g})"
        gw = guided(win.pose)
        for r in near:
            gr = guided(r.pose)
            if win.support >= cfg.min_margin * r.support and gr.contradiction_rate > gw.contradiction_rate and \
                    gr.contradiction_rate >= cfg.min_rival_contradiction_rate:
                continue      # more support, and the whole map contradicts the rival (more than the winner)
            if gr.contradiction_rate >= cfg.min_contradiction_rate and \
                    gr.contradiction_rate >= cfg.contradiction_margin * gw.contradiction_rate:
                continue      # the whole map clearly contradicts the rival
            return (f"best {win.support} vs competing {r.support} supporting keypoints, whole-map "
                    f"contradiction rate {gw.contradiction_rate:.3f} vs {gr.contradiction_rate:.3f} "
                    f"(neither a {cfg.min_margin:g}x margin with a higher rival rate >= "
                    f"{cfg.min_rival_contradiction_rate:g} nor a rival rate >= {cfg.min_contradiction_rate:g} "
                    f"and {cfg.contradiction_margin:g}x the best's)")
        return ""

    def _repeated_only(self, win: Hypothesis, guided: Callable[[Pose], GuidedScore] | None) -> str:
        """'' unless the winner's whole-map evidence is repeated structure: fewer than ``min_distinct`` of the
        map points it matches lack a look-alike elsewhere in the map, and they are less than
        ``min_distinct_fraction`` of its matched points, so another place would explain the view as well —
        whether or not that place's images were retrieved."""
        cfg = self.config
        if guided is None or cfg.min_distinct <= 0:
            return ""
        g = guided(win.pose)
        if 0 <= g.distinct < cfg.min_distinct and g.distinct < cfg.min_distinct_fraction * g.matched:
            return (f"best {win.support} supporting keypoints, but only {g.distinct} of its {g.matched} whole-map "
                    f"matched points have no look-alike elsewhere in the map (< {cfg.min_distinct}): repeated "
                    f"structure")
        return ""

    def _agree(self, a: Hypothesis, b: Hypothesis) -> bool:
        """Two hypotheses agree when their poses are close (metric maps) or, whatever the map's scale,
        when most of the weaker one's consistent correspondences (keypoint *and* 3D point) are shared."""
        dt, dr = pose_distance(a.pose, b.pose)
        if dt <= self.config.agree_m and dr <= self.config.agree_deg:
            return True
        small = min(len(a.rows), len(b.rows))
        return small > 0 and len(a.rows & b.rows) >= self.config.agree_overlap * small

    def sanity(self, pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera,
               map_dirs: np.ndarray | None = None, parallax: np.ndarray | None = None) -> tuple[str, CameraFit]:
        """Geometric sanity of an accepted pose on its inliers: ('' when fine, else a refusal reason; the camera
        fit, whose :meth:`~semcond_core.focal_check.CameraFit.inflate` gives the published covariance).
        ``parallax``: per inlier, the parallax (degrees) of its map point (:meth:`MapBundle.parallax_deg`)."""
        cfg = self.config
        if cfg.min_parallax_deg is not None and parallax is not None and len(parallax):
            med = float(np.nanmedian(parallax)) if np.any(np.isfinite(parallax)) else 0.0
            if med < cfg.min_parallax_deg:   # (rounded down: 4.96 is not "5.0 deg, < 5")
                return (f"low_parallax: the inliers' map points were seen from nearly one direction (median "
                        f"{math.floor(med * 10) / 10:.1f} deg between their map views, < {cfg.min_parallax_deg:g}): "
                        "their depths, and the pose, are not determined; map this place from more viewpoints",
                        CameraFit())
        if cfg.min_spread > 0:
            sp = spread(p2d, camera)
            if sp < cfg.min_spread:
                return f"low_spread: inliers cover {sp:.2f} of the image grid (< {cfg.min_spread:g})", CameraFit()
        if cfg.max_median_residual_px is not None:
            med = float(np.median(reprojection_errors(pose, p2d, p3d, camera)))
            if med > cfg.max_median_residual_px:
                return (f"high_residual: median reprojection error {med:.2f} px > {cfg.max_median_residual_px:g}",
                        CameraFit())
        if cfg.max_view_angle_deg is not None and map_dirs is not None and len(map_dirs):
            d = pose.R[2]
            ang = np.degrees(np.arccos(np.clip(map_dirs @ d, -1, 1)))
            med = float(np.median(ang))
            if med > cfg.max_view_angle_deg:
                return (f"view_direction: median angle {med:.0f} deg to the viewing directions of the map images "
                        f"that saw the inliers (> {cfg.max_view_angle_deg:g})", CameraFit())
        fit = camera_fit(pose, p2d, p3d, camera, cfg.focal)
        return mismatch_reason(fit.fit, cfg.focal), fit
