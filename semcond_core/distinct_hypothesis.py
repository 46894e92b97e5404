"""Distinct-points hypothesis source: a second pass for a query refused as ``ambiguous``, without any prior.

Measured (``benchmarks/retrieval_misses.py``): on every refused query of the repeated-structure scenes the true
place *is* retrieved (a true-place image at appearance rank 1–2), but the covisibility group holding it also
holds the images of the neighbouring places along the wall, and the group's PnP on their merged matches locks
onto a consensus one period of the structure off: no hypothesis lies at the true place. The map's *twin-free*
points (:meth:`semcond_core.guided.MapPoints.twins`: no look-alike elsewhere in the map — a box, a corner, not a
poster) cannot be one period off. This source matches the query keypoints to the twin-free points of the
*whole* map by appearance alone (``C_f`` ≥ ``min_similarity`` with the point's mean descriptor, mutual best) and
hands those 2D–3D matches to the verifier (:meth:`semcond_core.verification.Verifier.verify`, ``added=``): they
become candidates like the retrieved images' matches and their PnP pose one more hypothesis (source
``distinct``), weighed next to the others by the same rules — the whole-map test, the distinct-evidence rule,
the margins. More hypotheses can only add rivals or let the true place win through those rules.

Only the points whose twins are known are used: every point of a map small enough to index its twins up front
(``GuidedConfig.twins_up_front_max_points``), else those the queries' whole-map scores have indexed so far.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from .guided import GuidedConfig, MapPoints
from .types import Camera, Features
from .verification import ImageMatches

log = logging.getLogger(__name__)

#: ``ImageMatches.image`` of the distinct-points matches (no map image: they come from the whole map)
DISTINCT_IMAGE = -2
#: the hypothesis' source in the verifier
SOURCE = "distinct"


@dataclass(frozen=True)
class DistinctSourceConfig:
    enabled: bool = True
    min_similarity: float = 0.8      # C_f between the point's mean descriptor and the query keypoint
    min_matches: int = 12            # fewer mutual matches: no hypothesis
    block_points: int = 8192         # map points per similarity block (memory: block × query keypoints)

    def __post_init__(self) -> None:
        if not -1.0 <= self.min_similarity <= 1.0 or self.min_matches < 4 or self.block_points < 1:
            raise ValueError(f"DistinctSourceConfig needs min_similarity in [-1, 1], min_matches >= 4 and "
                             f"block_points >= 1, got {self.min_similarity}, {self.min_matches}, {self.block_points}")


def distinct_matches(points: MapPoints, features: Features, guided: GuidedConfig,
                     config: DistinctSourceConfig = DistinctSourceConfig()) -> ImageMatches | None:
    """Mutual best matches (``C_f`` ≥ ``config.min_similarity``) of the query keypoints to the points of ``points``
    that have no twin under ``guided``'s setting, among those whose twins are indexed; None below ``min_matches``."""
    if not config.enabled or len(features) == 0:
        return None
    twin, done = points.twin_index(guided.min_similarity, guided.twin_separation)
    rows = np.flatnonzero(done & ~twin)
    if not len(rows):
        return None
    qt = np.asarray(features.desc_texture, np.float32)
    qs = np.asarray(features.desc_semantic, np.float32)
    semantic = bool(points.ds.shape[1]) and qs.shape[1] == points.ds.shape[1]

    def sim_to(r: np.ndarray) -> np.ndarray:      # (keypoints, len(r)) C_f, keypoint-major (row arg-max is cheap)
        sim = qt @ points.dt[r].T
        if semantic:
            sim *= qs @ points.ds[r].T
        return sim
    best_kp_sim = np.full(len(features), -np.inf, np.float32)
    best_kp_row = np.full(len(features), -1, np.int64)     # index into rows
    for s in range(0, len(rows), config.block_points):
        sim = sim_to(rows[s:s + config.block_points])
        i = np.argmax(sim, axis=1)
        v = sim[np.arange(len(sim)), i]
        better = v > best_kp_sim
        best_kp_sim[better] = v[better]
        best_kp_row[better] = s + i[better]
    cand = np.unique(best_kp_row[best_kp_row >= 0])         # only the points some keypoint prefers need their best
    best_pt_kp = np.full(len(rows), -1, np.int64)
    if len(cand):
        best_pt_kp[cand] = np.argmax(sim_to(rows[cand]), axis=0)
    kp = np.flatnonzero((best_kp_sim >= config.min_similarity) & (best_kp_row >= 0))
    kp = kp[best_pt_kp[best_kp_row[kp]] == kp]               # mutual
    if len(kp) < config.min_matches:
        log.debug("distinct source: %d mutual matches (< %d)", len(kp), config.min_matches)
        return None
    return ImageMatches(DISTINCT_IMAGE, kp.astype(np.int64), points.ids[rows[best_kp_row[kp]]],
                        best_kp_sim[kp].astype(np.float32))


class DistinctPointsSource:
    """:func:`distinct_matches` against a localizer's whole map: its points come from ``localizer.map_points()``
    and their twin index (built in the node's warm-up)."""

    def __init__(self, localizer: Any, config: DistinctSourceConfig = DistinctSourceConfig()) -> None:
        self.localizer = localizer
        self.config = config

    def matches(self, features: Features, camera: Camera) -> ImageMatches | None:
        """The query's mutual matches to the map's twin-free points, or None below ``min_matches``."""
        return distinct_matches(self.localizer.map_points(), features,
                                self.localizer.config.verification.guided, self.config)
