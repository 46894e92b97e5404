"""Query-independent parts of the one-vs-many matcher, prepared once per map image (issue #12, fourth round).

The node matches every query against ~10 retrieved map images whose descriptors never change. What the
fast matcher (:mod:`semcond_core.matching`) derives from a reference alone — its finite rows, those rows as
float32 tensors, and for the bf16 first stage the zero-padded, transposed bf16 block in the layout the GEMM
reads plus the per-column norm bounds — is computed on first use and kept here, so a query only
concatenates the blocks of its retrieved images.

Only :class:`~semcond_core.types.Features` whose descriptor arrays are **read-only** numpy arrays are
prepared (a writable array could change under the cache; ``freeze`` marks a map image's arrays read-only).
Entries are keyed by the object's identity (checked through a weak reference, so a recycled ``id`` is never
mistaken for it) and evicted least-recently-used. The results are those of the unprepared path: every
prepared quantity is computed row by row exactly as the concatenated path computes it.
"""
from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from typing import Any, Callable

import numpy as np
import torch

from .types import Features

#: map images kept prepared (~0.25 MB each at 520 keypoints × (64 + 152) dims)
CACHE_SIZE = 64
_ROW_BLOCK = 32                     # the fast path's column padding (matching._ROW_BLOCK)


class PreparedReference:
    """A reference image's finite rows and float32 rows per branch; ``bf16_block(b)`` (lazy): the
    (D, width) bf16 block of branch ``b`` zero-padded to whole row blocks, and the float64 norm bounds
    (‖x‖, ‖x̃‖, ‖x − x̃‖) of its ``width`` columns (zeros for padding)."""

    __slots__ = ("idx1", "B", "_bf16", "__weakref__")

    def __init__(self, idx1: torch.Tensor, B: list[torch.Tensor]) -> None:
        self.idx1 = idx1
        self.B = B
        self._bf16: dict[int, tuple[torch.Tensor, tuple[torch.Tensor, ...]]] = {}

    def bf16_block(self, b: int, side_norms: Callable[[torch.Tensor, torch.Tensor | None], tuple]) -> tuple:
        hit = self._bf16.get(b)
        if hit is None:
            X = self.B[b]
            n, D = X.shape
            width = -(-n // _ROW_BLOCK) * _ROW_BLOCK
            Xp = X if width == n else torch.cat([X, X.new_zeros((width - n, D))])
            x16 = Xp.to(torch.bfloat16)
            hit = self._bf16[b] = (x16.T.contiguous(), side_norms(Xp, x16.float().sub_(Xp)))
        return hit


def freeze(f: Features) -> Features:
    """Mark ``f``'s descriptor arrays read-only (so the matcher may prepare and cache them); returns ``f``."""
    for a in (f.desc_texture, f.desc_semantic):
        if isinstance(a, np.ndarray):
            a.flags.writeable = False
    return f


class _Cache:
    def __init__(self, size: int) -> None:
        self._d: OrderedDict[tuple, tuple[weakref.ref, PreparedReference]] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def get(self, f: Features, key: tuple, build: Callable[[], PreparedReference | None]) -> PreparedReference | None:
        k = (id(f),) + key
        with self._lock:
            hit = self._d.get(k)
            if hit is not None and hit[0]() is f:
                self._d.move_to_end(k)
                return hit[1]
        val = build()
        if val is None:
            return None
        with self._lock:
            self._d[k] = (weakref.ref(f), val)
            while len(self._d) > self._size:
                self._d.popitem(last=False)
        return val

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


_CACHE = _Cache(CACHE_SIZE)


def cacheable(f: Any) -> bool:
    return isinstance(f, Features) and all(isinstance(a, np.ndarray) and not a.flags.writeable
                                           for a in (f.desc_texture, f.desc_semantic))


def prepared(f: Features, mode: str, branches: Callable[[], list[torch.Tensor]],
             finite_rows: Callable[[list[torch.Tensor]], torch.Tensor]) -> PreparedReference | None:
    """``f``'s prepared reference for matching ``mode`` (``branches()``: its validated float32 tensors, one
    per branch, CPU), or None when ``f`` is not read-only."""
    if not cacheable(f):
        return None

    def build() -> PreparedReference:
        B = branches()
        ok = finite_rows(B)
        idx1 = torch.nonzero(ok).flatten()
        rows = B if idx1.numel() == B[0].shape[0] else [b[idx1].contiguous() for b in B]
        return PreparedReference(idx1, rows)
    return _CACHE.get(f, (mode,), build)


def clear() -> None:
    """Drop every prepared reference."""
    _CACHE.clear()
