"""Image retrieval for mapping pairs and localization: global-descriptor cosine top-k, pose-prior
neighbours and covisibility in a map.

Global descriptors come from the method (``Features.global_descriptor``); for a method that has
none, :func:`tiny_image_descriptor` gives a weak but usable stand-in (a normalised thumbnail).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from .mapbundle import MapBundle
    from .types import Pose

TINY_SIZE = (32, 24)  # (w, h) of the thumbnail descriptor


def _normalize_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(n, 1e-12)


def similarity(query_desc: np.ndarray, db_descs: np.ndarray) -> np.ndarray:
    """Cosine similarity of (G,) or (Q, G) queries to (M, G) database rows → (M,) or (Q, M)."""
    q = np.asarray(query_desc, dtype=np.float32)
    db = np.asarray(db_descs, dtype=np.float32)
    if db.ndim != 2:
        raise InputError(f"database descriptors must be (M, G), got shape {db.shape}")
    if q.shape[-1] != db.shape[1]:
        raise InputError(f"global descriptor size {q.shape[-1]} does not match the database's {db.shape[1]} "
                         "(map built with another method?)")
    return _normalize_rows(q) @ _normalize_rows(db).T


def retrieve(query_desc: np.ndarray, db_descs: np.ndarray, k: int,
             exclude: np.ndarray | list[int] | None = None) -> np.ndarray:
    """Indices of the ``k`` database rows most similar (cosine) to ``query_desc``, best first.

    ``exclude`` lists rows never returned (e.g. the query itself when it is in the database).
    """
    sim = similarity(np.asarray(query_desc).ravel(), db_descs).astype(np.float64)
    if exclude is not None and len(exclude):
        sim[np.asarray(exclude, dtype=np.int64)] = -np.inf
    k = int(min(max(k, 0), np.isfinite(sim).sum()))
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    top = np.argpartition(-sim, k - 1)[:k]
    return top[np.argsort(-sim[top], kind="stable")].astype(np.int64)


def covisible_neighbours(bundle: "MapBundle", image_idx: int, k: int) -> np.ndarray:
    """Up to ``k`` map images sharing the most 3D points with map image ``image_idx``, most first."""
    return np.array([j for j, _ in bundle.covisibility(int(image_idx))[: max(int(k), 0)]], dtype=np.int64)


def nearest_by_pose(bundle: "MapBundle", prior: "Pose", k: int, max_angle_deg: float = 75.0) -> np.ndarray:
    """Up to ``k`` map images whose camera centres are nearest the prior's, among those looking the
    same way (optical axes within ``max_angle_deg``; all images if none qualifies), nearest first."""
    centers = bundle.centers
    d = np.linalg.norm(centers - prior.center[None], axis=1)
    cos = bundle.viewing_directions @ prior.R[2]
    ok = cos >= np.cos(np.radians(max_angle_deg))
    cand = np.flatnonzero(ok) if ok.any() else np.arange(len(d))
    order = cand[np.argsort(d[cand], kind="stable")]
    return order[: max(int(k), 0)].astype(np.int64)


def covisible_expansion(bundle: "MapBundle", candidates: np.ndarray | list[int], n: int, seeds: int = 3) -> np.ndarray:
    """Up to ``n`` map images not in ``candidates`` that share the most 3D points with one of its first ``seeds``
    (the best retrieved), most shared first: the rest of the best retrieved places."""
    have = {int(i) for i in candidates}
    shared: dict[int, int] = {}
    for i in list(candidates)[:max(int(seeds), 0)]:
        for j, c in bundle.covisibility(int(i)):
            if j not in have:
                shared[j] = max(shared.get(j, 0), int(c))
    order = sorted(shared, key=lambda j: (-shared[j], j))
    return np.array(order[:max(int(n), 0)], dtype=np.int64)


def prior_candidates(bundle: "MapBundle", prior: "Pose", k: int, covisible_per_image: int = 3) -> np.ndarray:
    """Map images to match for a pose prior: its ``ceil(k/2)`` nearest images, then the covisible
    neighbours of those, then further nearest images (deduplicated), ``k`` in total at most."""
    k = max(int(k), 0)
    allnear = nearest_by_pose(bundle, prior, len(bundle))
    near = allnear[: (k + 1) // 2]
    out: list[int] = []
    for i in near:
        if int(i) not in out:
            out.append(int(i))
    for i in near:
        for j in covisible_neighbours(bundle, int(i), covisible_per_image):
            if int(j) not in out:
                out.append(int(j))
    for i in allnear[len(near):]:
        if len(out) >= k:
            break
        if int(i) not in out:
            out.append(int(i))
    return np.array(out[:k], dtype=np.int64)


def tiny_image_descriptor(image_bgr: np.ndarray) -> np.ndarray:
    """A (768,) L2-normalised descriptor: the zero-mean grey thumbnail (32×24) of the image."""
    import cv2

    img = np.asarray(image_bgr)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    thumb = cv2.resize(img.astype(np.float32), TINY_SIZE, interpolation=cv2.INTER_AREA).ravel()
    thumb -= thumb.mean()
    return _normalize_rows(thumb[None])[0]


def topk_neighbours(descs: np.ndarray, k: int, block_bytes: int = 64 << 20) -> np.ndarray:
    """(N, min(k, N−1)) indices of each row's ``k`` most similar other rows (cosine), best first.

    Computed in blocks of query rows so that memory stays at ``block_bytes`` of similarities, never an
    N×N matrix (a 100k-image map: 64 MB per block of 83 queries instead of 80 GB). Ties break toward the lower
    index.
    """
    db = _normalize_rows(descs)
    n = len(db)
    k = int(min(max(int(k), 0), n - 1))
    out = np.zeros((n, max(k, 0)), np.int64)
    if k == 0:
        return out
    rows = max(1, int(block_bytes) // (8 * n))
    for s in range(0, n, rows):
        sim = (db[s:s + rows] @ db.T).astype(np.float64)
        r = np.arange(sim.shape[0])
        sim[r, s + r] = -np.inf
        top = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        order = np.lexsort((top, -np.take_along_axis(sim, top, 1)), axis=1)  # best first, then lower index
        out[s:s + rows] = np.take_along_axis(top, order, 1)
    return out
