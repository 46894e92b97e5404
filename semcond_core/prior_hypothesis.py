"""Prior-guided hypothesis source: give the place the tracking prior predicts a voice in the verification.

Retrieval by appearance may miss the true place of a view of repeated structure: every retrieved map image
then shows a place one period of the structure off, the verification weighs only wrong places and refuses
(rightly). When the node has a recent anchor (:meth:`semcond_core.gating.PoseGate.prediction`), this source
projects every map point predicted visible at the constant-velocity prediction — from the *whole* map, as
:func:`semcond_core.guided.guided_score` does — matches each to the query keypoints inside a window around
its projection (``C_f`` ≥ ``min_similarity`` with the point's mean descriptor, one-to-one, best similarity
first) and hands those 2D–3D matches to the verifier (:meth:`semcond_core.verification.Verifier.verify`,
``prior=``). The verifier solves PnP from them and weighs the result *next to* the retrieval-based hypotheses
(never instead of them); its whole-map test, the distinct-evidence rule and :meth:`PoseGate.choose` decide.

The window is the pixel footprint of the prediction's uncertainty at each point's depth:
``base_px + f · σ_m / z + f · σ_rad``, at most ``max_window_px``; ``σ`` comes from the prediction
(it grows with the time since the last pose). So that a wrong prior cannot lock itself in, a pose accepted
with this source's help is never an anchor (the tracker passes it to the gate as picked by the prior).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .guided import MapPoints, pairs_within
from .types import Camera, Features, Pose
from .verification import ImageMatches

log = logging.getLogger(__name__)

#: ``ImageMatches.image`` of the prior-guided matches (no map image: they come from the whole map)
PRIOR_IMAGE = -1
#: in ``LocalizationResult.disambiguated`` of a pose accepted once the prior-guided hypothesis was weighed
NOTE = "prior-guided hypothesis"


def helped(disambiguated: str) -> bool:
    """Whether a result's ``disambiguated`` note says the prior-guided hypothesis was weighed."""
    return NOTE in disambiguated


@dataclass(frozen=True)
class PriorSourceConfig:
    enabled: bool = True
    base_px: float = 4.0             # window floor around a projected point (localization noise)
    max_window_px: float = 48.0      # window cap (a wider one reaches the next period of repeated structure)
    min_similarity: float = 0.8      # C_f between the point's mean descriptor and the query keypoint
    min_matches: int = 12            # fewer matches: no hypothesis

    def __post_init__(self) -> None:
        if not (0 < self.base_px <= self.max_window_px) or not -1.0 <= self.min_similarity <= 1.0 or \
                self.min_matches < 4:
            raise ValueError(f"PriorSourceConfig needs 0 < base_px <= max_window_px, min_similarity in [-1, 1] "
                             f"and min_matches >= 4, got {self.base_px}, {self.max_window_px}, "
                             f"{self.min_similarity}, {self.min_matches}")


@dataclass(frozen=True)
class Prediction:
    """Where the tracking prior expects the camera (cam_from_world) and how far off it may be."""

    pose: Pose
    sigma_m: float
    sigma_deg: float


def _similarity_table(points: MapPoints, rows: np.ndarray, features: Features) -> np.ndarray:
    """``C_f`` of map points ``rows`` × every query keypoint, as :meth:`MapPoints.similarity` computes per pair
    (two matrix products: a wide window pairs each point with tens of keypoints, gathering them costs more)."""
    sim = points.dt[rows] @ np.asarray(features.desc_texture, np.float32).T
    if points.ds.shape[1] and features.desc_semantic.shape[1] == points.ds.shape[1]:
        sim *= points.ds[rows] @ np.asarray(features.desc_semantic, np.float32).T
    return sim


class PriorHypothesisSource:
    """Prior-guided 2D–3D matches against a localizer's whole map (module doc): its points come from
    ``localizer.map_points()`` (built on first use; the node's warm-up indexes them)."""

    def __init__(self, localizer: Any, config: PriorSourceConfig = PriorSourceConfig()) -> None:
        self.localizer = localizer
        self.config = config

    def matches(self, prediction: Prediction, features: Features, camera: Camera) -> ImageMatches | None:
        """The query's matches to the map points predicted visible at ``prediction``, or None when fewer than
        ``min_matches``."""
        cfg = self.config
        if not cfg.enabled or len(features) == 0:
            return None
        points = self.localizer.map_points()
        rows, uv = points.predicted_visible(prediction.pose, camera, self.localizer.config.verification.guided)
        if not len(rows):
            return None
        depth = prediction.pose.transform(points.xyz[rows])[:, 2]
        f = float(np.mean(np.diag(camera.K)[:2]))
        win = np.minimum(cfg.base_px + f * prediction.sigma_m / np.maximum(depth, 1e-6) +
                         f * math.radians(prediction.sigma_deg), cfg.max_window_px)
        kps = np.asarray(features.keypoints, np.float64)
        a, b = pairs_within(uv, kps, float(win.max()))
        close = np.sum((uv[a] - kps[b]) ** 2, axis=1) <= win[a] ** 2
        a, b = a[close], b[close]
        if not len(a):
            return None
        sim = _similarity_table(points, rows, features)[a, b]
        good = sim >= cfg.min_similarity
        a, b, sim = a[good], b[good], sim[good]
        order = np.argsort(-sim, kind="stable")       # one-to-one, the most similar pairs first
        a, b, sim = a[order], b[order], sim[order]
        _, first_a = np.unique(a, return_index=True)
        keep = np.zeros(len(a), bool)
        keep[first_a] = True                          # each point's best keypoint …
        a, b, sim = a[keep], b[keep], sim[keep]
        order = np.argsort(-sim, kind="stable")
        a, b, sim = a[order], b[order], sim[order]
        _, first_b = np.unique(b, return_index=True)  # … and each keypoint's best point among those
        a, b, sim = a[first_b], b[first_b], sim[first_b]
        if len(a) < cfg.min_matches:
            log.debug("prior source: %d matches (< %d)", len(a), cfg.min_matches)
            return None
        return ImageMatches(PRIOR_IMAGE, b.astype(np.int64), points.ids[rows[a]], sim.astype(np.float32))
