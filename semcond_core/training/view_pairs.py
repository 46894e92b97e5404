"""Which frames of a posed dataset (no depth) make training pairs: bounded, for any ``KIND:PATH``.

Two rules (``MultiviewSource.pairs``):

* ``gap`` — frames ``i, i + g`` for ``g = 1 .. max_gap`` in dataset order (ordered captures: Strecha,
  video-like scenes);
* ``nearest`` — for every frame, its ``neighbors`` nearest frames by camera centre among those whose optical
  axes differ by at most ``max_angle_deg`` (unordered collections such as internet photos, where the
  dataset order means nothing). Distances are in the scene's own units, so only their ranking is used.

Both work on at most ``max_frames`` frames (evenly spaced in dataset order) and keep at most ``max_pairs``
pairs (a seeded random subset), so the pair-cache build stays bounded whatever the scene's size.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

PAIR_RULES = ("gap", "nearest")


def subsample_frames(n: int, max_frames: int | None) -> list[int]:
    """Indices of at most ``max_frames`` of ``n`` frames, evenly spaced (all when ``None`` or ``n`` fits)."""
    if max_frames is None or n <= max_frames:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, int(max_frames)).round().astype(int).tolist()))


def gap_pairs(n: int, max_gap: int) -> list[tuple[int, int]]:
    return [(i, i + g) for g in range(1, max_gap + 1) for i in range(n - g)]


def axis_angles_deg(cam_from_world: Sequence[np.ndarray]) -> np.ndarray:
    """(n, n) angle between the optical axes (camera z in the world) of 4×4 ``cam_from_world`` matrices."""
    z = np.stack([np.asarray(T, dtype=np.float64)[2, :3] for T in cam_from_world])  # row 3 of R = z axis in world
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0)))


def centres(cam_from_world: Sequence[np.ndarray]) -> np.ndarray:
    out = []
    for T in cam_from_world:
        T = np.asarray(T, dtype=np.float64)
        out.append(-T[:3, :3].T @ T[:3, 3])
    return np.stack(out)


def nearest_pairs(cam_from_world: Sequence[np.ndarray], neighbors: int, max_angle_deg: float) -> list[tuple[int, int]]:
    """Undirected pairs (i < j): each frame with its ``neighbors`` nearest centres within ``max_angle_deg``."""
    n = len(cam_from_world)
    if n < 2:
        return []
    ang = axis_angles_deg(cam_from_world)
    c = centres(cam_from_world)
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    dist[ang > max_angle_deg] = np.inf
    np.fill_diagonal(dist, np.inf)
    out: set[tuple[int, int]] = set()
    for i in range(n):
        for j in np.argsort(dist[i], kind="stable")[:neighbors]:
            if np.isfinite(dist[i, j]):
                out.add((min(i, int(j)), max(i, int(j))))
    return sorted(out)


def cap_pairs(pairs: list[tuple[int, int]], max_pairs: int | None, seed: Sequence[int]) -> list[tuple[int, int]]:
    """At most ``max_pairs`` of ``pairs`` (a seeded random subset, kept in their order)."""
    if max_pairs is None or len(pairs) <= max_pairs:
        return list(pairs)
    keep = sorted(np.random.default_rng(list(seed)).choice(len(pairs), int(max_pairs), replace=False).tolist())
    return [pairs[k] for k in keep]


def select_view_pairs(cam_from_world: Sequence[np.ndarray], rule: str, max_gap: int = 3, neighbors: int = 4,
                      max_angle_deg: float = 45.0, max_pairs: int | None = None,
                      seed: Sequence[int] = (0,)) -> list[tuple[int, int]]:
    """Pairs of indices into ``cam_from_world`` by ``rule`` (module doc), capped at ``max_pairs``."""
    if rule == "gap":
        pairs = gap_pairs(len(cam_from_world), max_gap)
    elif rule == "nearest":
        pairs = nearest_pairs(cam_from_world, neighbors, max_angle_deg)
    else:
        raise ValueError(f"unknown pair rule {rule!r}; choose one of {', '.join(PAIR_RULES)}")
    return cap_pairs(pairs, max_pairs, seed)


__all__ = ["PAIR_RULES", "subsample_frames", "gap_pairs", "nearest_pairs", "cap_pairs", "select_view_pairs",
           "axis_angles_deg", "centres"]
