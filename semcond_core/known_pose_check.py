"""Do a map's known poses agree with its images? The view-graph check for maps triangulated with known poses.

A map built from motion capture, odometry or a ground truth takes the poses as given: each pair's matches are
kept when they fit the epipolar geometry of the two poses, and the points are triangulated under them. Poses that
are off (a clock offset between camera and pose topic, a camera mount that was not applied, a wrong calibration, a
folded ground truth) do not make the build fail: fewer matches pass, tracks get shorter, and the map is built in a
frame its images disagree with. Leaving map images out (:mod:`.map_consistency`) does not see it either: with
llff-fern's poses turned by 1° per axis no image keeps enough points seen by three others to be checked.

So the pairs are asked without the poses. For up to ``max_pairs`` pairs with enough matches, the two-view geometry
is estimated from the matches alone (:func:`~semcond_core.mapping.verify_pair` as for calibrated SfM: essential
matrix, RANSAC at ``ransac_max_error``). The pair is **contradicted** when fewer of its matches lie within
``max_error`` px (Sampson) under the known poses than half as many as that geometry explains — unless its inliers do
not beat shuffled matches (:mod:`.pair_chance`: views that do not overlap fit some geometry), and then it is not
counted. Above ``warn_fraction``
(25 %) of the pairs the build warns, and the frame description says ``MAY BE WRONG``. The record is ``map.yaml``
``consistency`` with ``checked: known_poses``, the same record as the SfM view-graph check (:mod:`.pair_consistency`).

Measured (session 16, ``benchmarks/bench_pose_check.py``, ``benchmarks/results/pose_check_session16.json``: the
bench_verification maps, conditioned features at 1024 keypoints, 100 pairs a map). Contradicted fraction:
- ground truths that fit their images: fountain 0/15, Herz-Jesus 0.04, fern 0, kermit 0, kangaroo 0.03, bird 0;
- llff-fern with its poses turned at random by σ = 0.25° / 0.5° / 1° per axis: 0.25 / 0.54 / 0.77, where the
  leave-one-out floor reads 0.13° / 0.16° / nothing (no image can be checked);
- nerf-beer, whose ground truth is folded: 0.30;
- statue-of-liberty: 0.33;
- the synthetic repeated scene, whose poses are exact: 0.75.
The last two are the check's blind spot. When most of a scene's matches go to a repeated copy (repeated texture, a
statue's silhouette from the other side), its images disagree with right poses, and no test on its images can tell.
So the warning names both causes.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .pair_consistency import ConsistencyConfig, ConsistencyReport, agree_fraction

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KnownPoseCheckConfig:
    """``max_pairs``: pairs estimated without the poses, spread evenly over those with ``min_verified_matches``
    matches (each costs one RANSAC, ≈ 0.05 s here, and a pair that contradicts the poses two more); ``rule``:
    contradiction threshold and warning fraction."""

    enabled: bool = True
    max_pairs: int = 100
    rule: ConsistencyConfig = ConsistencyConfig()


def check_known_poses(matches: Mapping[tuple[int, int], object], keypoints: Sequence[np.ndarray],
                      cameras: Mapping[int, object], camera_ids: Mapping[int, int], poses: Sequence,
                      build_config, config: KnownPoseCheckConfig = KnownPoseCheckConfig()) -> ConsistencyReport:
    """:class:`ConsistencyReport` of the known ``poses`` (per image index, ``cam_from_world``) against the pairs'
    own two-view geometry (``matches``: pair → :class:`~semcond_core.types.Matches`; ``cameras`` / ``camera_ids``
    per image index; ``build_config``: the :class:`~semcond_core.mapping.MapBuildConfig` of the build)."""
    from .mapping import verify_pair
    from .pair_chance import beats_chance

    pairs = sorted(p for p, m in matches.items() if len(m) >= build_config.min_verified_matches)
    if len(pairs) > config.max_pairs:
        pairs = [pairs[int(k)] for k in np.linspace(0, len(pairs) - 1, config.max_pairs).round().astype(int)]
    checked, bad = 0, []
    for i, j in pairs:
        m = matches[(i, j)]
        tvg = verify_pair(m, keypoints[i], keypoints[j], cameras[i], cameras[j], None, None, False,
                          build_config, focal_priors=(True, True), camera_ids=(camera_ids[i], camera_ids[j]))
        if tvg is None:
            continue
        free = len(tvg.inlier_matches)
        raw = np.stack([m.idx0, m.idx1], 1).astype(np.int64)
        posed = len(raw) * agree_fraction(keypoints[i], keypoints[j], raw, cameras[i], cameras[j], poses[i], poses[j],
                                          config.rule.max_error)
        contradicted = posed < config.rule.agree_fraction * free
        if contradicted and not beats_chance(free, keypoints[i] + 0.5, keypoints[j] + 0.5, raw,
                                             build_config.ransac_max_error, build_config.chance_test):
            continue        # matches of two views that do not overlap fit some geometry: no evidence either way
        checked += 1        # (the shuffles cost 2 RANSACs, so only a pair that would count against the poses pays them)
        if contradicted:
            bad.append((i, j))
    report = ConsistencyReport(checked, len(bad), 0, config.rule.warn_fraction, tuple(bad))
    log.info("pose check: the known poses contradict %d of %d pairs that verify without them", len(bad), checked)
    return report
