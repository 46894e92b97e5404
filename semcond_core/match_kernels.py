"""Compiled (numba) kernels of the fast matcher (:mod:`semcond_core.matching`), optional.

``available()`` tells whether numba is importable; without it the matcher runs the same steps as torch
ops (identical results). Kernels are compiled on first use and cached on disk by numba (``cache=True``).

* ``product_blocks`` — a chunk of the bf16 first stage in one pass: the float32 product of the two bf16
  GEMM outputs (viewed as ``uint16``), −inf fills of padded rows/columns, and the maxima of row blocks and
  column blocks that the block scan reads — what torch does in two conversions, a product, two fills and
  two reductions (~2× faster per chunk on this CPU, same values: every step is exact or one rounding).
* ``top2`` — best and second-best of every row and column of a float32 product in one pass: the small
  problems' screen (:func:`semcond_core.matching._small_core`), where torch's column arg-max is slow.
"""
from __future__ import annotations

import functools
import logging

import numpy as np

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=1)
def _numba():
    try:
        import numba
    except ImportError:                                       # pragma: no cover - depends on the install
        log.info("numba is not installed: the matcher uses its torch paths")
        return None
    return numba


def available() -> bool:
    return _numba() is not None


@functools.lru_cache(maxsize=1)
def kernels() -> dict:
    """The compiled kernels (compiled on first call; ``available()`` must be true)."""
    numba = _numba()
    if numba is None:
        raise RuntimeError("numba is not installed")
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _bits_to_f32(typingctx, x):
        sig = types.float32(types.uint32)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], ir.FloatType())
        return sig, codegen

    njit = numba.njit(cache=True, nogil=True, boundscheck=False)

    @njit
    def bf16(u):
        return _bits_to_f32(np.uint32(u) << np.uint32(16))

    @njit
    def product_blocks(rt, rs, nreal, pad, out, col_blocks, cb, row_blocks, rb):
        """The fast matcher's chunk statistics in one pass (what torch does in four: ``G.copy_(rt);
        G.mul_(rs.float())``, −inf fills, two block-maximum reductions).

        rt, rs: (ch, n1) bf16 bits; out = float32(rt)·float32(rs) (both conversions exact, one rounding),
        −inf in the columns ``pad`` and in rows >= ``nreal``; col_blocks (ch // cb, n1): column maxima of
        every ``cb`` rows (padded columns: any value); row_blocks (nreal, n1 // rb): row maxima of every
        ``rb`` columns."""
        ch, n1 = rt.shape
        acc = np.empty(n1, np.float32)
        row = np.empty(n1, np.float32)
        nb = n1 // rb
        for b in range(ch // cb):
            for j in range(n1):
                acc[j] = -np.inf
            for r in range(b * cb, b * cb + cb):
                if r >= nreal:
                    out[r, :] = -np.inf
                    continue
                for j in range(n1):
                    x = bf16(rt[r, j]) * bf16(rs[r, j])
                    row[j] = x
                    acc[j] = x if x > acc[j] else acc[j]
                for q in range(pad.shape[0]):
                    row[pad[q]] = -np.inf
                out[r, :] = row
                for q in range(nb):
                    m = row[q * rb]
                    for lane in range(1, rb):
                        y = row[q * rb + lane]
                        m = y if y > m else m
                    row_blocks[r, q] = m
            col_blocks[b, :] = acc

    @njit
    def top2(gt, gs, two, row_arg, row_v, col_arg, col_v):
        """Best and second-best of every row and column of C̃ = gt·gs (float32 matrices; ``two`` false:
        C̃ = gt): row_arg/col_arg the first index of the maximum, row_v/col_v (n, 2) the two largest values
        (a tie shows as equal values)."""
        n0, n1 = gt.shape
        for j in range(n1):
            col_v[j, 0] = -np.inf
            col_v[j, 1] = -np.inf
            col_arg[j] = -1
        for i in range(n0):
            m1 = np.float32(-np.inf)
            m2 = np.float32(-np.inf)
            a1 = -1
            for j in range(n1):
                x = gt[i, j] * gs[i, j] if two else gt[i, j]
                if x > m1:
                    m2 = m1
                    m1 = x
                    a1 = j
                elif x > m2:
                    m2 = x
                if x > col_v[j, 0]:
                    col_v[j, 1] = col_v[j, 0]
                    col_v[j, 0] = x
                    col_arg[j] = i
                elif x > col_v[j, 1]:
                    col_v[j, 1] = x
            row_arg[i] = a1
            row_v[i, 0] = m1
            row_v[i, 1] = m2

    return {"product_blocks": product_blocks, "top2": top2}
