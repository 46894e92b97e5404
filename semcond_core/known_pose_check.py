"""Do a map's known poses agree with its images? The view-graph check for maps triangulated with known poses.

A map built from motion capture, odometry or a ground truth takes the poses as given: each pair's matches are
kept when they fit the epipolar geometry of the two poses, and the points are triangulated under them. Poses that
are off (a clock offset between camera and pose topic, a camera mount that was not applied, a wrong calibration, a
folded ground truth) do not make the build fail: fewer matches pass, tracks get shorter, and the map is built in a
frame its images disagree with. Leaving map images out (:mod:`.map_consistency`) does not see it either: with
llff-fern's poses turned by 1° per axis no image keeps enough points seen by three others to be checked.

So the pairs are asked without the poses. For up to ``max_pairs`` pairs with enough matches, the two-view geometry
is estimated from the matches alone (an essential matrix, as calibrated SfM verifies a pair: LO-RANSAC at
``ransac_max_error``). The pair is **contradicted** when fewer of its matches lie within
``max_error`` px (Sampson) under the known poses than half as many as that geometry explains — unless its inliers do
not beat shuffled matches (:mod:`.pair_chance`: views that do not overlap fit some geometry), and then it is not
counted. Above ``warn_fraction`` (10 %) of the pairs the build warns, and the frame description says ``MAY BE
WRONG``. The record is ``map.yaml`` ``consistency`` with ``checked: known_poses``, the same record as the SfM
view-graph check (:mod:`.pair_consistency`).

Measured (session 16, ``benchmarks/bench_pose_check.py``, ``benchmarks/results/pose_check_session16.json``: the
bench_verification maps, conditioned features at 1024 keypoints, 100 pairs a map). Contradicted fraction:
- ground truths that fit their images: 0.00 on all six (fountain, Herz-Jesus, fern, kermit, kangaroo, bird);
- llff-fern with its poses turned at random by σ = 0.25° / 0.5° / 1° per axis: 0.25 / 0.54 / 0.77, where the
  leave-one-out floor reads 0.13° / 0.16° / nothing (no image can be checked);
- nerf-beer, whose ground truth is folded: 0.22;
- statue-of-liberty: 0.25;
- the synthetic repeated scene, whose poses are exact: 0.73.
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
    matches; each costs one essential-matrix RANSAC of at most ``max_trials`` (real pairs stop far earlier; on
    ngp-kangaroo's 105 pairs 6.5 s against 39 s for verification's E + F + H at 10 000, timed by hand), and a pair that contradicts
    the poses two chance shuffles more; ``rule``: contradiction threshold and warning fraction."""

    enabled: bool = True
    max_pairs: int = 100
    max_trials: int = 2000
    rule: ConsistencyConfig = ConsistencyConfig(warn_fraction=0.10)   # every correct dev ground truth: 0.00


def essential_inliers(m, kp0: np.ndarray, kp1: np.ndarray, cam0, cam1, build_config,
                      max_trials: int) -> np.ndarray | None:
    """Inlier matches (K×2) of the essential matrix that ``m``'s matches fit by themselves (LO-RANSAC at
    ``build_config.ransac_max_error`` px, seeded), or None when fewer than a verified pair needs."""
    import pycolmap

    from .colmap_glue import camera_to_pycolmap

    mm = np.stack([m.idx0, m.idx1], 1).astype(np.int64)
    opts = pycolmap.RANSACOptions()
    opts.max_error = float(build_config.ransac_max_error)
    opts.max_num_trials = int(max_trials)
    opts.min_num_trials = min(int(opts.min_num_trials), int(max_trials))
    opts.random_seed = int(build_config.ransac_seed)
    res = pycolmap.estimate_essential_matrix(np.asarray(kp0, np.float64)[mm[:, 0]] + 0.5,
                                             np.asarray(kp1, np.float64)[mm[:, 1]] + 0.5,
                                             camera_to_pycolmap(cam0, 1), camera_to_pycolmap(cam1, 2), opts)
    if res is None:
        return None
    inl = mm[np.asarray(res["inlier_mask"], bool)]
    need = max(build_config.min_verified_matches, build_config.min_inlier_ratio * len(mm))
    return inl if len(inl) >= need else None


def check_known_poses(matches: Mapping[tuple[int, int], object], keypoints: Sequence[np.ndarray],
                      cameras: Mapping[int, object], poses: Sequence, build_config,
                      config: KnownPoseCheckConfig = KnownPoseCheckConfig()) -> ConsistencyReport:
    """:class:`ConsistencyReport` of the known ``poses`` (per image index, ``cam_from_world``) against the pairs'
    own two-view geometry (``matches``: pair → :class:`~semcond_core.types.Matches`; ``cameras`` per image index;
    ``build_config``: the :class:`~semcond_core.mapping.MapBuildConfig` of the build)."""
    from .pair_chance import beats_chance

    pairs = sorted(p for p, m in matches.items() if len(m) >= build_config.min_verified_matches)
    if len(pairs) > config.max_pairs:
        pairs = [pairs[int(k)] for k in np.linspace(0, len(pairs) - 1, config.max_pairs).round().astype(int)]
    checked, bad = 0, []
    for i, j in pairs:
        m = matches[(i, j)]
        inl = essential_inliers(m, keypoints[i], keypoints[j], cameras[i], cameras[j], build_config,
                                config.max_trials)
        if inl is None:
            continue
        raw = np.stack([m.idx0, m.idx1], 1).astype(np.int64)
        posed = len(raw) * agree_fraction(keypoints[i], keypoints[j], raw, cameras[i], cameras[j], poses[i], poses[j],
                                          config.rule.max_error)
        contradicted = posed < config.rule.agree_fraction * len(inl)
        if contradicted and not beats_chance(len(inl), keypoints[i] + 0.5, keypoints[j] + 0.5, raw,
                                             build_config.ransac_max_error, build_config.chance_test):
            continue        # matches of two views that do not overlap fit some geometry: no evidence either way
        checked += 1        # (the shuffles cost 2 RANSACs, so only a pair that would count against the poses pays them)
        if contradicted:
            bad.append((i, j))
    report = ConsistencyReport(checked, len(bad), 0, config.rule.warn_fraction, tuple(bad))
    log.info("pose check: the known poses contradict %d of %d pairs that verify without them", len(bad), checked)
    return report
