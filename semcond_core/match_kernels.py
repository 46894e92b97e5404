"""Compiled (numba) kernels of the fast matcher (:mod:`semcond_core.matching`), optional.

``available()`` tells whether numba is importable; without it the matcher runs the same steps as torch
ops (identical results). Kernels are compiled on first use and cached on disk by numba (``cache=True``).

* ``product_blocks`` — a chunk of the bf16 first stage in one pass (row blocks on parallel threads,
  ``prange``): the float32 product of the two bf16
  GEMM outputs (viewed as ``uint16``), −inf fills of padded rows/columns, and the maxima of row blocks and
  column blocks that the block scan reads — what torch does in two conversions, a product, two fills and
  two reductions (~2× faster per chunk on this CPU, same values: every step is exact or one rounding);
  it also collects each row's candidate entries while the row is in cache (random reads of the chunk's
  product afterwards cost more than the product itself).
* ``candidates`` — the rest of the fast path's candidate search of a chunk (the columns'; the rows' when
  their slots overflowed), the same entries as its torch ops (block masks, ``nonzero``, gathers).
* ``screen`` — the screen of :func:`semcond_core.matching._screen_core` (float32 GEMM outputs; bf16 bits also
  compile): per
  row and segment the maximum and whether it is the only entry within the row's error window, per column
  the best and second best — one pass of vectorised reductions and branch-free selects, where torch's
  column arg-max alone costs more than the GEMMs.
* ``screen_par`` — ``screen`` in row chunks on parallel threads, each chunk with its own column best /
  second best / first row of the best, folded serially in row order (``merge_columns``: ties keep the
  earlier, lower row; a tie of bests counts as the second best), so row and column results are identical
  to one serial pass; the small route runs it (and its norm bounds on threads) from
  ``matching.SMALL_PARALLEL_MIN_ENTRIES`` similarities when the caller runs several torch threads under
  ``OMP_WAIT_POLICY=PASSIVE`` (:func:`passive_wait`).
* ``bf16_side`` — the bf16 first stage's operand of one side (the same bits as torch's conversion) and its
  float64 norm bounds (‖x‖, ‖x̃ − x‖, each + ``NORM_FLOOR``) in one pass (issue #12 round 7: ~8 torch ops and a transposed copy before,
  ~2.4 ms per 2048-keypoint pair in per-op overhead and temporaries).
* ``pair_dots_serial`` — ``pair_dots`` on the calling thread, for the exact recheck's few hundred to few
  thousand pairs (waking the parallel kernel's threads cost 0.2–0.6 ms per call there).
* ``small_mnn`` — everything of :func:`semcond_core.matching._small_core` after its two float32 GEMMs in one
  call (norm bounds, windows, ``screen``, exact values inside the windows of undecided rows/columns, mutual
  check, scores). Its float64 norm and dot reductions are compiled with ``fastmath={"reassoc", "contract"}``
  (vectorised, 5× on this CPU): the products are exact and a float64 sum in any order stays within the
  bounds' slack; no flag that assumes finite values, so a NaN/inf entry still shows in the norms.
"""
from __future__ import annotations

import functools
import logging
import os
import sys
from contextlib import contextmanager
from typing import Iterator

import numpy as np

log = logging.getLogger(__name__)

#: added to every norm bound of the matcher (float32 ``vector_norm`` or float64 sums alike: ``matching._side_norms``,
#: ``matching._bf16_side``, ``_norm_bounds`` here) so that the certificate's GEMM bounds hold where float32 underflows.
#: Derivation (D <= 2^20 entries per row; every float32 operation, IEEE gradual underflow *or* flush-to-zero /
#: denormals-are-zero — AMX bf16 GEMMs flush, measured — has an absolute error < 2^-126 besides its relative one):
#: (1) a float32 norm whose squares underflow (entries below ~2^-75 square to 0): its 2D − 1 operations add
#:     < 2D·2^-126·(1 + γ_D), so ‖x‖² <= (fl(‖x‖)²·(1 + 2u) + 2D·2^-126·(1 + γ_D)) / (1 − γ_D) and
#:     ‖x‖ <= fl(‖x‖)·f + √(4D)·2^-63 <= fl(‖x‖)·f + 2^-52 < fl(‖x‖)·f + τ (f = 1 + 2Du + 1e-6, sqrt(a + b) <= √a + √b);
#: (2) a GEMM entry: flushed or subnormal products, partial sums and outputs add < (2D + 1)·2^-126, flushed inputs
#:     < 2^-126·√D·(‖a‖ + ‖b‖) (Cauchy–Schwarz); the bound γ·(‖a‖ + τ)(‖b‖ + τ) exceeds γ·‖a‖‖b‖ by
#:     γτ(‖a‖ + ‖b‖) + γτ², with γ >= D·2^-24 for a float32 GEMM (γ_D), >= 2^-8 for bf16: γτ² >= D·2^-124 =
#:     4D·2^-126 >= (2D + 2)·2^-126 and γτ >= D·2^-74 >= √D·2^-126. The int8 branch's bound
#:     ‖a‖(‖e_b‖ + τ) + (‖e_a‖ + τ)(‖b̃‖ + τ) gains >= τ² = 2^-100, which covers its two float32 scale products'
#:     underflow (< 2·2^-126); the product of the branches propagates these absolute terms through the same
#:     formulas (every factor there is a bound that includes τ). The last float32 product's underflow
#:     (< 2^-126) is the 1e-36 of the windows.
#: For descriptors of norm ~1 this widens the windows by a relative ~2^-49: nothing changes there.
NORM_FLOOR = 2.0 ** -50
#: the widest descriptor the derivation above covers (D <= 2^20); ``matching`` refuses wider ones.
MAX_DIM = 2 ** 20


@functools.lru_cache(maxsize=1)
def _numba():
    try:
        import numba
    except ImportError:                                       # pragma: no cover - depends on the install
        log.info("numba is not installed: the matcher uses its torch paths")
        return None
    _keeping_torch_threads(numba.get_num_threads)()           # launch numba's pool now, torch's threads kept
    return numba


def available() -> bool:
    return _numba() is not None


def max_threads() -> int:
    """The size of numba's thread pool (1 without numba)."""
    numba = _numba()
    return 1 if numba is None else int(numba.config.NUMBA_NUM_THREADS)


@functools.lru_cache(maxsize=1)
def passive_wait() -> bool:
    """Whether OpenMP threads sleep at once when idle (``OMP_WAIT_POLICY=PASSIVE``, read once: libgomp reads
    it when loaded). torch's and numba's OpenMP pools are two libgomp copies here; with the default policy
    each spins after its parallel regions, and a numba region right after torch's GEMMs fights torch's
    spinning threads (measured at load ~3 on 2 cores: the small route's 2-thread screen 10-50x slower than
    1 thread), so the small route parallelises only under the passive policy."""
    return os.environ.get("OMP_WAIT_POLICY", "").strip().upper() == "PASSIVE"


@contextmanager
def threads(n: int) -> Iterator[None]:
    """Run the block with the parallel kernels on ``n`` threads (the caller's torch threads; numba's own
    default is every core), restored afterwards; a no-op without numba."""
    numba = _numba()
    if numba is None:
        yield
        return
    cur = numba.get_num_threads()
    k = max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    if k == cur:
        yield
        return
    numba.set_num_threads(k)
    try:
        yield
    finally:
        numba.set_num_threads(cur)




def _keeping_torch_threads(fn):
    """``fn`` that leaves torch's intra-op thread count as it found it. Launching numba's thread pool (its
    first parallel region, or its first ``get_num_threads``/``set_num_threads``) sets the launching thread's
    OpenMP thread count to numba's pool size (every core), and torch, reading the same OpenMP setting, then
    runs that thread's next ops on that many threads: a Ray map-building worker set to 1 thread extracted its
    next images on 2 after its first small-route match, with results different in the last bits
    (``test_ray_mapping``). So :func:`_numba` launches the pool at once through it (a parallel region that
    numba runs later, in any thread, leaves torch's count alone: measured)."""
    def call(*args):
        torch = sys.modules.get("torch")
        if torch is None:
            return fn(*args)
        cur = torch.get_num_threads()
        try:
            return fn(*args)
        finally:
            if torch.get_num_threads() != cur:
                torch.set_num_threads(cur)

    return call


@functools.lru_cache(maxsize=1)
def kernels() -> dict:
    """The compiled kernels (compiled on first call; ``available()`` must be true)."""
    numba = _numba()
    if numba is None:
        raise RuntimeError("numba is not installed")
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic, overload
    # Module globals, not closure cells: numba keys its disk cache on a function's closure variables, and a
    # kernel referencing another through a cell (a dispatcher, pickled with a per-process uuid) missed the
    # cache in every new process -- each map build or node start recompiled the kernels (7-140 s of JIT).
    global _approx, _as_f32, _bits_to_f32, _block_max32, _dot64, _dot_as, _entry_bound, _exact, _f32_bits
    global _f32_to_bits, _finite, _norm_bounds, _norm_rows, _norms_sides_par, _put, _thresholds, _window_arg
    global as_f32, bf16, bf16_side, candidates, count_at_least, lane_max, merge_columns, pair_dots
    global pair_dots_serial, product_blocks, refine_keep, screen, screen_par, small_mnn

    @intrinsic
    def _bits_to_f32(typingctx, x):
        sig = types.float32(types.uint32)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], ir.FloatType())
        return sig, codegen

    @intrinsic
    def _f32_to_bits(typingctx, x):
        sig = types.uint32(types.float32)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], ir.IntType(32))
        return sig, codegen

    njit = numba.njit(cache=True, nogil=True, boundscheck=False)

    @njit
    def _f32_bits(x):
        return np.int64(_f32_to_bits(x))
    njit_par = numba.njit(cache=True, nogil=True, boundscheck=False, parallel=True)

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
    def _put(X, n, f, x, a, b):
        X[n, 0] = f
        X[n, 1] = _f32_bits(x)
        X[n, 2] = a
        X[n, 3] = b

    @njit
    def _thresholds(blocks, seg_block, w, m):
        """m[k] = (the maximum of ``blocks`` of segment k) − w, in float32."""
        for k in range(m.shape[0]):
            m[k] = -np.inf
        for q in range(blocks.shape[0]):
            k = seg_block[q]
            x = blocks[q]
            m[k] = x if x > m[k] else m[k]
        for k in range(m.shape[0]):
            m[k] = m[k] - w

    @njit
    def _block_max32(row, s, t16):
        """max of row[s:s + 32] (the matcher's row blocks) as a tree of elementwise maxima over 16 lanes,
        which the compiler vectorises (a running maximum is a serial chain of compares: measured 1.19 → 0.67
        ms for a 1024 × 2048 chunk's pass, statistics only). Max is exact: the same value either way."""
        for lane in range(16):
            x, y = row[s + lane], row[s + 16 + lane]
            t16[lane] = x if x > y else y
        for w in (8, 4, 2, 1):
            for lane in range(w):
                x, y = t16[lane], t16[lane + w]
                t16[lane] = x if x > y else y
        return t16[0]

    @njit_par
    def product_blocks(rt, rs, nreal, pad, out, col_blocks, cb, row_blocks, rb, seg_block, w_row, slots, counts):
        """The fast matcher's chunk statistics in one pass (what torch does in four: ``G.copy_(rt);
        G.mul_(rs.float())``, −inf fills, two block-maximum reductions), row blocks in parallel threads.

        rt, rs: (ch, n1) bf16 bits; out = float32(rt)·float32(rs) (both conversions exact, one rounding),
        −inf in the columns ``pad`` and in rows >= ``nreal``; col_blocks (ch // cb, n1): column maxima of
        every ``cb`` rows (padded columns: any value); row_blocks (nreal, n1 // rb): row maxima of every
        ``rb`` columns. With ``slots`` (nreal, cap, 4) non-empty, also each row's candidates while the row
        is in cache — the row part of ``candidates`` (segments: ``seg_block`` per row block, K =
        ``seg_block.max() + 1``; ``w_row`` (nreal,)): ``slots[r, c]`` = (column, float32 bits, bf16 bits of
        rt, of rs), ascending columns, ``counts[r]`` how many there were (only ``cap`` stored)."""
        ch, n1 = rt.shape
        nb = n1 // rb
        cap = slots.shape[1]
        K = 0
        for q in range(seg_block.shape[0]):
            K = max(K, seg_block[q] + 1)
        for b in numba.prange(ch // cb):                      # row blocks are independent: threads
            acc = np.empty(n1, np.float32)
            row = np.empty(n1, np.float32)
            m = np.empty(K, np.float32)
            t16 = np.empty(16, np.float32)
            for j in range(n1):
                acc[j] = -np.inf
            for r in range(b * cb, b * cb + cb):
                if r >= nreal:
                    if out.shape[0]:
                        out[r, :] = -np.inf
                    continue
                for j in range(n1):
                    x = bf16(rt[r, j]) * bf16(rs[r, j])
                    row[j] = x
                    acc[j] = x if x > acc[j] else acc[j]
                for q in range(pad.shape[0]):
                    row[pad[q]] = -np.inf
                if out.shape[0]:                              # (an empty ``out``: not written)
                    out[r, :] = row
                if rb == 32:
                    for q in range(nb):
                        row_blocks[r, q] = _block_max32(row, q * rb, t16)
                else:
                    for q in range(nb):
                        mx = row[q * rb]
                        for lane in range(1, rb):
                            y = row[q * rb + lane]
                            mx = y if y > mx else mx
                        row_blocks[r, q] = mx
                if cap == 0:
                    continue
                _thresholds(row_blocks[r], seg_block, w_row[r], m)
                n = 0
                for q in range(nb):
                    t = m[seg_block[q]]
                    if row_blocks[r, q] >= t:
                        for c in range(q * rb, q * rb + rb):
                            x = row[c]
                            if x >= t:
                                if n < cap:
                                    _put(slots[r], n, c, x, rt[r, c], rs[r, c])
                                n += 1
                counts[r] = n
            col_blocks[b, :] = acc

    @njit
    def candidates(rt, rs, Bm, Bc, nreal, slots, counts, rb, cb, seg_block, K, w_row, col_max, w_col, inf_pad,
                   base, R, nr, C, nc, cap):
        """The fast matcher's candidate entries of one chunk (what its torch ops find with block masks,
        ``nonzero`` and gathers) from the two GEMM outputs rt, rs (bf16 bits; the product in float32, as in
        ``product_blocks``, padded columns (``inf_pad`` +inf) and rows >= nreal excluded). Rows: the ones
        ``product_blocks`` found (``slots``, ``counts``) when no row overflowed its slots, else, rows
        i < nreal: per segment k, ``t = max(Bm[i, blocks of k]) − w_row[i]``
        (float32); every entry of a block with ``Bm >= t`` whose value is ``>= t``. Columns: ``col_max``
        updated with the column maxima of ``Bc`` (in place), ``t_j = col_max_j − w_col_j + inf_pad_j``; every
        entry of a ``cb``-row block with ``Bc >= t_j`` whose value is ``>= t_j``. Each candidate is appended
        to R (rows) or C (columns): ``[0]`` flat index ``base + r·n1 + j``, ``[1]`` the float32 value,
        ``[2]``/``[3]`` the two GEMM outputs' bf16 bits (int64 columns of one (cap, 4) array; values as
        float32 bits). Returns (nr, nc, ok); ok is false when more than ``cap`` entries would be needed."""
        ch, n1 = rt.shape
        nbc = n1 // rb
        m = np.empty(K, np.float32)
        fused = True
        for i in range(nreal):
            fused = fused and counts[i] <= slots.shape[1]
        for i in range(nreal if fused else 0):
            for c in range(counts[i]):
                if nr >= cap:
                    return nr, nc, False
                R[nr, 0] = base + i * n1 + slots[i, c, 0]
                for f in range(1, 4):
                    R[nr, f] = slots[i, c, f]
                nr += 1
        for i in range(0 if fused else nreal):
            _thresholds(Bm[i], seg_block, w_row[i], m)
            for q in range(nbc):
                t = m[seg_block[q]]
                if Bm[i, q] >= t:
                    for c in range(q * rb, q * rb + rb):
                        x = bf16(rt[i, c]) * bf16(rs[i, c])
                        if x >= t and inf_pad[c] == 0:
                            if nr >= cap:
                                return nr, nc, False
                            _put(R, nr, base + i * n1 + c, x, rt[i, c], rs[i, c])
                            nr += 1
        nb = ch // cb
        thr = np.empty(n1, np.float32)
        for j in range(n1):
            mx = col_max[j]
            for b in range(nb):
                y = Bc[b, j]
                mx = y if y > mx else mx
            col_max[j] = mx
            thr[j] = (mx - w_col[j]) + inf_pad[j]
        for b in range(nb):
            for j in range(n1):
                t = thr[j]
                if Bc[b, j] >= t:
                    for r in range(b * cb, min(b * cb + cb, nreal)):
                        x = bf16(rt[r, j]) * bf16(rs[r, j])
                        if x >= t:
                            if nc >= cap:
                                return nr, nc, False
                            _put(C, nc, base + r * n1 + j, x, rt[r, j], rs[r, j])
                            nc += 1
        return nr, nc, True

    @njit
    def _entry_bound(b, x, i, j):
        """The per-entry GEMM error bound of ``matching._fast_core``'s refine for one branch (same
        operations in the same order): na_i·eb_j + ea_i·gb_j + extra·ga_i·gb_j + rel_in·na_i·nb_j."""
        na, ea, ga, nb, eb, gb = b
        return na[i] * eb[j] + ea[i] * gb[j] + x[0] * ga[i] * gb[j] + x[1] * na[i] * nb[j]

    @njit
    def refine_keep(I, J, V, g0, g1, two, b0, x0, b1, x1, keys, size):
        """``matching._fast_core``'s refine in one pass: per candidate the bound d of |C − C̃| (the
        ``_combine_bounds_np`` formula, same operation order), the best lower bound V − d per key, and
        whether V + d reaches it."""
        n = I.shape[0]
        u16 = 16 * 2.0 ** -24
        best = np.full(size, -np.inf)
        d = np.empty(n, np.float64)
        for k in range(n):
            i, j = I[k], J[k]
            e0 = _entry_bound(b0, x0, i, j)
            at = abs(g0[k])
            if two:
                e1 = _entry_bound(b1, x1, i, j)
                as_ = abs(g1[k])
                dd = e0 * (as_ + e1) + at * e1 + u16 * (at + e0) * (as_ + e1) + 1e-36
            else:
                dd = e0 + u16 * (at + e0) + 1e-36
            d[k] = dd
            v = V[k] - dd
            if v > best[keys[k]]:
                best[keys[k]] = v
        keep = np.empty(n, np.bool_)
        for k in range(n):
            keep[k] = V[k] + d[k] >= best[keys[k]]
        return keep

    @numba.njit(cache=True, nogil=True, boundscheck=False, fastmath={"reassoc", "contract"})
    def _dot_as(x, y, zero):
        """x·y of two float32 rows accumulated in ``zero``'s dtype, vectorised (``reassoc``: float64 sums of
        exact products stay within the recheck's slack; float32 sums within γ_D in any order, FMA included)."""
        acc = zero
        for d in range(x.shape[0]):
            acc += type(zero)(x[d]) * type(zero)(y[d])
        return acc

    @njit_par
    def pair_dots(a, b, i, j, out):
        """out[k] = a[i[k]]·b[j[k]] (float32 rows), accumulated in out's dtype (float64: every product
        exact, one rounding per addition; float32: within the usual γ_D bound), pairs on parallel threads."""
        for k in numba.prange(i.shape[0]):
            out[k] = _dot_as(a[i[k]], b[j[k]], out.dtype.type(0))

    @njit
    def pair_dots_serial(a, b, i, j, out):
        """``pair_dots`` on the calling thread: for the recheck's few hundred to few thousand pairs, where
        waking the parallel threads costs more than the dots (measured: 0.2–0.6 ms per call of 400–1000
        pairs on 2 threads, ~0.05 ms here)."""
        for k in range(i.shape[0]):
            out[k] = _dot_as(a[i[k]], b[j[k]], out.dtype.type(0))

    @numba.njit(cache=True, nogil=True, boundscheck=False, fastmath={"reassoc", "contract"})
    def bf16_side(X, f, bits):
        """The bf16 first stage's operand and its norm bounds in one pass (what ``X.to(torch.bfloat16)``
        and ``matching._side_norms`` do in ~6 torch ops): ``bits`` (n, D) = X rounded to bf16 (nearest, ties
        to even, as torch; NaN stays NaN); returns float64 (‖x‖·f, ‖x̃ − x‖·f) per row — sums of exact
        float64 squares (x̃ − x is exact in float64), so ``f`` (>= 1 + 2D·2^-24) covers their rounding with
        a wide margin."""
        n, D = X.shape
        nrm = np.empty(n, np.float64)
        err = np.empty(n, np.float64)
        for r in range(n):
            s = 0.0
            t = 0.0
            for d in range(D):
                x = X[r, d]
                u = _f32_to_bits(x)
                rne = (u + np.uint32(0x7FFF) + ((u >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)
                nan = (u & np.uint32(0x7FFFFFFF)) > np.uint32(0x7F800000)
                h = ((u >> np.uint32(16)) | np.uint32(0x40)) if nan else rne
                bits[r, d] = np.uint16(h)
                x64 = np.float64(x)
                y = np.float64(bf16(h)) - x64
                s += x64 * x64
                t += y * y
            nrm[r] = np.sqrt(s) * f + NORM_FLOOR                # (+ τ: a GEMM's underflow, see NORM_FLOOR)
            err[r] = np.sqrt(t) * f + NORM_FLOOR
        return nrm, err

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
            if K == 1:                                        # one segment (the small route): bounds 0 and
                m = lane_max(v, 0, n1)                        # n1 as such let the reductions vectorise from an
                c, js = count_at_least(v, 0, n1, m - win[i])  # aligned start: 0.51 vs 0.76 ms at 128 x 4096
                row_arg[i, 0] = js if c == 1 else -1
                continue
            for k in range(K):
                s, e = seg[k], seg[k + 1]
                m = lane_max(v, s, e)
                c, js = count_at_least(v, s, e, m - win[i])
                row_arg[i, k] = js if c == 1 else -1

    @njit
    def merge_columns(c1, c2, ca, p1, p2, pa):
        """Fold one chunk's column statistics (``p1``/``p2``/``pa``: best, second best, first row of the best,
        over rows that all come *after* the rows already in ``c1``/``c2``/``ca``) into the running ones:
        exactly what ``screen`` would have left after seeing both row sets in order. Best: the larger; on a
        tie the earlier rows' (lower) row, as ``screen``'s strict update keeps; second best: the largest
        of the two seconds and the smaller best (equal bests: the tie shows as equal values)."""
        for j in range(c1.shape[0]):
            a, x = c1[j], p1[j]
            lo = a if a < x else x
            s = c2[j] if c2[j] > p2[j] else p2[j]
            c2[j] = s if s > lo else lo
            up = x > a
            c1[j] = x if up else a
            ca[j] = pa[j] if up else ca[j]

    @njit_par
    def screen_par(gt, gs, two, seg, win, row_arg, c1, c2, ca, P):
        """``screen`` over all rows of gt/gs in ``P`` row chunks on parallel threads (``prange``), each chunk
        with its own column statistics (a (P, n1) workspace), folded serially in row order afterwards
        (``merge_columns``, O(P·n1)): row results and column statistics identical to one serial ``screen``
        call, ties included (see ``merge_columns``)."""
        n0, n1 = gt.shape
        C1 = np.empty((P, n1), np.float32)
        C2 = np.empty((P, n1), np.float32)
        CA = np.empty((P, n1), np.int32)
        for p in numba.prange(P):
            a, b = n0 * p // P, n0 * (p + 1) // P
            C1[p, :] = -np.inf
            C2[p, :] = -np.inf
            CA[p, :] = -1
            screen(gt[a:b], gs[a:b], two, a, seg, win, row_arg, C1[p], C2[p], CA[p])
        for p in range(P):
            merge_columns(c1, c2, ca, C1[p], C2[p], CA[p])

    # float64 sums of exact products (float32 × float32) in any order: "reassoc" lets the compiler vectorise
    # the reductions (5× on this CPU); "contract" (FMA) changes nothing when every product is exact. No
    # flag that assumes finite values: the norms must still show a NaN or inf entry.
    njit_sum = numba.njit(cache=True, nogil=True, boundscheck=False, fastmath={"reassoc", "contract"})

    @njit_sum
    def _norm_bounds(X, f):
        """Per row: a float64 upper bound of ‖x‖ (as ``matching._side_norms``: × f, + ``NORM_FLOOR``)."""
        out = np.empty(X.shape[0], np.float64)
        for r in range(X.shape[0]):
            x = X[r]
            acc = 0.0
            for d in range(X.shape[1]):
                acc += np.float64(x[d]) * np.float64(x[d])
            out[r] = np.sqrt(acc) * f + NORM_FLOOR
        return out

    @njit_sum
    def _dot64(x, y):
        """x·y of two float32 vectors in float64: every product exact, one rounding per addition, in the
        order the compiler vectorises (the definition's float64 GEMM uses yet another order: see
        ``matching``'s docstring)."""
        acc = 0.0
        for d in range(x.shape[0]):
            acc += np.float64(x[d]) * np.float64(y[d])
        return acc

    @njit_sum
    def _norm_rows(X, out, f, p, P):
        """``_norm_bounds`` of the ``p``-th of ``P`` row ranges of X, into ``out``."""
        n = X.shape[0]
        for r in range(n * p // P, n * (p + 1) // P):
            out[r] = np.sqrt(_dot64(X[r], X[r])) * f + NORM_FLOOR

    @numba.njit(cache=True, nogil=True, boundscheck=False, parallel=True, fastmath={"reassoc", "contract"})
    def _norms_sides_par(at, bt, as_, bs, ft, fs, two, P):
        """The norm bounds of all four operands (``_norm_bounds``; the semantic ones only when ``two``) in
        *one* parallel region of ``P`` chunks, each a row range of every operand: under
        ``OMP_WAIT_POLICY=PASSIVE`` every region wakes sleeping threads (tens of µs), and four regions
        (one per operand) cost more than the thin shapes' passes gained on two threads."""
        na, nb = np.empty(at.shape[0], np.float64), np.empty(bt.shape[0], np.float64)
        sa = np.empty(as_.shape[0] if two else 0, np.float64)
        sb = np.empty(bs.shape[0] if two else 0, np.float64)
        for p in numba.prange(P):
            _norm_rows(at, na, ft, p, P)
            _norm_rows(bt, nb, ft, p, P)
            if two:
                _norm_rows(as_, sa, fs, p, P)
                _norm_rows(bs, sb, fs, p, P)
        return na, nb, sa, sb

    @njit
    def _exact(at, bt, as_, bs, two, i, j):
        """The definition's C_f of pair (i, j): float64 dots, product, one float32 rounding."""
        t = _dot64(at[i], bt[j])
        if two:
            t *= _dot64(as_[i], bs[j])
        return np.float32(t)

    @njit
    def _approx(gt, gs, two, i, j):
        """C̃ at (i, j) in float32, as ``screen`` computes it."""
        return gt[i, j] * gs[i, j] if two else gt[i, j]

    @njit
    def _finite(x):
        """Whether every entry of ``x`` is finite (a norm of float32 values: their squares cannot overflow
        float64, so a NaN or inf entry is the only way to a non-finite norm)."""
        for k in range(x.shape[0]):
            if not np.isfinite(x[k]):
                return False
        return True

    @njit
    def _window_arg(at, bt, as_, bs, gt, gs, two, line, by_row, low):
        """The exact winner of one undecided row (``by_row``) or column ``line``: among the entries of its
        line whose C̃ is >= ``low`` (float64; the window holds the exact maximum and all its ties), the one
        of largest exact C_f, lowest index on ties; −1 when the window is empty (cannot happen for a finite
        line: its C̃ maximum is inside)."""
        n = gt.shape[1] if by_row else gt.shape[0]
        best, arg = np.float32(-np.inf), -1
        for k in range(n):
            i, j = (line, k) if by_row else (k, line)
            if np.float64(_approx(gt, gs, two, i, j)) >= low:
                v = _exact(at, bt, as_, bs, two, i, j)
                if arg < 0 or v > best:
                    best, arg = v, k
        return arg

    @njit
    def small_mnn(at, bt, as_, bs, gt, gs, two, g_t, g_s, P):
        """Exact MNN of one small pair from its float32 GEMM outputs gt (= at·btᵀ), gs (= as·bsᵀ; used when
        ``two``), in one compiled call: per-row norm bounds (which also find non-finite rows), the rigorous
        float32 windows of ``matching._windows`` (``g_t``/``g_s``: each GEMM's relative error bound γ_D, plus
        the input rounding when torch may use TF32/bf16 inside float32 GEMMs; combined for the product), the
        ``screen`` pass, the exact float64 values of only the entries inside the window of each undecided row
        and of each undecided column some row picked (rare: near-ties and ties), the mutual check and exact
        scores. Returns (i, j, score, status): status 0 done, 1 float32 could overflow, 2 a row holds a NaN or
        inf (for 1 and 2 the caller runs its general path)."""
        n0, n1 = gt.shape
        u = 2.0 ** -24
        Dt, Ds = at.shape[1], as_.shape[1]
        empty = np.zeros(0, np.int64)
        ft, fs = (1 + 2 * Dt * u + 1e-6) * (1 + g_t), 1 + 2 * Ds * u + 1e-6
        if P > 1:                                             # one parallel region for the four passes
            na, nb, sa, sb = _norms_sides_par(at, bt, as_, bs, ft, fs, two, P)
        else:
            na, nb = _norm_bounds(at, ft), _norm_bounds(bt, ft)   # ‖ã‖ bounds (float32 GEMM: ã = a)
            sa = _norm_bounds(as_, fs) if two else np.empty(0, np.float64)
            sb = _norm_bounds(bs, fs) if two else np.empty(0, np.float64)
        mx_a, mx_b = na.max(), nb.max()
        w_row = np.empty(n0, np.float64)
        w_col = np.empty(n1, np.float64)
        if two:
            mx_sa, mx_sb = sa.max(), sb.max()
            if not (_finite(na) and _finite(nb) and _finite(sa) and _finite(sb)):   # a NaN/inf entry
                return empty, empty, np.zeros(0, np.float32), 2
            for i in range(n0):
                err = g_t * na[i] * mx_b * sa[i] * mx_sb + na[i] * mx_b * g_s * sa[i] * mx_sb
                mag = na[i] * mx_b * sa[i] * (1 + g_s) * mx_sb * (1 + g_s)
                w_row[i] = 2 * (err + 16 * u * mag + 1e-36) * (1 + 1e-5)
            for j in range(n1):
                err = g_t * mx_a * nb[j] * mx_sa * sb[j] + mx_a * nb[j] * g_s * mx_sa * sb[j]
                mag = mx_a * nb[j] * mx_sa * (1 + g_s) * sb[j] * (1 + g_s)
                w_col[j] = 2 * (err + 16 * u * mag + 1e-36) * (1 + 1e-5)
            top = mx_a * mx_b * mx_sa * mx_sb * (1 + g_s) ** 2
        else:
            if not (_finite(na) and _finite(nb)):
                return empty, empty, np.zeros(0, np.float32), 2
            for i in range(n0):
                w_row[i] = 2 * (g_t * na[i] * mx_b + 16 * u * na[i] * mx_b + 1e-36) * (1 + 1e-5)
            for j in range(n1):
                w_col[j] = 2 * (g_t * mx_a * nb[j] + 16 * u * mx_a * nb[j] + 1e-36) * (1 + 1e-5)
            top = mx_a * mx_b
        if not top <= 1e30:                                   # (NaN-safe) float32 could overflow
            return empty, empty, np.zeros(0, np.float32), 1
        seg = np.array([0, n1], np.int64)
        row_arg = np.empty((n0, 1), np.int64)
        c1, c2 = np.full(n1, -np.inf, np.float32), np.full(n1, -np.inf, np.float32)
        ca = np.full(n1, -1, np.int32)
        if P > 1:                                             # row chunks on P threads (screen_par)
            screen_par(gt, gs, two, seg, w_row.astype(np.float32), row_arg, c1, c2, ca, P)
        else:
            screen(gt, gs, two, 0, seg, w_row.astype(np.float32), row_arg, c1, c2, ca)
        col_arg = np.full(n1, -2, np.int64)                   # -2: not needed yet
        oi, oj, osc = np.empty(n0, np.int64), np.empty(n0, np.int64), np.empty(n0, np.float32)
        n = 0
        for i in range(n0):
            j = row_arg[i, 0]
            if j < 0:                                         # undecided row: exact values inside its window
                m = np.float32(-np.inf)
                for k in range(n1):
                    x = _approx(gt, gs, two, i, k)
                    m = x if x > m else m
                j = _window_arg(at, bt, as_, bs, gt, gs, two, i, True, np.float64(m) - w_row[i])
            if col_arg[j] == -2:
                if np.float64(c1[j]) - c2[j] > w_col[j]:
                    col_arg[j] = ca[j]
                else:                                         # undecided column: likewise
                    col_arg[j] = _window_arg(at, bt, as_, bs, gt, gs, two, j, False, np.float64(c1[j]) - w_col[j])
            if col_arg[j] == i:
                oi[n], oj[n], osc[n] = i, j, _exact(at, bt, as_, bs, two, i, j)
                n += 1
        return oi[:n].copy(), oj[:n].copy(), osc[:n].copy(), 0

    return {"product_blocks": product_blocks, "small_mnn": small_mnn, "refine_keep": refine_keep, "candidates": candidates, "screen": screen, "screen_par": screen_par, "merge_columns": merge_columns,
            "pair_dots": pair_dots, "pair_dots_serial": pair_dots_serial, "bf16_side": bf16_side,
            "norm_bounds": _norm_bounds, "norms_sides_par": _norms_sides_par}
