"""Compiled (numba) kernels of the fast matcher (:mod:`semcond_core.matching`), optional.

``available()`` tells whether numba is importable; without it the matcher runs the same steps as torch
ops (identical results). Kernels are compiled on first use and cached on disk by numba (``cache=True``).

* ``product_blocks`` — a chunk of the bf16 first stage in one pass: the float32 product of the two bf16
  GEMM outputs (viewed as ``uint16``), −inf fills of padded rows/columns, and the maxima of row blocks and
  column blocks that the block scan reads — what torch does in two conversions, a product, two fills and
  two reductions (~2× faster per chunk on this CPU, same values: every step is exact or one rounding).
* ``screen`` — the screen of :func:`semcond_core.matching._screen_core` (float32 GEMM outputs; bf16 bits also
  compile): per
  row and segment the maximum and whether it is the only entry within the row's error window, per column
  the best and second best — one pass of vectorised reductions and branch-free selects, where torch's
  column arg-max alone costs more than the GEMMs.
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
    from numba.extending import intrinsic, overload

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

    def as_f32(x):                                            # (typed below: bf16 bits or float32)
        raise NotImplementedError

    @overload(as_f32)
    def _as_f32(x):
        if x == types.uint16:
            return lambda x: bf16(x)
        return lambda x: x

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
    def lane_max(v, s, e):
        """max of v[s:e] in 16 lanes of elementwise maxima (a local lane array: the compiler vectorises it;
        a single running maximum it does not)."""
        acc = np.empty(16, np.float32)
        for lane in range(16):
            acc[lane] = -np.inf
        j = s
        while j + 16 <= e:
            for lane in range(16):
                x = v[j + lane]
                acc[lane] = x if x > acc[lane] else acc[lane]
            j += 16
        m = np.float32(-np.inf)
        while j < e:
            x = v[j]
            m = x if x > m else m
            j += 1
        for lane in range(16):
            m = acc[lane] if acc[lane] > m else m
        return m

    @njit
    def count_at_least(v, s, e, low):
        """(how many of v[s:e] are >= low, the sum of their indices): a pure reduction, so it vectorises."""
        c = 0
        js = 0
        for j in range(s, e):
            h = np.int64(v[j] >= low)
            c += h
            js += h * j
        return c, js

    @njit
    def screen(gt, gs, two, r0, seg, win, row_arg, c1, c2, ca):
        """One pass over rows r0.. of C̃ = gt·gs (the GEMM outputs of a row chunk: float32, or bf16 bits as
        uint16; the product in float32; ``two`` false: C̃ = gt). Rows, per segment (seg: column bounds):
        ``row_arg[i, k]`` = the column of the maximum when it is the only entry within ``win[i]`` of it,
        else −1 (undecided). Columns: running best
        ``c1``, second best ``c2`` (a tie shows as equal values) and the first row of the best ``ca``
        (int32), all updated with branch-free selects so that the loop vectorises."""
        ch, n1 = gt.shape
        K = seg.shape[0] - 1
        v = np.empty(n1, np.float32)
        for r in range(ch):
            i = r0 + r
            ii = np.int32(i)
            if two:
                for j in range(n1):
                    v[j] = as_f32(gt[r, j]) * as_f32(gs[r, j])
            else:
                for j in range(n1):
                    v[j] = as_f32(gt[r, j])
            for j in range(n1):
                x = v[j]
                a = c1[j]
                m = a if a < x else x
                c2[j] = c2[j] if c2[j] > m else m
                up = x > a                                    # strict: the lowest row stays first
                c1[j] = x if up else a
                ca[j] = ii if up else ca[j]
            for k in range(K):
                s, e = seg[k], seg[k + 1]
                m = lane_max(v, s, e)
                c, js = count_at_least(v, s, e, m - win[i])
                row_arg[i, k] = js if c == 1 else -1

    return {"product_blocks": product_blocks, "screen": screen}
