"""2D–3D correspondences of a query against retrieved map images: the matching strategies.

``per_image``  match the query against each retrieved image's *whole* keypoint set (one-vs-many, one
               mutual-NN problem per image), keep the matches whose map keypoint has a 3D point, and per
               query keypoint the best-scoring one (the original path; what pairwise matchers such as
               LighterGlue need).
``union``      one mutual-NN problem (one GEMM per branch) of the query against the *union* of the
               retrieved images' keypoints **that have a 3D point** — keypoints without one could only
               be discarded after matching, so they are never compared. A query keypoint gets at most
               one match, its best over all retrieved images.
``segments``   the union's keypoints with a 3D point in one pass (one GEMM per branch, as
               :func:`~semcond_core.matching.match_one_to_many`), but mutual NN *per retrieved image*, then the
               best per query keypoint — ``per_image`` without the keypoints that have no 3D point.
``points``     direct 2D–3D: one descriptor per map point seen in the retrieved images (the mean of its
               observations' L2-normalised descriptors, re-normalised, per branch), one mutual-NN problem.

Each strategy returns ``(query keypoint idx, point3D id, score)``, one row per query keypoint, sorted by
query index. Which is the default is decided by measurement (``benchmarks/bench_correspondence.py``,
README "Performance"); methods whose matcher is two-view (``pairwise_only = True``) always use
``per_image``.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Any, Sequence

import numpy as np

from .errors import InputError
from .match_refs import freeze
from .types import Features

STRATEGIES = ("per_image", "segments", "union", "points")


def _empty() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)


def best_per_query(q: np.ndarray, p: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep, per query keypoint, the best-scoring row (ties: the first)."""
    if len(q) == 0:
        return _empty()
    order = np.lexsort((-s, q))
    q, p, s = q[order], p[order], s[order]
    first = np.r_[True, q[1:] != q[:-1]]
    return q[first], p[first], s[first]


def _subset(f: Features, rows: np.ndarray) -> Features:
    return Features(f.keypoints[rows], f.scores[rows], f.desc_texture[rows], f.desc_semantic[rows], f.image_size)


def _normalize_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return (x / np.maximum(n, 1e-12)).astype(np.float32)


class CorrespondenceMatcher:
    """Query features vs map images ``candidates`` of ``bundle`` with ``method`` → 2D–3D matches.

    The per-image restriction to keypoints with a 3D point is cached (``cache_size`` images)."""

    def __init__(self, bundle: Any, method: Any, strategy: str = "union", cache_size: int = 64) -> None:
        if strategy not in STRATEGIES:
            raise InputError(f"matching strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
        if getattr(method, "pairwise_only", False):
            strategy = "per_image"
        self.bundle = bundle
        self.method = method
        self.strategy = strategy
        self._cache: OrderedDict[int, tuple[Features, np.ndarray]] = OrderedDict()
        self._cache_size = max(1, int(cache_size))

    def __call__(self, features: Features, candidates: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cands = [int(c) for c in candidates]
        if not cands or len(features) == 0:
            return _empty()
        if self.strategy == "per_image":
            return self._per_image(features, cands)
        parts = [self._with_points(j) for j in cands]
        parts = [(f, p) for f, p in parts if len(p)]
        if not parts:
            return _empty()
        if self.strategy == "segments":
            matches = self.method.match_many(features, [f for f, _ in parts])
            return self._collect([p for _, p in parts], matches)
        pids = np.concatenate([p for _, p in parts])
        dt = np.concatenate([f.desc_texture for f, _ in parts])
        ds = np.concatenate([f.desc_semantic for f, _ in parts])
        if self.strategy == "points":
            pids, dt, ds = self._mean_per_point(pids, dt, ds)
        n = len(pids)
        ref = Features(np.zeros((n, 2), np.float32), np.zeros(n, np.float32), dt, ds, features.image_size)
        m = self.method.match(features, ref)
        if len(m) == 0:
            return _empty()
        q = np.asarray(m.idx0, np.int64)
        return best_per_query(q, pids[np.asarray(m.idx1, np.int64)], np.asarray(m.scores, np.float32))

    def per_image(self, features: Features, candidates: Sequence[int]) -> list[tuple[int, Features, np.ndarray, Any]]:
        """(map image, the features matched against, their point3D ids, matches) per candidate image: the
        image restricted to its keypoints with a 3D point (``per_image`` strategy: the whole image, ids −1
        where a keypoint has no point) — the per-image grouping that pose verification needs."""
        cands = [int(c) for c in candidates]
        if not cands or len(features) == 0:
            return []
        if self.strategy == "per_image":
            refs = [(self.bundle.features(j), np.asarray(self.bundle.point3D_ids(j), np.int64)) for j in cands]
        else:
            refs = [self._with_points(j) for j in cands]
        keep = [(j, f, p) for j, (f, p) in zip(cands, refs) if len(p)]
        matches = self.method.match_many(features, [f for _, f, _ in keep]) if keep else []
        return [(j, f, p, m) for (j, f, p), m in zip(keep, matches)]

    def prepare(self, images: Sequence[int]) -> int:
        """Build the per-image state of map images ``images`` now — their restriction to keypoints with a 3D
        point and the matcher's prepared blocks (:func:`~semcond_core.matching.prepare_references`) — instead
        of at their first query (the node's warm-up); returns how many the matcher prepared."""
        cfg = getattr(self.method, "matcher_config", None)
        if self.strategy == "per_image" or cfg is None:
            return 0
        from .matching import prepare_references

        return prepare_references([self._with_points(int(j))[0] for j in images], cfg)

    # ------------------------------------------------------------------ strategies
    def _per_image(self, features: Features, cands: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        refs = [self.bundle.features(j) for j in cands]
        matches = self.method.match_many(features, refs)
        return self._collect([np.asarray(self.bundle.point3D_ids(j), np.int64) for j in cands], matches)

    @staticmethod
    def _collect(point_ids: Sequence[np.ndarray], matches: Sequence[Any]) -> tuple[np.ndarray, np.ndarray,
                                                                                  np.ndarray]:
        """Per-image matches + each image's keypoint → point3D id table → best per query keypoint."""
        q_idx, p_ids, scores = [], [], []
        for table, m in zip(point_ids, matches):
            if len(m) == 0:
                continue
            pids = table[np.asarray(m.idx1, np.int64)]
            ok = pids >= 0
            q_idx.append(np.asarray(m.idx0, np.int64)[ok])
            p_ids.append(pids[ok])
            scores.append(np.asarray(m.scores, np.float32)[ok])
        if not q_idx:
            return _empty()
        return best_per_query(np.concatenate(q_idx), np.concatenate(p_ids), np.concatenate(scores))

    def _with_points(self, j: int) -> tuple[Features, np.ndarray]:
        hit = self._cache.get(j)
        if hit is not None:
            self._cache.move_to_end(j)
            return hit
        f = self.bundle.features(j)
        pids = np.asarray(self.bundle.point3D_ids(j), np.int64)
        rows = np.flatnonzero(pids >= 0)
        out = (freeze(_subset(f, rows)), pids[rows])          # read-only: the matcher prepares it once
        self._cache[j] = out
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    @staticmethod
    def _mean_per_point(pids: np.ndarray, dt: np.ndarray, ds: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
        order = np.argsort(pids, kind="stable")
        sp = pids[order]
        starts = np.flatnonzero(np.r_[True, sp[1:] != sp[:-1]])
        out = []
        for d in (dt, ds):
            if d.shape[1] == 0:
                out.append(np.zeros((len(starts), 0), np.float32))
                continue
            out.append(_normalize_rows(np.add.reduceat(d[order].astype(np.float64), starts, axis=0)))
        return sp[starts].astype(np.int64), out[0], out[1]
