"""Whole-map guided scoring of a pose hypothesis: does the query show what the map predicts there?

A pose hypothesis found from a few retrieved map images only says that *those* images' 3D points
reproject onto similar-looking query keypoints. With repeated structure (the same poster every metre)
a hypothesis one period off explains them just as well. The map as a whole tells the places apart: at
the right pose the distinct structure nearby (a box, the floor, a corner) lands on query keypoints that
look like it, at the wrong pose it does not.

:class:`MapPoints` holds, per 3D point of a map, its position, its mean texture and semantic descriptor
(L2-normalised over the observations) and the directions and distances it was observed from.
:func:`guided_score` projects every point *predicted visible* at the pose — in front of the camera,
inside the image and seen by some map image from a similar direction (``max_view_angle_deg``) and
distance (``max_scale_ratio``) — and counts the points that find a query keypoint within ``radius_px``
whose similarity to the point's descriptor (the method's product ``C_t · C_s``, or ``C_t`` alone when
the features have no semantic part) is at least ``min_similarity``. Occlusion is not modelled, so the
score compares hypotheses of one query with each other; it is not an absolute probability.
``GuidedScore.distinct`` counts the matched points that have no *twin* (a point elsewhere in the map that
looks the same, :meth:`MapPoints.twins`): the evidence that only this place explains.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .keypoint_grid import KeypointGrid
from .types import Camera, Features, Pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GuidedConfig:
    radius_px: float = 4.0            # a predicted point looks for query keypoints this close
    min_similarity: float = 0.8       # C_f between the point's mean descriptor and the keypoint's
    max_view_angle_deg: float = 45.0  # predicted visible: some map image saw it from this close a direction
    max_scale_ratio: float = 2.0      # … and from a distance within this factor
    max_contradiction_similarity: float = 0.3  # a point near keypoints all below this contradicts the pose
    max_points: int = 20000           # at most this many predicted points are tested (nearest first)
    twin_separation: float = 0.1      # a look-alike point (C_f ≥ min_similarity) farther than this × the point's
                                      # nearest observation distance is its *twin* (repeated structure elsewhere)
    twins_up_front_max_points: int = 20000  # maps up to this size index every point's twins at start-up (O(N²));
                                      # larger ones only the points they score, each once (O(N) per point)

    def __post_init__(self) -> None:
        if self.radius_px <= 0 or self.max_scale_ratio < 1 or not 0 < self.max_view_angle_deg <= 180:
            raise ValueError(f"invalid GuidedConfig {self}")


@dataclass(frozen=True)
class GuidedScore:
    predicted: int          # map points predicted visible at the pose
    matched: int            # of those, points with a similar-looking query keypoint within radius_px
    keypoints: int          # distinct query keypoints that matched a predicted point
    contradicted: int = 0   # predicted points with query keypoints within radius_px, none of them similar
    distinct: int = -1      # matched points without a twin elsewhere in the map (-1: not computed)

    @property
    def contradiction_rate(self) -> float:
        """contradicted / (matched + contradicted): how often the map's prediction is clearly wrong."""
        n = self.matched + self.contradicted
        return self.contradicted / n if n else 0.0


def _unit_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, 1e-12)


class MapPoints:
    """Per 3D point of a map bundle: xyz, mean descriptors, observation rays (see module doc).

    Build with :meth:`from_bundle` (reads every map image's features once)."""

    def __init__(self, xyz: np.ndarray, dt: np.ndarray, ds: np.ndarray, obs_point: np.ndarray,
                 obs_dir: np.ndarray, obs_dist: np.ndarray, ids: np.ndarray | None = None) -> None:
        self.xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        # the map's Point3D id per row (-1 where unknown: built without a bundle)
        self.ids = np.full(len(self.xyz), -1, np.int64) if ids is None else np.asarray(ids, np.int64)
        self.dt = _unit_rows(dt)
        self.ds = _unit_rows(ds) if ds.shape[1] else np.zeros((len(self.xyz), 0), np.float32)
        order = np.argsort(obs_point, kind="stable")
        self.obs_point = np.asarray(obs_point, np.int64)[order]     # point row per observation (sorted)
        self.obs_dir = np.asarray(obs_dir, np.float64)[order]      # unit vector point → observing camera
        self.obs_dist = np.asarray(obs_dist, np.float64)[order]
        self._twins: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._near: np.ndarray | None = None   # nearest observation distance per point (for twins)

    def __len__(self) -> int:
        return len(self.xyz)

    @classmethod
    def from_bundle(cls, bundle: Any) -> "MapPoints":
        pids_all, dts, dss, imgs = [], [], [], []
        for i in range(len(bundle)):
            pids = np.asarray(bundle.point3D_ids(i), np.int64)
            rows = np.flatnonzero(pids >= 0)
            if not len(rows):
                continue
            f = bundle.features(i)
            pids_all.append(pids[rows])
            dts.append(np.asarray(f.desc_texture[rows], np.float64))
            dss.append(np.asarray(f.desc_semantic[rows], np.float64))
            imgs.append(np.full(len(rows), i, np.int64))
        if not pids_all:
            z = np.zeros((0, 3))
            return cls(z, np.zeros((0, 1)), np.zeros((0, 0)), np.zeros(0, np.int64), z, np.zeros(0),
                       np.zeros(0, np.int64))
        pids = np.concatenate(pids_all)
        dt, ds, img = np.concatenate(dts), np.concatenate(dss), np.concatenate(imgs)
        uniq, row = np.unique(pids, return_inverse=True)
        xyz = bundle.points_xyz(uniq)
        ok = np.all(np.isfinite(xyz), axis=1)
        keep = ok[row]
        remap = np.cumsum(ok) - 1
        row, dt, ds, img = remap[row[keep]], dt[keep], ds[keep], img[keep]
        xyz = xyz[ok]
        n = len(xyz)
        mdt = np.zeros((n, dt.shape[1]))
        np.add.at(mdt, row, dt)
        mds = np.zeros((n, ds.shape[1]))
        if ds.shape[1]:
            np.add.at(mds, row, ds)
        centres = bundle.centers[img]
        ray = centres - xyz[row]
        dist = np.linalg.norm(ray, axis=1)
        return cls(xyz, mdt, mds, row, ray / np.maximum(dist, 1e-12)[:, None], dist, uniq[ok])

    def predicted_visible(self, pose: Pose, camera: Camera, config: GuidedConfig) -> tuple[np.ndarray, np.ndarray]:
        """(point rows, projected pixels) of the points predicted visible at ``pose`` (module doc)."""
        if not len(self.xyz):
            return np.zeros(0, np.int64), np.zeros((0, 2))
        pc = pose.transform(self.xyz)
        front = pc[:, 2] > 1e-9
        uv = np.full((len(pc), 2), -1.0)
        uv[front] = camera.project(pc[front])
        inside = front & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= camera.width - 1) & \
            (uv[:, 1] <= camera.height - 1)
        cand = np.flatnonzero(inside)                    # only the points inside the image need their rays
        obs = np.flatnonzero(inside[self.obs_point])     # … and only their observations
        ray = pose.center[None] - self.xyz[cand]
        dist = np.zeros(len(self.xyz))
        dist[cand] = np.linalg.norm(ray, axis=1)
        unit = np.zeros((len(self.xyz), 3))
        unit[cand] = ray / np.maximum(dist[cand], 1e-12)[:, None]
        op = self.obs_point[obs]
        cos_ok = np.einsum("ij,ij->i", self.obs_dir[obs], unit[op]) >= math.cos(math.radians(config.max_view_angle_deg))
        ratio = dist[op] / np.maximum(self.obs_dist[obs], 1e-12)
        obs_ok = cos_ok & (ratio <= config.max_scale_ratio) & (ratio >= 1.0 / config.max_scale_ratio)
        seen = np.zeros(len(self.xyz), bool)
        seen[op[obs_ok]] = True
        rows = np.flatnonzero(inside & seen)
        if len(rows) > config.max_points:
            rows = rows[np.argsort(pc[rows, 2], kind="stable")[:config.max_points]]
        return rows, uv[rows]

    def twins(self, min_similarity: float, separation: float, rows: np.ndarray | None = None,
              block_entries: int = 1 << 24) -> np.ndarray:
        """bool per point of ``rows`` (default: every point): the point has a look-alike elsewhere in the map —
        another point whose ``C_f`` with it is at least ``min_similarity`` and whose distance from it exceeds
        ``separation`` × the point's nearest observation distance (scale-free: a repeated poster one period
        away, not a duplicate of the same surface point). Each row is computed once per setting and cached
        (a row costs one pass over the map's descriptors: O(N) per row, O(N²) for the whole map), in blocks
        of at most ``block_entries`` similarities; so a large map pays only for the points scored."""
        key = (float(min_similarity), float(separation))
        n = len(self.xyz)
        if key not in self._twins:
            self._twins[key] = (np.zeros(n, bool), np.zeros(n, bool))      # (twin, computed)
        twin, done = self._twins[key]
        want = np.arange(n) if rows is None else np.asarray(rows, np.int64)
        todo = np.unique(want[~done[want]])
        if len(todo):
            if self._near is None:
                self._near = np.full(n, np.inf)
                np.minimum.at(self._near, self.obs_point, self.obs_dist)
            chunk = max(1, block_entries // max(n, 1))     # rows per block: at most block_entries similarities
            for s in range(0, len(todo), chunk):
                r = todo[s:s + chunk]
                sim = self.dt[r] @ self.dt.T
                if self.ds.shape[1]:
                    sim *= self.ds[r] @ self.ds.T
                i, j = np.nonzero(sim >= min_similarity)
                far = np.sum((self.xyz[r[i]] - self.xyz[j]) ** 2, axis=1) > (separation * self._near[r[i]]) ** 2
                twin[r[i[far]]] = True
            done[todo] = True
        return twin[want]

    def twin_index(self, min_similarity: float, separation: float) -> tuple[np.ndarray, np.ndarray]:
        """(twin, computed) bool per point for this setting as indexed so far by :meth:`twins` (copies)."""
        twin, done = self._twins.get((float(min_similarity), float(separation)),
                                     (np.zeros(len(self.xyz), bool), np.zeros(len(self.xyz), bool)))
        return twin.copy(), done.copy()

    def similarity(self, rows: np.ndarray, features: Features, kp: np.ndarray) -> np.ndarray:
        """C_f between map points ``rows`` and query keypoints ``kp`` (pairwise, same length)."""
        qt = np.asarray(features.desc_texture[kp], np.float32)
        s = np.einsum("ij,ij->i", self.dt[rows], qt)
        if self.ds.shape[1] and features.desc_semantic.shape[1] == self.ds.shape[1]:
            s = s * np.einsum("ij,ij->i", self.ds[rows], np.asarray(features.desc_semantic[kp], np.float32))
        return s


def pairs_within(uv: np.ndarray, keypoints: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(index into uv, index into keypoints) of all pairs closer than ``radius`` px: keypoints bucketed in a
    dense grid of ``radius``-sized cells (start offsets per cell), each uv looks in its 3×3 cells, in the fixed
    order of :meth:`semcond_core.keypoint_grid.KeypointGrid.pairs`."""
    return KeypointGrid(keypoints, radius).pairs(uv)


def guided_score(pose: Pose, camera: Camera, features: Features, points: MapPoints,
                 config: GuidedConfig = GuidedConfig(), distinct: bool = True,
                 grid: KeypointGrid | None = None) -> GuidedScore:
    """Score ``pose`` by guided matching of the query against the whole map (module doc); ``distinct``
    also counts the matched points that have no twin (:meth:`MapPoints.twins`). ``grid``: the query keypoints
    bucketed at ``config.radius_px`` once for all poses of the query (built here when None). Every count is
    order-free, so the pairs come from the compiled search (:meth:`KeypointGrid.pairs_unordered`) and the
    per-point maxima are boolean masks: the numbers of :func:`guided_score_reference`, bit for bit."""
    rows, uv = points.predicted_visible(pose, camera, config)
    if grid is None or grid.radius != float(config.radius_px):
        grid = KeypointGrid(np.asarray(features.keypoints, np.float64), config.radius_px)
    a, b = grid.pairs_unordered(uv)
    if not len(a):
        return GuidedScore(int(len(rows)), 0, 0, 0, 0 if distinct else -1)
    sim = points.similarity(rows[a], features, b)
    ok = sim >= config.min_similarity
    near = np.zeros(len(rows), bool)
    near[a] = True
    # best < max_contradiction_similarity for a point ⇔ none of its pairs reaches it (and none is NaN, which
    # the maximum would propagate)
    reached = np.zeros(len(rows), bool)
    reached[a[~(sim < config.max_contradiction_similarity)]] = True
    bad = int(np.count_nonzero(near & ~reached))
    hit = np.zeros(len(rows), bool)
    hit[a[ok]] = True
    matched = np.flatnonzero(hit)
    kp_hit = np.zeros(len(grid), bool)
    kp_hit[b[ok]] = True
    n_distinct = int(np.sum(~points.twins(config.min_similarity, config.twin_separation, rows[matched]))) \
        if distinct else -1
    return GuidedScore(int(len(rows)), int(len(matched)), int(np.count_nonzero(kp_hit)), bad, n_distinct)


def guided_score_reference(pose: Pose, camera: Camera, features: Features, points: MapPoints,
                           config: GuidedConfig = GuidedConfig(), distinct: bool = True) -> GuidedScore:
    """:func:`guided_score` as it was computed before the shared keypoint grid (ordered pairs, ``maximum.at``,
    ``unique``): the reference the tests and ``bench_verify_cost`` hold it to."""
    rows, uv = points.predicted_visible(pose, camera, config)
    kps = np.asarray(features.keypoints, np.float64)
    a, b = pairs_within(uv, kps, config.radius_px)
    if not len(a):
        return GuidedScore(int(len(rows)), 0, 0, 0, 0 if distinct else -1)
    sim = points.similarity(rows[a], features, b)
    ok = sim >= config.min_similarity
    best = np.full(len(rows), -np.inf)
    np.maximum.at(best, a, sim)
    near = np.isfinite(best)
    bad = int(np.sum(near & (best < config.max_contradiction_similarity)))
    matched = np.unique(a[ok])
    n_distinct = int(np.sum(~points.twins(config.min_similarity, config.twin_separation, rows[matched]))) \
        if distinct else -1
    return GuidedScore(int(len(rows)), int(len(matched)), int(len(np.unique(b[ok]))), bad, n_distinct)
