"""Query keypoints bucketed once per query for the radius searches of the whole-map scores.

:func:`semcond_core.guided.guided_score` pairs every map point projected at a pose with the query keypoints
within ``radius`` px; the verifier scores several poses of one query (the winner, its near rivals), so the
bucketing of the keypoints — a dense grid of ``radius``-sized cells, keypoints sorted by cell, start offsets
per cell — is built once per query (:class:`KeypointGrid`) and each pose only looks up its 3×3 cells.

Two ways to list the pairs, the same *set* of pairs (``test_keypoint_grid``):

* :meth:`KeypointGrid.pairs` — numpy, in a fixed order (by cell offset, then projected point, then keypoint
  of the cell in keypoint order): what :func:`semcond_core.guided.pairs_within` returns and the prior source's
  one-to-one selection relies on;
* :meth:`KeypointGrid.pairs_unordered` — a compiled (numba) pass, ~10–20× faster at 2048 keypoints, in another
  order (by projected point); only for callers whose result does not depend on the order (the whole-map score
  counts). Without numba it is :meth:`pairs`. The distance test is the same arithmetic (``dx·dx + dy·dy <= r²``
  in float64), so the set is bit-for-bit the same, boundary cases included.
"""
from __future__ import annotations

import functools
import logging

import numpy as np

log = logging.getLogger(__name__)

_EMPTY = (np.zeros(0, np.int64), np.zeros(0, np.int64))


@functools.lru_cache(maxsize=1)
def _kernel():
    """The compiled pair search, or None without numba (compiled on first use, cached on disk)."""
    from .match_kernels import available

    if not available():                                       # pragma: no cover - depends on the install
        log.info("numba is not installed: the keypoint grid uses its numpy path")
        return None
    import numba

    @numba.njit(cache=True, nogil=True)
    def pairs(uv, kps, order, start, lo0, lo1, w, h, cell, r2):   # pragma: no cover - compiled
        n = uv.shape[0]
        cx = np.empty(n, np.int64)
        cy = np.empty(n, np.int64)
        total = 0
        for pass_ in range(2):
            if pass_ == 1:
                out_a = np.empty(total, np.int64)
                out_b = np.empty(total, np.int64)
            k = 0
            for i in range(n):
                if pass_ == 0:
                    cx[i] = np.int64(np.floor(uv[i, 0] / cell)) - lo0
                    cy[i] = np.int64(np.floor(uv[i, 1] / cell)) - lo1
                x0, y0 = cx[i], cy[i]
                if x0 < 0 or y0 < 0 or x0 >= w or y0 >= h:
                    continue
                for dx in range(-1, 2):
                    x = x0 + dx
                    if x < 0 or x >= w:
                        continue
                    for dy in range(-1, 2):
                        y = y0 + dy
                        if y < 0 or y >= h:
                            continue
                        c = x * h + y
                        for s in range(start[c], start[c + 1]):
                            j = order[s]
                            ex = uv[i, 0] - kps[j, 0]
                            ey = uv[i, 1] - kps[j, 1]
                            if ex * ex + ey * ey <= r2:
                                if pass_ == 1:
                                    out_a[k] = i
                                    out_b[k] = j
                                k += 1
            total = k
        return out_a, out_b

    return pairs


def compiled() -> bool:
    """Whether :meth:`KeypointGrid.pairs_unordered` runs the compiled kernel."""
    return _kernel() is not None


class KeypointGrid:
    """``keypoints`` (N×2 px) bucketed in a dense grid of ``radius``-sized cells (module doc)."""

    def __init__(self, keypoints: np.ndarray, radius: float) -> None:
        self.keypoints = np.ascontiguousarray(keypoints, np.float64).reshape(-1, 2)
        self.radius = float(radius)
        if not len(self.keypoints):
            return
        cell = self.radius
        kc = np.floor(self.keypoints / cell).astype(np.int64)
        self.lo = kc.min(axis=0) - 1
        kc -= self.lo
        self.w, self.h = int(kc[:, 0].max() + 2), int(kc[:, 1].max() + 2)
        key = kc[:, 0] * self.h + kc[:, 1]
        self.order = np.argsort(key, kind="stable")
        self.start = np.zeros(self.w * self.h + 1, np.int64)
        np.cumsum(np.bincount(key, minlength=self.w * self.h), out=self.start[1:])

    def __len__(self) -> int:
        return len(self.keypoints)

    def pairs(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(index into ``uv``, keypoint index) of every pair closer than ``radius`` (``<=``), in the numpy
        order of the module doc."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        if not len(uv) or not len(self.keypoints):
            return _EMPTY
        w, h, start, order = self.w, self.h, self.start, self.order
        pc = np.floor(uv / self.radius).astype(np.int64) - self.lo
        ok = (pc[:, 0] >= 0) & (pc[:, 1] >= 0) & (pc[:, 0] < w) & (pc[:, 1] < h)   # else no keypoint within a cell
        idx = np.flatnonzero(ok)
        pc = pc[idx]
        out_a, out_b = [], []
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                x, y = pc[:, 0] + dx, pc[:, 1] + dy
                inb = (x >= 0) & (y >= 0) & (x < w) & (y < h)
                c = np.where(inb, x * h + y, 0)
                s = start[c]
                cnt = np.where(inb, start[c + 1] - s, 0)
                tot = int(cnt.sum())
                if not tot:
                    continue
                a = np.repeat(idx, cnt)
                off = np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt)
                out_a.append(a)
                out_b.append(order[np.repeat(s, cnt) + off])
        if not out_a:
            return _EMPTY
        a, b = np.concatenate(out_a), np.concatenate(out_b)
        close = np.sum((uv[a] - self.keypoints[b]) ** 2, axis=1) <= self.radius ** 2
        return a[close], b[close]

    def pairs_unordered(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pairs of :meth:`pairs` in another order (by ``uv`` row), from the compiled kernel when numba is
        installed: for callers that only count or reduce over them."""
        kernel = _kernel()
        uv = np.ascontiguousarray(uv, np.float64).reshape(-1, 2)
        if kernel is None or not len(uv) or not len(self.keypoints):
            return self.pairs(uv)
        return kernel(uv, self.keypoints, self.order, self.start, int(self.lo[0]), int(self.lo[1]), self.w, self.h,
                      self.radius, self.radius ** 2)
