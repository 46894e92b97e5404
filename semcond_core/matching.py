"""Product-similarity mutual nearest neighbours (DESIGN.md, "The method", step 4).

``C_f = (D¹_t D²_tᵀ) ⊙ (D¹_s D²_sᵀ)``; a match is a mutual nearest neighbour of ``C_f``. Modes
``"texture"`` (``C_t`` only) and ``"semantic"`` (``C_s`` only) are the ablations.

**Definition** (what :func:`mnn_reference` computes and every other path reproduces exactly):

* descriptors are cast to float32 (float16 upcasts exactly; float64 rounds once);
* ``C_t``, ``C_s`` are accumulated in float64 and multiplied in float64; ``C_f`` is that product
  rounded once to float32 — so the result does not depend on a BLAS' float32 summation order;
* row argmax / column argmax of ``C_f``; ties go to the **lowest index**; a match is a mutual pair;
* a row (either image) holding a NaN or inf in a descriptor it uses takes part in nothing;
* ``min_score`` (optional) keeps the mutual pairs with ``C_f >= min_score``;
* matches are sorted by ``idx0``; ``scores`` are the float32 ``C_f`` values.
The fast path's exact values come from a float64 dot per pair (another summation order than the
reference's float64 GEMM), so "identical" holds unless a similarity lies within ~1e-16 of a float32
rounding boundary *and* decides an argmax — never seen in the tests or benchmarks.

**Fast path** (``MatcherConfig.fast=True``, default): an approximate ``C̃`` with a *rigorous* error
bound, then an exact recheck of whatever the bound leaves undecided.

1. Approximate similarities, one block of ``chunk_size`` rows at a time. CPU default: int8 GEMMs
   (``torch._int_mm``, VNNI) of per-row quantised descriptors ``d̃ = s·round(d/s)``, ``s = max|d|/127``.
   The int32 accumulation is exact, so the only error is the quantisation residual ``e = d − d̃``:
   ``|a·b − ã·b̃| <= ‖a‖‖e_b‖ + ‖e_a‖‖b̃‖`` (an identity plus Cauchy–Schwarz, per pair, from the
   measured residual norms). bf16 (error from the residual + output rounding) and fp32
   (``γ_D‖a‖‖b‖``, widened when TF32/bf16 GEMMs are allowed) are selectable (``approx=``); CUDA uses
   fp32. Product: ``|C_t C_s − C̃_t C̃_s| <= δ_t(|C̃_s| + δ_s) + |C̃_t| δ_s``. Every norm bound carries
   ``match_kernels.NORM_FLOOR`` (2^-50, derived there): relative bounds alone fail where float32 underflows
   (a row of entries below ~2^-75 has float32 norm 0; AMX bf16 GEMMs flush subnormal products to zero).
2. In the same pass, maxima of 32-column blocks give every row's maximum ``m_i`` and maxima of 16-row
   blocks a running column maximum ``M_j``; only the blocks within the window ``2δ`` are read again, and
   their entries within it are the candidates: every entry that can be the exact argmax, ties included.
   A per-entry bound (``G ± δ_ij``) then drops candidates that cannot beat the best lower bound.
3. Only rows and columns that can take part in a mutual pair (a candidate pair that is both a row and a
   column candidate) are resolved. One candidate left: decided. Otherwise float32 dots with a
   rigorous bound decide, and the pairs still within it get float64 dots and the lowest-index rule.
   Mutual check, exact float64 scores, ``min_score``.
If the candidates explode (degenerate inputs, e.g. thousands of identical descriptors) or float32
could overflow, the call runs the exact chunked path instead; results are the same either way.
Chunk buffers are kept per thread between calls (page faults on fresh multi-MB buffers cost more than
the arithmetic); :func:`clear_workspace` frees them. On CPU only the GEMMs run with the caller's torch
threads; the bookkeeping between them runs single-threaded (``torch.set_num_threads(1)`` inside the call,
restored on exit): it is faster on those small tensors, and each parallel region costs a thread wake-up,
which on a loaded CPU with OpenMP's default active waiting takes milliseconds (measured: 2 threads,
load 3 on 2 cores, 2048 keypoints — 1.27 s per pair with every op parallel, 0.12 s like this, 23 ms
with ``OMP_WAIT_POLICY=PASSIVE``, which we recommend for processes sharing a CPU).

**Path by size** (``approx="auto"``, the default; :func:`auto_path` names it): on CPU with numba, a single
pair of at most ``SMALL_KERNEL_MAX_ENTRIES`` similarities (any shape: 1024 × 1024, 256 × 4096, ...) takes
``small_f32`` — :func:`mnn_match` goes straight to :func:`_small_core`: the naive matcher's two float32
GEMMs (the caller's threads, into a reused buffer), then one compiled call (norm bounds that also find
NaN/inf rows, windows, screen, exact values inside the windows of the few undecided rows and columns, mutual
check, exact scores); from ``SMALL_PARALLEL_MIN_ENTRIES`` similarities its screen and norm bounds run in row
chunks on the caller's torch threads (identical results; serial at one thread, and under OpenMP's default
spin-waiting, see :func:`match_kernels.passive_wait`); NaN/inf rows or a float32 overflow risk send the call to the general path. Otherwise
problems of at most ``TINY_EXACT_MAX_ENTRIES`` similarities run the exact float64 path; ``screen_f32``
(:func:`_screen_core`) is kept for explicit use; problems of at most ``SMALL_EXACT_MAX_ENTRIES`` run the
exact float64 path (below that the fast path's fixed bookkeeping costs more than it saves); larger ones the
fast path with a bf16 first stage on CPUs with AMX (bf16 GEMMs beat int8 VNNI there), int8 on CPUs with VNNI
and fp32 on the others (int8 GEMMs without VNNI were 20× slower than fp32, :func:`cpu_first_stage`);
CUDA uses fp32. The crossover ``small_f32`` → fast path at 1024² entries is measured (the constant's
comment); ``bench matching``'s ``size_sweep`` times the default against the naive fp32 GEMM at 64–4096
keypoints, square and unequal, on both descriptor sizes.

**Compiled kernels** (:mod:`semcond_core.match_kernels`, numba, optional): with a bf16 first stage, each
chunk's float32 product of the two GEMM outputs, the −inf fills of padded rows/columns and both block-maxima
reductions are one compiled pass instead of seven torch ops (same values, tested; 1.1–1.3× on the whole
matcher, ``bench matching``'s ``default_torch`` variant and ``stage_ablation``'s ``matching_kernels``).
Without numba every path runs its torch ops.

One-vs-many (:func:`match_one_to_many`) concatenates the references' descriptors (each padded to whole
32-column blocks): one GEMM per branch and chunk, row maxima per reference segment, column maxima as
usual; identical to the loop of one-vs-one calls.

An earlier round, on another machine (``benchmarks/bench_matching.py``; 2-core AMD EPYC Zen 4 with
avx512_bf16/VNNI, no AMX; torch 2.13 CPU, 2 threads, ``OMP_WAIT_POLICY=PASSIVE`` because the machine was
shared, load 1.6–3; fountain pair, 2048 keypoints; median ms per pair, two runs):

    ==========================================  =============  =============
    method                                      64+152 dims    256+256 dims
    ==========================================  =============  =============
    XFeat + LighterGlue (same run)              250 / 488      250 / 488
    naive fp32 torch (2 GEMMs, max(1), max(0))  32 / 66        83 / 58
    fast, int8 first stage (default)            22 / 31        34 / 37
    fast, bf16 first stage                      20 / 31        48 / 40
    fast, fp32 first stage                      26 / 52        82 / 58
    exact float64 chunked (``fast=False``)      43 / 86        146 / 93
    ==========================================  =============  =============

i.e. 11–16× (64+152) and 7.5–13× (256+256) faster than LighterGlue, every match identical to the
reference. At one thread, 2048 × 2048 × (256+256) costs ~29 ms: ~11 ms int8 GEMMs, ~18 ms bookkeeping
(int32→float conversions and scales ~4, block maxima ~2, candidate extraction ~4, quantisation ~3,
exact recheck and scores ~4). int8 GEMMs are ~2× bf16 and ~4× fp32 GEMMs here; the int8 window is wider
than bf16's (~3.5k vs ~2.7k row candidates at 2048), but the per-entry refinement and the mutual-pair
pruning leave ~1.8k float32 pair dots and float64 dots only for the ~970 final scores. A
lower-dimensional semantic branch (PCA with a residual bound) was evaluated and dropped: the
semantic descriptors are not low-rank (the default 152-d EfficientNet-Lite0 features of the fountain
pair: 64 principal components keep 88 % of the energy, residual norm ~0.35), so the bound decides
nothing.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import threading
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from . import match_kernels, match_refs
from .errors import InputError
from .runtime import cpu_flags
from .types import Features, Matches

log = logging.getLogger(__name__)

MODES: dict[str, tuple[str, ...]] = {
    "product": ("texture", "semantic"),
    "texture": ("texture",),
    "semantic": ("semantic",),
}
APPROX = ("auto", "int8", "bf16", "fp32")

_U32 = 2.0 ** -24          # float32 unit roundoff
_ROW_BLOCK = 32            # columns per block for the row statistics
_COL_BLOCK = 16            # rows per block for the column statistics
_NEG_INF = float("-inf")
_NORM_FLOOR = match_kernels.NORM_FLOOR   # added to every norm bound: float32 underflow (derived there)


@dataclass(frozen=True)
class MatcherConfig:
    mode: str = "product"          # "product" (C_t ⊙ C_s) | "texture" (C_t) | "semantic" (C_s) — ablations
    min_score: float | None = None  # keep mutual pairs with C_f >= min_score
    chunk_size: int | None = None  # rows per block (memory ~4 × chunk_size × N2 floats; results never change);
    #                                None: the fast path's blocks hold up to FAST_CHUNK_ENTRIES similarities (>= 1024
    #                                rows), the exact path's 1024 rows
    fast: bool = True              # approximate first stage + exact recheck; False = exact float64 chunked path
    approx: str = "auto"           # first stage of the fast path: auto (by size and CPU, fp32 on CUDA) | int8 | bf16 | fp32
    device: str | None = None      # run on this device (numpy inputs are moved there); None = the inputs' device

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InputError(f"MatcherConfig.mode must be one of {', '.join(MODES)}; got {self.mode!r}")
        if self.chunk_size is not None and int(self.chunk_size) < 1:
            raise InputError(f"MatcherConfig.chunk_size must be >= 1, got {self.chunk_size}")
        if self.approx not in APPROX:
            raise InputError(f"MatcherConfig.approx must be one of {', '.join(APPROX)}; got {self.approx!r}")
        if self.min_score is not None and not np.isfinite(float(self.min_score)):
            raise InputError(f"MatcherConfig.min_score must be finite or None, got {self.min_score}")


# ----------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------
def empty_matches() -> Matches:
    return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


def _as_tensor(x, name: str, device: torch.device | None) -> torch.Tensor:
    if x is None:
        raise InputError(f"{name} is required for this matching mode (got None)")
    if isinstance(x, torch.Tensor):
        t = x.detach() if x.requires_grad else x
    else:
        try:
            arr = np.ascontiguousarray(np.asarray(x))
            if arr.flags.writeable:
                t = torch.from_numpy(arr)
            else:                       # read-only (a map image, semcond_core.match_refs): never written
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    t = torch.from_numpy(arr)
        except (TypeError, ValueError) as err:
            raise InputError(f"{name} must be a numpy array or torch tensor of floats: {err}") from err
    if t.dim() != 2:
        raise InputError(f"{name} must be 2-D (N, D); got shape {tuple(t.shape)}")
    if not (t.is_floating_point() or t.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)):
        raise InputError(f"{name} must hold real numbers; got dtype {t.dtype}")
    if device is not None and t.device != device:
        t = t.to(device)
    if t.dtype != torch.float32:
        t = t.to(torch.float32)
    return t if t.is_contiguous() else t.contiguous()


def _device_of(*xs) -> torch.device:
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def _branches(dt0, dt1, ds0, ds1, mode: str, device: str | None = None
              ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], int, int]:
    """Validated float32 (A, B) pairs for the branches ``mode`` uses, on one device (``device``, else the
    inputs')."""
    if mode not in MODES:
        raise InputError(f"matching mode must be one of {', '.join(MODES)}; got {mode!r}")
    dev = torch.device(device) if device else _device_of(dt0, dt1, ds0, ds1)
    raw = {"texture": (dt0, dt1, "dt0", "dt1"), "semantic": (ds0, ds1, "ds0", "ds1")}
    out = []
    n0 = n1 = None
    for branch in MODES[mode]:
        a, b, na, nb = raw[branch]
        A, B = _as_tensor(a, na, dev), _as_tensor(b, nb, dev)
        if A.shape[1] != B.shape[1]:
            raise InputError(f"{branch} descriptors have different sizes: {na} is {A.shape[1]}-d, {nb} is {B.shape[1]}-d")
        if A.shape[1] > match_kernels.MAX_DIM:
            raise InputError(f"{na}/{nb} are {A.shape[1]}-d: the exact matcher's error bound is derived for at most "
                             f"{match_kernels.MAX_DIM} dimensions (match_kernels.NORM_FLOOR); reduce the descriptor size")
        if A.shape[1] == 0 and (A.shape[0] or B.shape[0]):
            hint = " (this extractor has no semantics: use mode='texture')" if branch == "semantic" else ""
            raise InputError(f"{na}/{nb} are 0-dimensional; mode {mode!r} needs {branch} descriptors{hint}")
        if n0 is not None and (A.shape[0] != n0 or B.shape[0] != n1):
            raise InputError(f"texture and semantic descriptors disagree on the keypoint counts: "
                             f"({n0}, {n1}) vs ({A.shape[0]}, {B.shape[0]})")
        n0, n1 = A.shape[0], B.shape[0]
        out.append((A, B))
    return out, int(n0), int(n1)


# ----------------------------------------------------------------------------------------------
# reference: the definition, brute force, numpy
# ----------------------------------------------------------------------------------------------
def mnn_reference(dt0, dt1, ds0=None, ds1=None, mode: str = "product", min_score: float | None = None) -> Matches:
    """Brute-force definition: full float64 matrix rounded to float32, argmax rows/cols (ties → lowest
    index), mutual check, optional ``min_score``. Slow and memory-hungry (N1 × N2 float64) on purpose."""
    branches, n0, n1 = _branches(dt0, dt1, ds0, ds1, mode)
    if n0 == 0 or n1 == 0:
        return empty_matches()
    np_br = [(a.cpu().numpy().astype(np.float64), b.cpu().numpy().astype(np.float64)) for a, b in branches]
    ok0 = np.all([np.isfinite(a).all(1) for a, _ in np_br], axis=0)
    ok1 = np.all([np.isfinite(b).all(1) for _, b in np_br], axis=0)
    C = None
    for a, b in np_br:
        a = np.where(ok0[:, None], a, 0.0)
        b = np.where(ok1[:, None], b, 0.0)
        S = a @ b.T
        C = S if C is None else C * S
    with np.errstate(over="ignore"):
        C = C.astype(np.float32)                              # beyond float32: ±inf, ties
    C[~ok0, :] = -np.inf
    C[:, ~ok1] = -np.inf
    r = C.argmax(axis=1)                 # numpy: first occurrence on ties
    c = C.argmax(axis=0)
    i = np.arange(n0)
    keep = ok0 & ok1[r] & (c[r] == i)
    i, j = i[keep], r[keep]
    s = C[i, j]
    if min_score is not None:
        k = s >= np.float32(min_score)
        i, j, s = i[k], j[k], s[k]
    return Matches(i.astype(np.int64), j.astype(np.int64), s.astype(np.float32))


# ----------------------------------------------------------------------------------------------
# exact chunked path (torch, any device)
# ----------------------------------------------------------------------------------------------
def _exact_core(A_list, B_list, seg_bounds, chunk: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Exact float64 chunked MNN of finite A rows vs B columns split into segments [s, e).
    Returns per segment (i, j_local, score) numpy arrays."""
    n0 = A_list[0].shape[0]
    dev = A_list[0].device
    A64 = [a.double() for a in A_list]
    B64 = [b.double() for b in B_list]
    out = []
    for s, e in seg_bounds:
        n1 = e - s
        row_best = torch.empty(n0, dtype=torch.long, device=dev)
        row_val = torch.empty(n0, dtype=torch.float32, device=dev)
        col_val = torch.full((n1,), _NEG_INF, dtype=torch.float32, device=dev)
        col_best = torch.zeros(n1, dtype=torch.long, device=dev)
        for r0 in range(0, n0, chunk):
            r1 = min(n0, r0 + chunk)
            C = None
            for a, b in zip(A64, B64):
                S = a[r0:r1] @ b[s:e].T
                C = S if C is None else C.mul_(S)
            C = C.float()
            v, idx = C.max(dim=1)                         # first maximal index on ties
            row_best[r0:r1], row_val[r0:r1] = idx, v
            cv, ci = C.max(dim=0)
            better = cv > col_val                         # strictly: earlier (lower) rows win ties
            col_val = torch.where(better, cv, col_val)
            col_best = torch.where(better, ci + r0, col_best)
        i = torch.arange(n0, device=dev)
        keep = col_best[row_best] == i
        out.append((i[keep].cpu().numpy(), row_best[keep].cpu().numpy(), row_val[keep].cpu().numpy()))
    return out


# ----------------------------------------------------------------------------------------------
# fast path: approximate first stage with a rigorous bound + exact recheck
# ----------------------------------------------------------------------------------------------
class _Branch:
    """One similarity branch in the approximate first stage.

    ``raw(r0, r1, out)`` → the GEMM of rows r0:r1 against all columns (int32 / bf16 / float32), *before*
    the optional row/column scales ``row_scale`` / ``col_scale``; ``G`` = scaled ``raw``. For every pair,
    with exact arithmetic outside the GEMM, ``|a_i·b_j − G_ij| <= ‖a_i‖‖e_bj‖ + ‖e_ai‖‖b̃_j‖
    + extra·‖ã_i‖‖b̃_j‖ + rel_in·‖a_i‖‖b_j‖`` (the identity a·b − ã·b̃ = a·e_b + e_a·b̃ and
    Cauchy–Schwarz; ``extra`` covers accumulation/output rounding inside the GEMM, ``rel_in`` inputs
    rounded again inside it, e.g. TF32). ``err_row`` / ``err_col``: that bound maximised over the other
    side; ``numpy_bounds`` gives the per-row vectors for the per-entry bound. Float32 roundings of the
    elementwise combination are covered by the caller's slack.
    """

    row_scale: torch.Tensor | None = None
    col_scale: torch.Tensor | None = None

    def _set_bounds(self, side0: tuple, side1: tuple, extra: float, rel_in: float = 0.0) -> None:
        """``side*`` = (‖x‖, ‖x̃‖, ‖x − x̃‖) per row, float64 upper bounds (see :func:`_side_norms`)."""
        (na, ga, ea), (nb, gb, eb) = side0, side1
        self.v0, self.v1 = side0, side1
        self.extra, self.rel_in = extra, rel_in
        self.err_row = na * eb.max() + ea * gb.max() + extra * ga * gb.max() + rel_in * na * nb.max()
        self.err_col = na.max() * eb + ea.max() * gb + extra * ga.max() * gb + rel_in * na.max() * nb
        self.mag0, self.mag1 = na, nb
        self.gmag0 = ga * (1 + extra) + (rel_in * na if rel_in else 0.0)
        self.gmag1 = gb * (1 + extra) + (rel_in * nb if rel_in else 0.0)

    def numpy_bounds(self) -> dict:
        (na, ga, ea), (nb, gb, eb) = self.v0, self.v1
        out = {k: v.cpu().numpy() for k, v in (("na", na), ("ga", ga), ("ea", ea), ("nb", nb), ("gb", gb), ("eb", eb))}
        out["extra"], out["rel_in"] = self.extra, self.rel_in
        out["rs"] = None if self.row_scale is None else self.row_scale.double().cpu().numpy()
        out["cs"] = None if self.col_scale is None else self.col_scale.double().cpu().numpy()
        return out


def _side_norms(X: torch.Tensor, resid: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Float64 upper bounds of (‖x‖, ‖x̃‖, ‖x − x̃‖) per row from float32 ``X`` and the float32 residual
    ``resid`` = x̃ − x as computed (None: x̃ = x). The float32 norm is within D·2^-24 relative of the
    true one; the computed residual within 4·2^-24·|x_k| per entry of the true one. Every bound has
    ``match_kernels.NORM_FLOOR`` added: where squares underflow float32 (entries below ~2^-75: the float32
    norm is 0) and where a GEMM's products underflow, relative bounds alone are wrong (derived there)."""
    D = X.shape[1]
    f = 1 + 2 * D * _U32 + 1e-6
    n = torch.linalg.vector_norm(X, dim=1).double().mul_(f).add_(_NORM_FLOOR)   # + τ: underflow (see there)
    if resid is None:
        return n, n, torch.zeros_like(n)                         # (x̃ = x: no residual)
    e = torch.linalg.vector_norm(resid, dim=1).double().mul_(f).add_(n, alpha=4 * _U32).add_(_NORM_FLOOR)
    return n, n + e, e                                          # ‖x̃‖ <= ‖x‖ + ‖x − x̃‖


def _bf16_side(X: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """float32 CPU ``X`` (n, D) → (x̃ in bf16, the same bits as ``X.to(torch.bfloat16)``; the float64 bounds
    (‖x‖, ‖x̃‖, ‖x − x̃‖) of :func:`_side_norms`), from one compiled pass (``match_kernels`` ``bf16_side``;
    the torch ops cost ~0.6 ms per 2048 × 152 side in per-op overhead and temporaries)."""
    n, D = X.shape
    bits = np.empty((n, D), np.uint16)
    nrm, res = match_kernels.kernels()["bf16_side"](X.detach().contiguous().numpy(), 1 + 2 * D * _U32 + 1e-6, bits)
    nrm = torch.from_numpy(nrm)                                # (both with match_kernels.NORM_FLOOR added)
    e = torch.from_numpy(res).add_(nrm, alpha=4 * _U32)
    return torch.from_numpy(bits).view(torch.bfloat16), (nrm, nrm + e, e)


def _quantize_int8(X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, tuple]:
    """Per-row symmetric int8: x̃ = s·q, s = max|x| / 127, q = round(x / s) in [-127, 127]."""
    amax = torch.maximum(X.amax(dim=1), X.amin(dim=1).neg_()).clamp_min_(1e-30)   # max |x|, no temporary
    q = (X * (127.0 / amax)[:, None]).round_()
    q8 = q.to(torch.int8)
    scale = amax / 127.0
    resid = q.mul_(scale[:, None]).sub_(X)                    # x̃ − x, in place
    return q8, scale, _side_norms(X, resid)


class _Int8Branch(_Branch):
    """int8 × int8 → int32 (exact) with per-row scales: ã = s_a·round(a / s_a), s_a = max|a| / 127."""

    def __init__(self, A: torch.Tensor, B: torch.Tensor) -> None:
        D = A.shape[1]
        qa8, sa, side0 = _quantize_int8(A)
        qb8, sb, side1 = _quantize_int8(B)
        # torch 2.13's CPU _int_mm returns wrong sums for K == 1: zero-pad K to a multiple of 4
        pad = (-D) % 4
        if pad:
            qa8 = torch.cat([qa8, qa8.new_zeros((qa8.shape[0], pad))], dim=1)
            qb8 = torch.cat([qb8, qb8.new_zeros((qb8.shape[0], pad))], dim=1)
        self.qa = qa8.contiguous()
        self.qbT = qb8.T                                       # a transposed view is as fast
        self.row_scale, self.col_scale = sa, sb
        # the int32 sum is exact; its conversion to float32 rounds only when it can exceed 2^24
        self._set_bounds(side0, side1, _U32 if D * 127 * 127 >= 2 ** 24 else 0.0)

    def raw(self, r0: int, r1: int, out: torch.Tensor | None = None) -> torch.Tensor:
        if out is None:
            return torch._int_mm(self.qa[r0:r1], self.qbT)    # int32
        return torch._int_mm(self.qa[r0:r1], self.qbT, out=out)

    out_dtype = torch.int32


class _Bf16Branch(_Branch):
    """bf16 inputs, float32 accumulation inside oneDNN, output rounded to bf16 (unit roundoff 2^-8)."""

    def __init__(self, A: torch.Tensor, B: torch.Tensor | None, prepared: tuple | None = None) -> None:
        """``prepared``: (B̃ᵀ in bf16, B's side norms) computed beforehand (``B`` unused)."""
        D = A.shape[1]
        if A.device.type == "cpu" and match_kernels.available():
            self.a, side0 = _bf16_side(A)                      # one compiled pass per side (see there)
            if prepared is None:
                b, side1 = _bf16_side(B)
                prepared = (b.T, side1)                        # a transposed view: the GEMM is as fast
        else:
            self.a = A.to(torch.bfloat16)
            side0 = _side_norms(A, self.a.float().sub_(A))
            if prepared is None:
                b = B.to(torch.bfloat16)
                prepared = (b.T.contiguous(), _side_norms(B, b.float().sub_(B)))
        self.bT = prepared[0]
        extra = (2.0 ** -8 + _gamma(D)) * (1 + 2.0 ** -8)
        self._set_bounds(side0, prepared[1], extra)

    def raw(self, r0: int, r1: int, out: torch.Tensor | None = None) -> torch.Tensor:
        return torch.mm(self.a[r0:r1], self.bT, out=out)       # bf16

    out_dtype = torch.bfloat16


class _Fp32Branch(_Branch):
    """float32 GEMM: |error| <= γ_D ‖a‖‖b‖; when torch may use TF32/bf16 inside float32 GEMMs
    (``torch.set_float32_matmul_precision`` other than "highest", CUDA ``allow_tf32``) the input
    rounding is added."""

    def __init__(self, A: torch.Tensor, B: torch.Tensor) -> None:
        D = A.shape[1]
        self.a, self.bT = A, B.T.contiguous()
        self._set_bounds(_side_norms(A, None), _side_norms(B, None), _gamma(D), _fp32_gemm_rel_in(A.device))

    def raw(self, r0: int, r1: int, out: torch.Tensor | None = None) -> torch.Tensor:
        return torch.mm(self.a[r0:r1], self.bT, out=out)

    out_dtype = torch.float32


def _fp32_gemm_rel_in(dev: torch.device) -> float:
    """Relative input rounding inside a float32 GEMM: 0, or TF32/bf16's (8-bit significand, truncating or
    not) when torch may use them (``torch.set_float32_matmul_precision`` other than "highest", CUDA
    ``allow_tf32``)."""
    if torch.get_float32_matmul_precision() != "highest" or (
            dev.type == "cuda" and torch.backends.cuda.matmul.allow_tf32):
        return 2 * 2.0 ** -7 + 2.0 ** -14
    return 0.0


def _gamma(D: int) -> float:
    """γ_D = D·u / (1 − D·u), u = 2^-24: |a·b − fl32(a·b)| <= γ_D ‖a‖‖b‖ for a float32 dot of depth D in any
    summation order (plus :func:`_fp32_gemm_rel_in` × ‖a‖‖b‖ when the GEMM may round its inputs)."""
    return D * _U32 / (1 - D * _U32)


_BRANCHES = {"int8": _Int8Branch, "bf16": _Bf16Branch, "fp32": _Fp32Branch}


class _Fallback(Exception):
    """Candidates exploded (degenerate inputs): use the exact path."""


class _NonFinite(Exception):
    """A row holds a NaN or inf: the general path drops it (it takes part in nothing)."""


#: "auto" on CPU: problems of at most this many similarity entries (n0 × n1) run the exact float64 path —
#: below it the fast path's fixed bookkeeping costs more than it saves (``bench matching``'s size sweep)
SMALL_EXACT_MAX_ENTRIES = 640 * 640
#: "auto" on CPU with numba, one reference: from above ``TINY_EXACT_MAX_ENTRIES`` up to this many entries the
#: float32 screen (:func:`_screen_core`: float32 GEMMs, one compiled screening pass, rigorous certificate)
#: beats both the exact and the fast path (``bench matching``'s size sweep; at load 3–5: 9.2 vs 11.2 ms at
#: 1024, 16.6 vs 19.1 ms at 1536 keypoints; the fast path wins from 2048 on)
SCREEN_MAX_ENTRIES = 1024 * 1024   # issue #12 round 4: = SMALL_KERNEL_MAX_ENTRIES, i.e. auto no longer picks
#                                     the screen (the small kernel wins up to 1024², the fast path from there:
#                                     13.6 vs 17.3 ms at 1536, bench matching's size sweep); kept for explicit use
#: ... and below this the exact float64 path is cheapest (0.70 vs 0.98 ms at 128, 1.32 vs 1.46 ms at 256)
TINY_EXACT_MAX_ENTRIES = 256 * 256
#: "auto" on CPU with numba, one reference, up to this many entries (any shape): :func:`_small_core` (the
#: float32 GEMMs and one compiled call for the rest) — the fastest exact path at 64–1024 keypoints and never
#: slower than the naive fp32 GEMM there (issue #12 round 5). Crossover with the bf16 fast path, measured
#: round-robin (load ~3.7): 1024² 4.9 vs 8.9 ms (64+152 dims), 11.1 vs 14.3 ms (256+256); 1536² 10.4 vs
#: 12.9 ms (64+152) but 26.2 vs 20.8 ms (256+256); 1024 × 2048 14.3 vs 21.2 (64+152), 25.9 vs 21.5 (256+256):
#: above 1024² the fast path wins at 256+256 (the reasoning module's size), so the limit stays here
SMALL_KERNEL_MAX_ENTRIES = 1024 * 1024
#: ... and from this many entries its screen (product, row top-2, column top-2: the pass that costs as much
#: as the naive matcher's product and reductions, which torch runs on its threads) runs in row chunks on the
#: caller's torch threads (``match_kernels`` ``screen_par``; identical results). Measured 2-thread / 1-thread
#: pass (``bench_matching_screen_threads``, fountain descriptors, 60 rounds): load 3.2–4.4: 0.73–0.76 at
#: 256 × 4096, 0.79–0.84 at 1024², 0.86–0.93 at 4096 × 256, 0.90–0.92 at 128 × 4096, ~1.0 at 768², 1.08–1.11
#: at 640²; load 4.4–5.8: 0.87–1.0 at 1M entries but 1.05–1.06 at 128 × 4096, so the limit sits above it
#: (session 9, after the screen's one-segment fix made the serial pass ~1.5× faster: 2-thread / 1-thread
#: whole call, 4 blocks of 40 rounds at load 2.0–3.5, 1.00–1.09 at 128 × 4096, 256 × 4096, 4096 × 256,
#: 1024², 512 × 2048, 2048 × 512, both dims — 22 of 24 blocks slower; not re-measured on a quiet machine,
#: where round 6's gains came from, so the limit stays)
SMALL_PARALLEL_MIN_ENTRIES = 768 * 1024
#: ... and wide single pairs (n1 >= 2·n0, at least ``SMALL_TRANSPOSE_MIN_ENTRIES``) of at least this many rows are solved transposed (n1 × n0; same
#: results): the float32 GEMM with the long side as its output rows measured faster (round-robin in random
#: order, load ~7: 256 × 4096 tall / wide 0.67 at 256 dims, 0.84 at 64; 512 × 2048 0.67; whole matcher
#: 0.80–0.86 at 256 × 4096, 0.74–0.84 at 256 × 2048, 0.87–0.94 at 512 × 2048), not at 64–128 rows (1.00–1.09)
SMALL_TRANSPOSE_MIN_ROWS = 192
SMALL_TRANSPOSE_MIN_ENTRIES = 512 * 1024
#: one-vs-many: the padded column count is a multiple of this (zero columns), so that the GEMM shapes of
#: successive queries repeat — oneDNN builds a kernel per new shape, 7–15 ms per bf16 GEMM on this CPU, and
#: caches it (the node's 10 retrieved images give a different column count every query)
_ONE_TO_MANY_COLUMNS = 256
#: the fast path's blocks (``MatcherConfig.chunk_size=None``) hold up to this many similarities: each block costs
#: fixed work (GEMM calls, parallel-region wake-ups, per-block kernels), and one 2048-row block at 2048 × 2048
#: measured faster than two of 1024 (round-robin, load ~1: 11.0 vs 12.5 ms at 64+152 dims, 14.6 vs 16.1 ms at
#: 256+256; at 4096 × 4096, 2048 vs 1024 rows: 34.2 vs 33.5 and 43.4 vs 43.6 ms, so no larger)
FAST_CHUNK_ENTRIES = 2048 * 2048
_EXACT_CHUNK_ROWS = 1024         # rows per block of the exact float64 path (and the fast path's least)
_SCREEN_CHUNK_ENTRIES = 1 << 21  # rows per chunk of a screen: ~this many similarities (8 MB per float32 GEMM)


@functools.lru_cache(maxsize=1)
def _cpu_flags() -> frozenset[str]:
    return cpu_flags()         # read once: auto_path asks per call


def auto_path(n0: int, n1: int, segments: int, device: torch.device | str = "cpu") -> str:
    """Which path ``approx="auto"`` takes for n0 × n1 similarities over ``segments`` references:
    ``small_f32`` (:func:`_small_core`), ``screen_f32`` (:func:`_screen_core`), ``exact`` (float64 chunked)
    or ``fast_<first stage>``."""
    dev = torch.device(device)
    if dev.type == "cpu":
        if segments == 1 and match_kernels.available() and n0 * n1 <= SMALL_KERNEL_MAX_ENTRIES:
            return "small_f32"
        if n0 * n1 <= TINY_EXACT_MAX_ENTRIES:
            return "exact"
        if segments == 1 and match_kernels.available() and n0 * n1 <= SCREEN_MAX_ENTRIES:
            return "screen_f32"
        if n0 * n1 <= SMALL_EXACT_MAX_ENTRIES:
            return "exact"
    return f"fast_{_resolve_approx('auto', dev)}"


def cpu_first_stage(flags: frozenset[str]) -> str:
    """The fast path's first stage for a CPU with these ``/proc/cpuinfo`` flags: bf16 with AMX (its bf16 GEMMs beat
    int8 VNNI there, measured), int8 with VNNI (AVX-512 or AVX), else fp32. Without VNNI int8 GEMMs are emulated:
    on a 2-core AMD EPYC Zen 3 (AVX2 only; ``bench matching --quick``, README) the fast path at 2048 keypoints took
    int8 360 ms, bf16 250 ms, fp32 31 ms, and the node answered in 915 ms instead of ~110."""
    if "amx_bf16" in flags:
        return "bf16"
    if "avx512_vnni" in flags or "avx_vnni" in flags:
        return "int8"
    return "fp32"


def _resolve_approx(approx: str, dev: torch.device) -> str:
    """"auto": :func:`cpu_first_stage` on CPU, fp32 on CUDA."""
    if approx == "auto" or dev.type != "cpu":
        if dev.type != "cpu":
            return "fp32"
        return cpu_first_stage(_cpu_flags())
    return approx


def _combine_bounds_np(vals: list[np.ndarray], errs: list[np.ndarray]) -> np.ndarray:
    """Per-entry bound of |C − Ĉ| for C = Π_b C_b, Ĉ = Π_b G_b, given |C_b − G_b| <= δ_b (float64):
    |C_t C_s − G_t G_s| <= δ_t (|G_s| + δ_s) + |G_t| δ_s; plus slack for float32 roundings/underflow."""
    if len(vals) == 1:
        return errs[0] + 16 * _U32 * (np.abs(vals[0]) + errs[0]) + 1e-36
    (gt, gs), (dt, ds) = vals, errs
    at, as_ = np.abs(gt), np.abs(gs)
    return dt * (as_ + ds) + at * ds + 16 * _U32 * (at + dt) * (as_ + ds) + 1e-36


_WS = threading.local()
_WS_MAX_BYTES = 128 << 20       # per thread; larger requests are allocated per call


def _workspace(slot: int, shape: tuple[int, int], dtype: torch.dtype, dev: torch.device) -> torch.Tensor:
    """A (shape, dtype) buffer from this thread's workspace (grown on demand, kept between calls; the view
    of the last shape asked for is kept too: repeated calls of one size cost a dict look-up)."""
    n = shape[0] * shape[1]
    if n * dtype.itemsize > _WS_MAX_BYTES // 4:
        return torch.empty(shape, dtype=dtype, device=dev)
    pool = getattr(_WS, "pool", None)
    if pool is None:
        pool = _WS.pool = {}
    key = (slot, dtype, dev)
    ent = pool.get(key)
    if ent is None or ent[0].numel() < n or ent[1] != shape:
        # kept buffers and views are made outside inference mode: one made inside could not be written
        # (``out=``) by a later call outside it
        with torch.inference_mode(False):
            if ent is None or ent[0].numel() < n:
                ent = pool[key] = [torch.empty(n, dtype=dtype, device=dev), None, None]
            ent[1], ent[2] = shape, ent[0][:n].view(shape)
    return ent[2]


@contextmanager
def _threads(n: int):
    """Run the block with ``n`` torch intra-op threads (no-op when already so)."""
    cur = torch.get_num_threads()
    if n == cur:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(cur)


def clear_workspace() -> None:
    """Free this thread's cached chunk buffers (kept between calls to avoid page faults)."""
    _WS.pool = {}


def _fast_chunk(chunk_size: int | None, n1: int) -> int:
    """Rows per block of the fast path: ``chunk_size``, or (None) as many as hold ``FAST_CHUNK_ENTRIES``
    similarities, at least ``_EXACT_CHUNK_ROWS``."""
    if chunk_size:
        return int(chunk_size)
    return max(_EXACT_CHUNK_ROWS, FAST_CHUNK_ENTRIES // max(1, n1))


def _fast_core(A_list, B_list, seg_bounds, chunk: int, approx: str, gemm_threads: int = 1, preps=None,
               check_finite: bool = False):
    """Fast MNN of finite A rows vs B columns split into segments. Same return as ``_exact_core``.
    ``preps`` (one per segment, or None): prepared references whose bf16 blocks the bf16 first stage
    concatenates instead of padding and converting B. ``check_finite``: the rows were not filtered —
    raises :class:`_NonFinite` when a side's norm bound is not finite (a NaN/inf entry: squares of finite
    float32 values cannot overflow float64; a float32 norm that overflows only sends the call back)."""
    dev = A_list[0].device
    n0 = A_list[0].shape[0]
    K = len(seg_bounds)
    approx = _resolve_approx(approx, dev)

    # layout: rows padded to whole column-statistics blocks, each segment padded to whole row blocks
    cb = max(1, min(_COL_BLOCK, chunk, n0))
    n0p = -(-n0 // cb) * cb
    chunk = n0p if chunk >= n0 else max(cb, (chunk // cb) * cb)     # (all rows: one block, padding included)
    rb = _ROW_BLOCK
    widths = [-(-(e - s) // rb) * rb for s, e in seg_bounds]
    extra = (-sum(widths)) % _ONE_TO_MANY_COLUMNS if K > 1 else 0
    widths[-1] += extra                                       # (zero columns: padding of the last segment)
    starts = np.concatenate([[0], np.cumsum(widths)[:-1]]).astype(np.int64)
    n1p = int(sum(widths))
    real_pos = np.concatenate([np.arange(p, p + (e - s)) for p, (s, e) in zip(starts, seg_bounds)])
    colmap = np.full(n1p, -1, np.int64)                       # padded column -> row of concatenated B
    colmap[real_pos] = np.arange(seg_bounds[-1][1])
    seg_col = np.repeat(np.arange(K), widths)                 # padded column -> segment
    real_pos_t = torch.from_numpy(real_pos).to(dev)
    real = torch.zeros(n1p, dtype=torch.bool, device=dev)
    real[real_pos_t] = True
    pad_idx = torch.nonzero(~real).flatten() if n1p > len(real_pos) else None
    seg_of_block = torch.from_numpy(seg_col[::rb].copy()).to(dev)

    branches = []
    for bi, (A, B) in enumerate(zip(A_list, B_list)):
        Ap = torch.cat([A, A.new_zeros((n0p - n0, A.shape[1]))]) if n0p > n0 else A
        if preps is not None and approx == "bf16":             # the same tensors, from the prepared blocks
            blocks = [p.bf16_block(bi, _side_norms) for p in preps]
            if extra:
                z = torch.zeros(extra, dtype=torch.float64)
                blocks.append((blocks[0][0].new_zeros((blocks[0][0].shape[0], extra)), (z, z, z)))
            side1 = tuple(torch.cat([blk[1][c] for blk in blocks]) for c in range(3))
            branches.append(_Bf16Branch(Ap, None, (torch.cat([blk[0] for blk in blocks], dim=1), side1)))
            continue
        if n1p == B.shape[0]:
            Bp = B                                             # one segment, no padding
        else:
            Bp = B.new_zeros((n1p, B.shape[1]))
            Bp[real_pos_t] = B
        branches.append(_BRANCHES[approx](Ap, Bp))
    if check_finite and not all(bool(torch.isfinite(b.mag0).all()) and bool(torch.isfinite(b.mag1).all())
                                for b in branches):
        raise _NonFinite()

    # coarse windows (per row over all columns, per column over all rows) for the block scan:
    # 2 × the largest possible error, so the exact argmax and all its ties are inside
    w_row, w_col = (w.float().to(dev) for w in _windows(branches))
    inf_pad = torch.where(real, 0.0, float("inf"))           # padded columns never qualify

    row_scale = col_scale = None
    for b in branches:
        if b.row_scale is not None:
            row_scale = b.row_scale if row_scale is None else row_scale * b.row_scale
            col_scale = b.col_scale if col_scale is None else col_scale * b.col_scale

    budget = 64 * (n0 + n1p) + 65536
    n_cand = 0
    R_f, R_v, C_f, C_v = [], [], [], []                        # flat indices i·n1p + j, values of C̃
    R_b: list[list[torch.Tensor]] = [[] for _ in branches]     # per-branch raw values at those entries
    C_b: list[list[torch.Tensor]] = [[] for _ in branches]
    col_max = torch.full((n1p,), _NEG_INF, dtype=torch.float32, device=dev)
    nbc = n1p // rb
    ar_cb = torch.arange(cb, device=dev)
    # chunk buffers, reused across chunks and calls (fresh multi-MB buffers cost page faults)
    bufs = [_workspace(k, (chunk, n1p), b.out_dtype, dev) for k, b in enumerate(branches)]
    G_buf = _workspace(2, (chunk, n1p), torch.float32, dev)
    F_buf = _workspace(3, (chunk, n1p), torch.float32, dev) if len(branches) > 1 else None
    use_kernel = approx == "bf16" and len(branches) == 2 and dev.type == "cpu" and match_kernels.available()
    pad_np = np.zeros(0, np.int64) if pad_idx is None else pad_idx.cpu().numpy()
    if use_kernel:                                             # candidates from one compiled pass per chunk
        R_np, C_np = np.empty((budget + 1, 4), np.int64), np.empty((budget + 1, 4), np.int64)
        nr = nc = 0
        col_max_np = col_max.numpy()
        w_row_np, w_col_np, inf_pad_np = w_row.numpy(), w_col.numpy(), inf_pad.numpy()
        seg_block_np = seg_col[::rb].copy()
        cand_kernel = match_kernels.kernels()["candidates"]
        no_out = torch.empty((0, n1p), dtype=torch.float32)   # the product itself is never stored
    for r0 in range(0, n0p, chunk):
        r1 = min(n0p, r0 + chunk)
        ch = r1 - r0
        with _threads(gemm_threads):
            raws = [b.raw(r0, r1, out=buf[:ch]) for b, buf in zip(branches, bufs)]
        G = G_buf[:ch]
        nreal = min(r1, n0) - r0
        if use_kernel:                                         # compiled passes (same values, same sets)
            w_chunk = w_row_np[r0:r0 + nreal]
            slots = np.empty((nreal, 4 * K + 16, 4), np.int64)  # rows' candidates, found in the first pass
            counts = np.empty(nreal, np.int64)
            Bc, Bm = _bf16_blocks(raws, nreal, pad_np, no_out, cb, rb, seg_block_np, w_chunk, slots, counts)
            u = [r.view(torch.int16).numpy().view(np.uint16) for r in raws]
            nr, nc, ok = cand_kernel(u[0], u[1], Bm.numpy(), Bc.numpy(), nreal, slots, counts, rb, cb, seg_block_np,
                                     K, w_chunk, col_max_np, w_col_np, inf_pad_np, r0 * n1p, R_np, nr, C_np, nc,
                                     budget + 1)
            if not ok or nr + nc > budget:
                raise _Fallback()
            continue
        else:
            G.copy_(raws[0])
            for r in raws[1:]:
                if r.dtype != torch.float32:                   # mixed-dtype mul_ is 4× slower than
                    r = F_buf[:ch].copy_(r)                    # converting first
                G.mul_(r)
            if row_scale is not None:
                G.mul_(row_scale[r0:r1, None]).mul_(col_scale[None, :])
            if pad_idx is not None:
                G.index_fill_(1, pad_idx, _NEG_INF)
            if nreal < ch:
                G[nreal:] = _NEG_INF
            Bm = G[:nreal].view(nreal, nbc, rb).amax(dim=2)
            Bc = G.view(ch // cb, cb, n1p).amax(dim=1)
        Gflat = G.view(-1)

        # rows: maxima of 32-column blocks -> per-segment row max -> candidate blocks -> entries
        if K == 1:
            thr = Bm.amax(dim=1, keepdim=True) - w_row[r0:r0 + nreal, None]
            bi, bj = (Bm >= thr).nonzero(as_tuple=True)
            thr_e = thr[bi, 0]
        else:
            m = torch.full((nreal, K), _NEG_INF, device=dev).scatter_reduce_(
                1, seg_of_block.expand(nreal, nbc).contiguous(), Bm, "amax")
            thr_b = (m - w_row[r0:r0 + nreal, None])[:, seg_of_block]
            bi, bj = (Bm >= thr_b).nonzero(as_tuple=True)
            thr_e = thr_b[bi, bj]
        blk = bi * nbc + bj                                    # block index = flat index / rb
        vals = G.view(-1, rb).index_select(0, blk)
        kk, cc = (vals >= thr_e[:, None]).nonzero(as_tuple=True)
        f = blk[kk] * rb + cc
        R_f.append(f + r0 * n1p)
        R_v.append(Gflat.index_select(0, f))
        for lst, raw in zip(R_b, raws):
            lst.append(raw.view(-1).index_select(0, f))

        # columns: maxima of 16-row blocks, running column max, entries within the running window
        col_max = torch.maximum(col_max, Bc.amax(dim=0))
        thr_c = col_max - w_col + inf_pad
        bi, bj = (Bc >= thr_c[None, :]).nonzero(as_tuple=True)
        idx = ((bi * cb)[:, None] + ar_cb[None, :]) * n1p + bj[:, None]
        vals = Gflat[idx]
        kk, rr = (vals >= thr_c[bj][:, None]).nonzero(as_tuple=True)
        f = idx[kk, rr]
        C_f.append(f + r0 * n1p)
        C_v.append(Gflat.index_select(0, f))
        for lst, raw in zip(C_b, raws):
            lst.append(raw.view(-1).index_select(0, f))
        n_cand += len(R_f[-1]) + len(C_f[-1])
        if n_cand > budget:
            raise _Fallback()

    # per-entry bounds refine the candidate sets: keep j if G_ij + δ_ij >= max_j' (G_ij' − δ_ij')
    np_br = [b.numpy_bounds() for b in branches]

    if use_kernel:
        R_f, R_v, R_b = _unpack_candidates(R_np[:nr])
        C_f, C_v, C_b = _unpack_candidates(C_np[:nc])
    else:
        R_f, R_v, R_b = _cat_candidates(R_f, R_v, R_b)
        C_f, C_v, C_b = _cat_candidates(C_f, C_v, C_b)

    def refine(F, V, Bv, by_row: bool):
        I, J = F // n1p, F % n1p
        if use_kernel:                                         # one compiled pass, the same arithmetic
            key = I * K + seg_col[J] if by_row else J
            bd = [(tuple(nb_[k] for k in ("na", "ea", "ga", "nb", "eb", "gb")), (float(nb_["extra"]),
                   float(nb_["rel_in"]))) for nb_ in np_br]
            keep = match_kernels.kernels()["refine_keep"](I, J, V, Bv[0], Bv[-1], len(Bv) > 1, bd[0][0], bd[0][1],
                                                          bd[-1][0], bd[-1][1], key, n0 * K if by_row else n1p)
            return I[keep], J[keep]
        gv, ev = [], []
        for nb_, g in zip(np_br, Bv):
            if nb_["rs"] is not None:
                g = g * nb_["rs"][I] * nb_["cs"][J]
            gv.append(g)
            ev.append(nb_["na"][I] * nb_["eb"][J] + nb_["ea"][I] * nb_["gb"][J]
                      + nb_["extra"] * nb_["ga"][I] * nb_["gb"][J] + nb_["rel_in"] * nb_["na"][I] * nb_["nb"][J])
        d = _combine_bounds_np(gv, ev)
        key = I * K + seg_col[J] if by_row else J
        best = np.full(n0 * K if by_row else n1p, -np.inf)
        np.maximum.at(best, key, V - d)
        keep = V + d >= best[key]
        return I[keep], J[keep]

    R_i, R_j = refine(R_f, R_v, R_b, True)
    C_i, C_j = refine(C_f, C_v, C_b, False)
    norms = [(nb_["na"][:n0], nb_["nb"]) for nb_ in np_br]
    return _resolve(A_list, B_list, R_i, R_j, C_i, C_j, n0, n1p, K, seg_col, colmap, seg_bounds, norms)


def _cat_candidates(F: list, V: list, Bv: list) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The torch path's per-chunk candidate lists → (flat indices, float64 values, float64 raw values per
    branch)."""
    return (torch.cat(F).cpu().numpy(), torch.cat(V).cpu().numpy().astype(np.float64),
            [torch.cat(x).double().cpu().numpy() for x in Bv])


def _unpack_candidates(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The compiled ``candidates`` rows (flat index, float32 bits, bf16 bits, bf16 bits) → as
    :func:`_cat_candidates`."""
    F = X[:, 0].copy()
    V = X[:, 1].astype(np.uint32).view(np.float32).astype(np.float64)
    Bv = [(X[:, c].astype(np.uint32) << np.uint32(16)).view(np.float32).astype(np.float64) for c in (2, 3)]
    return F, V, Bv


def _bf16_blocks(raws: list[torch.Tensor], nreal: int, pad: np.ndarray, G: torch.Tensor, cb: int, rb: int,
                 seg_block: np.ndarray | None = None, w_row: np.ndarray | None = None,
                 slots: np.ndarray | None = None, counts: np.ndarray | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """G (the float32 product of the two bf16 GEMM outputs, −inf in padded columns and rows), its column
    maxima per ``cb`` rows and row maxima per ``rb`` columns, in one compiled pass
    (:func:`semcond_core.match_kernels` ``product_blocks``; the same values as the torch ops it replaces,
    ~2× faster)."""
    ch, n1 = raws[0].shape                                     # (G: (ch, n1), or (0, n1): not written)
    Bc = torch.empty((ch // cb, n1), dtype=torch.float32)
    Bm = torch.empty((nreal, n1 // rb), dtype=torch.float32)
    u = [r.view(torch.int16).numpy().view(np.uint16) for r in raws]
    if slots is None:                                          # statistics only
        seg_block, w_row = np.zeros(n1 // rb, np.int64), np.zeros(nreal, np.float32)
        slots, counts = np.empty((nreal, 0, 4), np.int64), np.empty(nreal, np.int64)
    match_kernels.kernels()["product_blocks"](u[0], u[1], nreal, pad, G.numpy(), Bc.numpy(), cb, Bm.numpy(), rb,
                                              seg_block, w_row, slots, counts)
    return Bc, Bm


def _screen_chunks(n0: int, n1: int, threads: int | None = None) -> int:
    """How many row chunks (threads) the small route's screen runs in: 1 below ``SMALL_PARALLEL_MIN_ENTRIES``
    similarities, when the caller runs one torch thread or when OpenMP threads spin-wait (not
    ``OMP_WAIT_POLICY=PASSIVE``: ``match_kernels.passive_wait``), else the caller's torch threads (``threads``,
    None: ``torch.get_num_threads()``), at most numba's pool and ``n0``."""
    if n0 * n1 < SMALL_PARALLEL_MIN_ENTRIES or not match_kernels.passive_wait():
        return 1
    t = torch.get_num_threads() if threads is None else threads
    return max(1, min(t, match_kernels.max_threads(), n0))


def _small_core(A_list, B_list, gemm_threads: int | None = None):
    """Exact MNN of one small pair: the naive matcher's float32 GEMMs (the caller's torch threads, into this
    thread's workspace: no allocation, no page faults, no thread-count switch — measured at 64–256 keypoints,
    load ~4: single-threaded GEMMs saved 7–10 µs and cost the caller's next parallel op 10–15 µs), then
    everything else — norm bounds (which also find NaN/inf rows), rigorous windows, the screen, exact float64
    values of the entries inside the windows of the few undecided rows and columns, mutual check, exact
    scores — in one compiled call (``match_kernels`` ``small_mnn``). Same return as ``_exact_core`` (one segment); raises
    :class:`_Fallback` when float32 could overflow and :class:`_NonFinite` when a row holds a NaN or inf.
    ``gemm_threads``: run the GEMMs with this many torch threads (None: as the caller). Wide shapes
    (:func:`_small_transposed`) are solved as B vs A and swapped back: mutual pairs, the lowest-index rule
    on both sides and the exact scores are symmetric, so the result is the same."""
    n0, n1 = A_list[0].shape[0], B_list[0].shape[0]
    if _small_transposed(n0, n1):
        (j, i, sc), = _small_oriented(B_list, A_list, gemm_threads)
        o = np.argsort(i)
        return [(i[o], j[o], sc[o])]
    return _small_oriented(A_list, B_list, gemm_threads)


def _small_transposed(n0: int, n1: int) -> bool:
    """Whether the small route solves n0 × n1 as n1 × n0: wide shapes of at least ``SMALL_TRANSPOSE_MIN_ROWS``
    rows, ``n1 >= 2·n0`` and ``SMALL_TRANSPOSE_MIN_ENTRIES`` entries — the float32 GEMMs with the long side as
    their output rows were faster there (see the constant)."""
    return n0 >= SMALL_TRANSPOSE_MIN_ROWS and n1 >= 2 * n0 and n0 * n1 >= SMALL_TRANSPOSE_MIN_ENTRIES


def _small_oriented(A_list, B_list, gemm_threads: int | None = None):
    """:func:`_small_core` without the orientation choice."""
    n0, n1 = A_list[0].shape[0], B_list[0].shape[0]
    dev = A_list[0].device
    with _threads(gemm_threads) if gemm_threads else contextlib.nullcontext():
        G = [torch.mm(a, b.T, out=_workspace(k, (n0, n1), torch.float32, dev)).numpy()
             for k, (a, b) in enumerate(zip(A_list, B_list))]
    A_np = [a.numpy() for a in A_list]
    B_np = [b.numpy() for b in B_list]
    rel_in = _fp32_gemm_rel_in(dev)
    g = [_gamma(a.shape[1]) + rel_in for a in A_list]
    i, j, sc, status = match_kernels.kernels()["small_mnn"](A_np[0], B_np[0], A_np[-1], B_np[-1], G[0], G[-1],
                                                             len(A_np) > 1, g[0], g[-1],
                                                             _screen_chunks(n0, n1, gemm_threads))
    if status == 2:
        raise _NonFinite()
    if status:
        raise _Fallback()
    return [(i, j, sc)]


def _small_match(A_list: list[torch.Tensor], B_list: list[torch.Tensor], min_score: float | None) -> Matches | None:
    """``mnn_match``'s direct route for the ``small_f32`` size class (the default up to
    ``SMALL_KERNEL_MAX_ENTRIES`` similarities): the validated tensors straight into :func:`_small_core`, with
    none of the general path's per-call bookkeeping (finite-row filtering, index maps, thread switches —
    0.1–0.2 ms, what made the exact matcher slower than the naive GEMM below 1024 keypoints). None when the
    inputs need the general path (a NaN/inf row, or float32 could overflow)."""
    try:
        (i, j, sc), = _small_core(A_list, B_list)
    except (_Fallback, _NonFinite):
        return None
    if min_score is not None:
        keep = sc >= np.float32(min_score)
        i, j, sc = i[keep], j[keep], sc[keep]
    return Matches(i, j, sc)


def _screen_core(A_list, B_list, seg_bounds, gemm_threads: int = 1):
    """Exact MNN from the float32 GEMMs (the naive matcher's arithmetic) and a rigorous certificate, for
    segments ``[s, e)`` of B; same return as ``_exact_core``.

    Per branch ``|C − G| <= γ_D ‖a‖‖b‖`` (float32 GEMM, any summation order), combined for the product as
    in the fast path (:func:`_windows`): a row's maximum is its exact winner when no other entry of its
    segment lies within ``w_i`` of it; a column's when its second best lies more than ``w_j`` below. Both
    come from one compiled pass per chunk (``match_kernels`` ``screen``). The few rows and columns left
    undecided (near-ties, ties) get their exact float64 line (first maximal index); only columns some row
    picked are resolved, since only they can be in a mutual pair; scores are exact."""
    branches = [_Fp32Branch(A, B) for A, B in zip(A_list, B_list)]
    w_row, w_col = (w.numpy() for w in _windows(branches))
    n0, n1 = A_list[0].shape[0], B_list[0].shape[0]
    seg = np.array([s for s, _ in seg_bounds] + [seg_bounds[-1][1]], np.int64)
    K = len(seg_bounds)
    row_arg = np.empty((n0, K), np.int64)
    c1, c2 = np.full(n1, -np.inf, np.float32), np.full(n1, -np.inf, np.float32)
    ca = np.full(n1, -1, np.int32)
    screen = match_kernels.kernels()["screen"]
    win = w_row.astype(np.float32)
    chunk = max(16, min(n0, _SCREEN_CHUNK_ENTRIES // max(1, n1)))
    bufs = [_workspace(k, (chunk, n1), torch.float32, torch.device("cpu")) for k in range(len(branches))]
    for r0 in range(0, n0, chunk):
        r1 = min(n0, r0 + chunk)
        with _threads(gemm_threads):
            raws = [torch.mm(b.a[r0:r1], b.bT, out=buf[:r1 - r0]).numpy() for b, buf in zip(branches, bufs)]
        screen(raws[0], raws[-1], len(raws) > 1, r0, seg, win, row_arg, c1, c2, ca)
    A_np = [a.numpy() for a in A_list]
    B_np = [b.numpy() for b in B_list]

    keys = np.flatnonzero(row_arg.ravel() < 0)                 # undecided (row, segment): exact rows
    if len(keys):
        rows, where = np.unique(keys // K, return_inverse=True)
        lines = _exact_lines(A_np, B_np, rows)
        for q, key in enumerate(keys):
            k = key % K
            row_arg.flat[key] = seg[k] + int(np.argmax(lines[where[q], seg[k]:seg[k + 1]]))
    cols = np.unique(row_arg)
    col_arg = np.full(n1, -1, np.int64)
    col_arg[cols] = ca[cols]
    und = cols[c1[cols].astype(np.float64) - c2[cols] <= w_col[cols]]
    if len(und):
        col_arg[und] = np.argmax(_exact_lines(B_np, A_np, und), axis=1)   # first maximal index
    out = []
    ar = np.arange(n0)
    for k in range(K):
        j = row_arg[:, k]
        i = np.flatnonzero(col_arg[j] == ar)
        j = j[i]
        sc = None
        for a, b in zip(A_np, B_np):
            d = _pair_dots(a, b, i, j, np.float64)
            sc = d if sc is None else sc * d
        out.append((i, j - seg[k], sc.astype(np.float32)))
    return out


def _exact_lines(X: list[np.ndarray], Y: list[np.ndarray], idx: np.ndarray, step: int = 256) -> np.ndarray:
    """Rows ``idx`` of the definition's C_f between X and Y (float64 GEMMs, product, one float32
    rounding), (len(idx), len(Y[0])) float32; in chunks (degenerate inputs may need many)."""
    out = np.empty((len(idx), Y[0].shape[0]), np.float32)
    Y64 = [y.astype(np.float64) for y in Y]
    for p in range(0, len(idx), step):
        C = None
        for x, y in zip(X, Y64):
            S = x[idx[p:p + step]].astype(np.float64) @ y.T
            C = S if C is None else C * S
        out[p:p + step] = C
    return out


def _windows(branches: list[_Branch]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row and per column of the product C̃: 2 × the largest possible |C − C̃| over the other side
    (float64), so the exact argmax and all its ties lie within it of the approximate maximum. Raises
    :class:`_Fallback` when float32 could overflow."""
    if len(branches) == 1:
        b = branches[0]
        err_row, err_col = b.err_row, b.err_col
        mag_row, mag_col = b.gmag0 * b.gmag1.max(), b.gmag0.max() * b.gmag1
    else:
        t, s = branches
        err_row = t.err_row * s.mag0 * s.mag1.max() + t.gmag0 * t.gmag1.max() * s.err_row
        err_col = t.err_col * s.mag0.max() * s.mag1 + t.gmag0.max() * t.gmag1 * s.err_col
        mag_row = t.gmag0 * t.gmag1.max() * s.gmag0 * s.gmag1.max()
        mag_col = t.gmag0.max() * t.gmag1 * s.gmag0.max() * s.gmag1
    if not float(torch.maximum(mag_row.max(), mag_col.max())) <= 1e30:     # (NaN-safe)
        raise _Fallback()                                      # float32 could overflow: exact path
    # + 1e-36: the underflow of the last float32 product (< 2^-126); a GEMM's own underflow is covered by the
    # norm bounds' NORM_FLOOR (match_kernels)
    return (2 * (err_row + 16 * _U32 * mag_row + 1e-36) * (1 + 1e-5),
            2 * (err_col + 16 * _U32 * mag_col + 1e-36) * (1 + 1e-5))


#: up to this many multiply-adds (pairs × depth) the exact recheck's pair dots run on the calling thread
#: (``pair_dots_serial``): waking the parallel kernel's threads cost more than the dots (issue #12 round 7)
_PAIR_DOTS_SERIAL_MAX = 1 << 20


def _pair_dots(a: np.ndarray, b: np.ndarray, i: np.ndarray, j: np.ndarray, dtype, step: int = 2048) -> np.ndarray:
    """a[i]·b[j] per pair, accumulated in ``dtype``: compiled (``match_kernels`` ``pair_dots``, no gathered
    copies) for float32 rows when numba is there, else chunked gathers (they stay in cache) and einsum."""
    out = np.empty(len(i), dtype)
    if match_kernels.available() and a.dtype == b.dtype == np.float32 and a.flags.c_contiguous and \
            b.flags.c_contiguous and len(i):
        kind = "pair_dots_serial" if len(i) * a.shape[1] <= _PAIR_DOTS_SERIAL_MAX else "pair_dots"
        match_kernels.kernels()[kind](a, b, np.asarray(i, np.int64), np.asarray(j, np.int64), out)
        return out
    for k in range(0, len(i), step):
        x, y = np.take(a, i[k:k + step], axis=0), np.take(b, j[k:k + step], axis=0)
        if dtype == np.float64:
            x, y = x.astype(np.float64), y.astype(np.float64)
        out[k:k + step] = np.einsum("ij,ij->i", x, y)
    return out


def _resolve(A_list, B_list, R_i, R_j, C_i, C_j, n0, n1p, K, seg, colmap, seg_bounds, norms):
    """Exact recheck of the candidates that can form a mutual pair; per-segment (i, j_local, score)."""
    rowkey = R_i * K + seg[R_j]
    inter = np.intersect1d(R_i * n1p + R_j, C_i * n1p + C_j, assume_unique=True)
    ii, jj = inter // n1p, inter % n1p
    rel_rows = np.zeros(n0 * K, bool)
    rel_rows[ii * K + seg[jj]] = True
    rel_cols = np.zeros(n1p, bool)
    rel_cols[jj] = True
    A_np = [a.cpu().numpy() for a in A_list]
    B_np = [b.cpu().numpy() for b in B_list]
    D = [a.shape[1] for a in A_np]
    nA = [n for n, _ in norms]                                 # float64 upper bounds, rows of A
    nB = [n for _, n in norms]                                 # ... columns (padded space)

    def exact(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """C_f at pairs (i, padded j): float64 dots of the float32 descriptors, product, one rounding."""
        v = None
        for a, b in zip(A_np, B_np):
            s = _pair_dots(a, b, i, colmap[j], np.float64)
            v = s if v is None else v * s
        return v.astype(np.float32)

    def decide(key: np.ndarray, other: np.ndarray, i: np.ndarray, j: np.ndarray, size: int) -> np.ndarray:
        """Per key, the ``other`` index of the largest exact C_f, lowest ``other`` on ties: singletons are
        decided; the rest by float32 dots with a rigorous bound, float64 only for what stays tied."""
        win = np.full(size, -1, np.int64)
        cnt = np.bincount(key, minlength=size)
        single = cnt[key] == 1
        win[key[single]] = other[single]
        m = ~single
        if not m.any():
            return win
        key, other, i, j = key[m], other[m], i[m], j[m]
        vals, errs = [], []
        for a, b, d, na, nb in zip(A_np, B_np, D, nA, nB):
            v = _pair_dots(a, b, i, colmap[j], np.float32).astype(np.float64)
            vals.append(v)
            errs.append(_gamma(d) * na[i] * nb[j] * (1 + 1e-6))
        g = vals[0] if len(vals) == 1 else vals[0] * vals[1]
        e = _combine_bounds_np(vals, errs)
        best = np.full(size, -np.inf)
        np.maximum.at(best, key, g - e)
        keep = g + e >= best[key]
        key, other, i, j = key[keep], other[keep], i[keep], j[keep]
        cnt = np.bincount(key, minlength=size)
        single = cnt[key] == 1
        win[key[single]] = other[single]
        m = ~single
        if m.any():
            key, other = key[m], other[m]
            v = exact(i[m], j[m])
            o = np.lexsort((other, -v.astype(np.float64), key))
            first = np.r_[True, key[o][1:] != key[o][:-1]]
            win[key[o][first]] = other[o][first]
        return win

    sel = rel_rows[rowkey]
    row_win = decide(rowkey[sel], R_j[sel], R_i[sel], R_j[sel], n0 * K)
    sel = rel_cols[C_j]
    col_win = decide(C_j[sel], C_i[sel], C_i[sel], C_j[sel], n1p)

    keys = np.nonzero(row_win >= 0)[0]
    wi, wk, wj = keys // K, keys % K, row_win[keys]
    mutual = col_win[wj] == wi
    wi, wk, wj = wi[mutual], wk[mutual], wj[mutual]
    sc = exact(wi, wj) if len(wi) else np.zeros(0, np.float32)
    out = []
    for k, (s, e) in enumerate(seg_bounds):
        m = wk == k
        out.append((wi[m], colmap[wj[m]] - s, sc[m]))      # keys ascending -> idx0 ascending
    return out


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------
def _run(A_list: list[torch.Tensor], Bs: list[list[torch.Tensor]], config: MatcherConfig,
         preps: Sequence[match_refs.PreparedReference | None] | None = None) -> list[Matches]:
    """Image-0 branch tensors vs K images' branch tensors: drops non-finite rows, skips empty images,
    runs one fast (or exact) pass over the concatenation, maps indices back. ``preps``: per image its
    prepared reference (:mod:`semcond_core.match_refs`) or None."""
    results: list[Matches] = [empty_matches() for _ in Bs]
    gemm_threads = torch.get_num_threads()
    if len(Bs) == 1 and preps is None:
        m = _pair_unfiltered(A_list, Bs[0], config, gemm_threads)
        if m is not None:
            return [m]
    # CPU: the input checks and copies run single-threaded like the fast path's bookkeeping (a parallel
    # region per small tensor costs a thread wake-up: measured 0.23 ms per check at load 2.5)
    with _threads(1 if A_list[0].device.type == "cpu" else gemm_threads):
        prep = _prepare(A_list, Bs, preps)
    if prep is None:
        return results
    A_sub, B_sub, idx0, live, idx1s, seg_bounds = prep
    live_preps = [preps[k] for k in live] if preps is not None and all(preps[k] is not None for k in live) \
        else None
    chunk = int(config.chunk_size or _EXACT_CHUNK_ROWS)
    core = None
    path = auto_path(A_sub[0].shape[0], B_sub[0].shape[0], len(seg_bounds), A_sub[0].device) \
        if config.approx == "auto" else "fast"
    small = path in ("small_f32", "screen_f32", "exact")
    if config.fast and path == "small_f32":
        try:
            core = _small_core(A_sub, B_sub, gemm_threads)
        except (_Fallback, _NonFinite):                        # (rows were filtered: _NonFinite cannot happen)
            pass
    elif config.fast and path == "screen_f32":
        try:
            with _threads(1):
                core = _screen_core(A_sub, B_sub, seg_bounds, gemm_threads)
        except _Fallback:
            pass
    elif config.fast and not small:
        try:
            # CPU: only the GEMMs use the caller's intra-op threads; the bookkeeping between them runs
            # single-threaded (faster on small tensors, and every parallel region costs a thread
            # wake-up that takes milliseconds on a loaded CPU with OpenMP's default active waiting)
            with _threads(1 if A_sub[0].device.type == "cpu" else gemm_threads), match_kernels.threads(gemm_threads):
                core = _fast_core(A_sub, B_sub, seg_bounds, _fast_chunk(config.chunk_size, B_sub[0].shape[0]),
                                  config.approx, gemm_threads, live_preps)
        except _Fallback:
            log.debug("fast matcher: candidate sets too large (degenerate descriptors); using the exact path")
    if core is None:
        core = _exact_core(A_sub, B_sub, seg_bounds, chunk)
    i0 = idx0.cpu().numpy()
    for k, idx1, (i, j, sc) in zip(live, idx1s, core):
        if config.min_score is not None:
            keep = sc >= np.float32(config.min_score)
            i, j, sc = i[keep], j[keep], sc[keep]
        results[k] = Matches(i0[i].astype(np.int64), idx1[j].astype(np.int64), sc.astype(np.float32))
    return results


def _pair_unfiltered(A_list: list[torch.Tensor], B_list: list[torch.Tensor], config: MatcherConfig,
                     gemm_threads: int) -> Matches | None:
    """A single pair on the fast path without the finite-row filtering of :func:`_prepare` (0.7 ms of a
    2048² call: torch row sums of all four operands): the first stage's norm pass reads every entry anyway, so
    :func:`_fast_core` checks its norm bounds instead (``check_finite``). None when the pair is not for the
    fast path or a row holds a NaN/inf: the caller's general path then runs (the same results: with every row
    finite, the filtered problem is this one; overflowing candidate sets take its exact route here)."""
    n0, n1 = A_list[0].shape[0], B_list[0].shape[0]
    if not (config.fast and n0 and n1):
        return None
    if config.approx == "auto" and not auto_path(n0, n1, 1, A_list[0].device).startswith("fast_"):
        return None
    try:
        with _threads(1 if A_list[0].device.type == "cpu" else gemm_threads), match_kernels.threads(gemm_threads):
            (i, j, sc), = _fast_core(A_list, B_list, [(0, n1)], _fast_chunk(config.chunk_size, n1), config.approx,
                                     gemm_threads, None, check_finite=True)
    except _NonFinite:
        return None
    except _Fallback:                  # (every row finite: checked first) the general path's exact route, directly
        log.debug("fast matcher: candidate sets too large (degenerate descriptors); using the exact path")
        (i, j, sc), = _exact_core(A_list, B_list, [(0, n1)], int(config.chunk_size or _EXACT_CHUNK_ROWS))
    if config.min_score is not None:
        keep = sc >= np.float32(config.min_score)
        i, j, sc = i[keep], j[keep], sc[keep]
    return Matches(i.astype(np.int64), j.astype(np.int64), sc.astype(np.float32))


def _prepare(A_list: list[torch.Tensor], Bs: list[list[torch.Tensor]],
             preps: Sequence[match_refs.PreparedReference | None] | None = None):
    """Finite rows of image 0 and of every image (an image's prepared reference has them), the live images
    and their segments in the concatenation: (A_sub, B_sub, idx0, live, idx1s, seg_bounds), or None when
    nothing can match."""
    idx0 = torch.nonzero(_finite_rows(A_list)).flatten()
    if idx0.numel() == 0:
        return None
    live, idx1s, seg_bounds, parts = [], [], [], [[] for _ in A_list]
    pos = 0
    for k, B_list in enumerate(Bs):
        pr = preps[k] if preps is not None else None
        idx1 = pr.idx1 if pr is not None else torch.nonzero(_finite_rows(B_list)).flatten()
        if idx1.numel() == 0:
            continue
        for p, b, bp in zip(parts, B_list, pr.B if pr is not None else B_list):
            p.append(bp if pr is not None or idx1.numel() == b.shape[0] else b[idx1])
        live.append(k)
        idx1s.append(idx1.cpu().numpy())
        seg_bounds.append((pos, pos + idx1.numel()))
        pos += idx1.numel()
    if not live:
        return None
    A_sub = A_list if idx0.numel() == A_list[0].shape[0] else [a[idx0] for a in A_list]
    B_sub = [torch.cat(p) if len(p) > 1 else p[0] for p in parts]
    return A_sub, B_sub, idx0, live, idx1s, seg_bounds


def _finite_rows(tensors: list[torch.Tensor]) -> torch.Tensor:
    """Rows without NaN/inf in any tensor. A finite row sum proves a finite row; rows whose sum is not
    finite (a NaN/inf, or a float32 overflow of finite values) are checked entry by entry."""
    ok = torch.ones(tensors[0].shape[0], dtype=torch.bool, device=tensors[0].device)
    for t in tensors:
        if t.shape[1]:
            bad = ~torch.isfinite(t.sum(dim=1))
            if bool(bad.any()):
                idx = torch.nonzero(bad).flatten()
                ok[idx] &= torch.isfinite(t[idx]).all(dim=1)
    return ok


def mnn_match(dt0, dt1, ds0=None, ds1=None, config: MatcherConfig = MatcherConfig()) -> Matches:
    """Mutual nearest neighbours of the product similarity (or of one branch, ``config.mode``).
    numpy or torch inputs on any device; results identical to :func:`mnn_reference`."""
    branches, n0, n1 = _branches(dt0, dt1, ds0, ds1, config.mode, config.device)
    if n0 == 0 or n1 == 0:
        return empty_matches()
    A, B = [a for a, _ in branches], [b for _, b in branches]
    if config.fast and config.approx == "auto" and auto_path(n0, n1, 1, A[0].device) == "small_f32":
        m = _small_match(A, B, config.min_score)               # the direct route (None: NaN/inf rows, overflow)
        if m is not None:
            return m
    return _run(A, [B], config)[0]


def _check_features(f, name: str) -> Features:
    if not isinstance(f, Features):
        raise InputError(f"{name} must be a semcond_core.types.Features, got {type(f).__name__}")
    return f


def match_features(f0: Features, f1: Features, config: MatcherConfig = MatcherConfig()) -> Matches:
    """Match two cached feature sets (their ``desc_texture`` / ``desc_semantic``) with ``config``."""
    f0, f1 = _check_features(f0, "f0"), _check_features(f1, "f1")
    return mnn_match(f0.desc_texture, f1.desc_texture, f0.desc_semantic, f1.desc_semantic, config)


def match_one_to_many(q: Features, refs: Sequence[Features], config: MatcherConfig = MatcherConfig()) -> list[Matches]:
    """Query vs K cached images in one pass: the refs' descriptors are concatenated (one GEMM per
    branch and chunk), row maxima are taken per ref segment, column maxima are shared. Identical to
    ``[match_features(q, r, config) for r in refs]``."""
    q = _check_features(q, "q")
    refs = [_check_features(r, f"refs[{k}]") for k, r in enumerate(refs)]
    if not refs:
        return []
    A_list, Bs = None, []
    for r in refs:
        branches, n0, n1 = _branches(q.desc_texture, r.desc_texture, q.desc_semantic, r.desc_semantic, config.mode,
                                     config.device)
        A_list = [a for a, _ in branches] if A_list is None else A_list
        Bs.append([b for _, b in branches] if n1 else None)
    if len(q) == 0:
        return [empty_matches() for _ in refs]
    live = [k for k, B in enumerate(Bs) if B is not None]
    out = [empty_matches() for _ in refs]
    if live:
        # read-only map images: their query-independent parts are prepared once (semcond_core.match_refs)
        cpu = A_list[0].device.type == "cpu"
        preps = [match_refs.prepared(refs[k], config.mode, lambda k=k: Bs[k], _finite_rows) if cpu else None
                 for k in live]
        for k, m in zip(live, _run(A_list, [Bs[k] for k in live], config, preps)):
            out[k] = m
    return out


def prepare_references(refs: Sequence[Features], config: MatcherConfig = MatcherConfig()) -> int:
    """Prepare read-only reference images now (:mod:`semcond_core.match_refs`: what
    :func:`match_one_to_many` otherwise does at an image's first query, bf16 blocks included when the fast
    path's first stage is bf16); returns how many are prepared (others: not read-only, empty, not CPU)."""
    n = 0
    for k, r in enumerate(refs):
        r = _check_features(r, f"refs[{k}]")
        if len(r) == 0 or not match_refs.cacheable(r):
            continue
        branches, _, _ = _branches(r.desc_texture, r.desc_texture, r.desc_semantic, r.desc_semantic, config.mode,
                                   config.device)
        B = [b for _, b in branches]
        if B[0].device.type != "cpu":
            continue
        p = match_refs.prepared(r, config.mode, lambda B=B: B, _finite_rows)
        if p is not None and config.approx in ("auto", "bf16") and _resolve_approx(config.approx, B[0].device) == "bf16" \
                and p.idx1.numel():
            for bi in range(len(B)):
                p.bf16_block(bi, _side_norms)
        n += p is not None
    return n


def second_best_scores(q: Features, ref: Features, matches: Matches, exclude_px: float = 0.0) -> np.ndarray:
    """Distinctiveness of each match: the second-best similarity of its query keypoint over ``ref``.

    For match ``k`` (query keypoint ``idx0[k]`` → ref keypoint ``idx1[k]``) this is the largest
    similarity of that query row to any *other* ref keypoint, excluding those within ``exclude_px``
    pixels of the matched one (the same image structure). The product similarity ``C_f`` is used when
    both sides have semantic descriptors, else the texture one. Computed exactly (float32) on the
    matched rows only: (M × N_ref) per image. ``-inf`` where the ref has no other keypoint.
    """
    m = len(matches)
    if m == 0:
        return np.zeros(0, np.float32)
    i0 = torch.from_numpy(np.asarray(matches.idx0, np.int64))
    i1 = np.asarray(matches.idx1, np.int64)
    C = (torch.from_numpy(np.ascontiguousarray(q.desc_texture)).float()[i0]
         @ torch.from_numpy(np.ascontiguousarray(ref.desc_texture)).float().T)
    if q.desc_semantic.shape[1] and ref.desc_semantic.shape[1]:
        C *= (torch.from_numpy(np.ascontiguousarray(q.desc_semantic)).float()[i0]
              @ torch.from_numpy(np.ascontiguousarray(ref.desc_semantic)).float().T)
    C = C.numpy()
    C[np.arange(m), i1] = -np.inf
    if exclude_px > 0:
        kp = np.asarray(ref.keypoints, np.float32)
        d2 = ((kp[None, :, :] - kp[i1][:, None, :]) ** 2).sum(-1)
        C[d2 <= float(exclude_px) ** 2] = -np.inf
    return C.max(axis=1).astype(np.float32)
