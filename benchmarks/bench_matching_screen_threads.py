"""The small route's screen on 1 vs the caller's threads (issue #12 round 6), round-robin in one process.

``python -m benchmarks.bench_matching_screen_threads --json OUT``: per shape and descriptor size (``bench
matching``'s fountain descriptors, 64+152 and their 256+256 isometries), interleaved call by call:

* ``kernel_serial_ms`` / ``kernel_parallel_ms``: ``match_kernels`` ``small_mnn`` on the same float32 GEMM
  outputs with 1 and with ``THREADS`` row chunks (everything of the small route after its GEMMs) — where
  the parallel screen pays (``SMALL_PARALLEL_MIN_ENTRIES``: the crossover);
* ``gemm_ms``: the two float32 GEMMs both matchers share;
* ``auto_ms`` / ``naive_ms``: the default matcher (:func:`semcond_core.matching.mnn_match`) and the naive
  fp32 GEMM matcher (``bench_matching.naive_fp32``), ``auto_over_naive`` (> 1: slower than naive).

Every kernel result is checked identical between the two chunk counts, and the default's to
``mnn_reference``; ``memory``: peak RSS and its growth during one parallel kernel call and one default call
(``benchmarks.common.measure_peak_rss``; the GEMM outputs live in the matcher's reused workspace). ``--omp-active`` leaves ``OMP_WAIT_POLICY`` unset (OpenMP's default spin-then-sleep),
to see the interaction of torch's and numba's thread pools (two libgomp copies, one pool each). Writes
JSON with the load average before and after.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys

import numpy as np

from benchmarks.common import (load_average, machine_info, measure_peak_rss, passive_omp_wait, set_threads,
                               time_interleaved, write_json)

log = logging.getLogger(__name__)

THREADS = 2
SHAPES = ((256, 256), (384, 384), (512, 512), (640, 640), (768, 768), (1024, 1024), (128, 2048), (256, 4096),
          (128, 4096), (4096, 256), (512, 2048), (2048, 512))


def parse_shape(s: str) -> tuple[int, int]:
    """``"256x4096"`` → (256, 4096)."""
    a, b = s.lower().split("x")
    return int(a), int(b)


def run(args: argparse.Namespace) -> int:
    omp = {"omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default (spin, then sleep)")} \
        if args.omp_active else passive_omp_wait()
    set_threads(THREADS)
    import torch

    import semcond_core.match_kernels as mk
    import semcond_core.matching as mm
    from benchmarks.bench_matching import extract_descriptors, isometry, load_pair, naive_fp32

    if not mk.available():
        log.error("numba is not installed: nothing to compare")
        return 2
    small = mk.kernels()["small_mnn"]
    load_start = load_average()
    feats, _ = extract_descriptors(load_pair()[:2], 4096)
    lift = (isometry(feats[0]["texture"].shape[1], 256, 1), isometry(feats[0]["semantic"].shape[1], 256, 2))
    rows = []
    for dims, lf in (("64+152", None), ("256+256", lift)):
        for n0, n1 in args.shapes:
            arrs = [feats[0]["texture"][:n0], feats[1]["texture"][:n1], feats[0]["semantic"][:n0],
                    feats[1]["semantic"][:n1]]
            if lf is not None:
                arrs = [arrs[0] @ lf[0], arrs[1] @ lf[0], arrs[2] @ lf[1], arrs[3] @ lf[1]]
            x = [torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in arrs]
            a = [t.numpy() for t in x]
            gt, gs = (x[0] @ x[1].T).numpy(), (x[2] @ x[3].T).numpy()
            g = [mm._gamma(a[0].shape[1]), mm._gamma(a[2].shape[1])]
            kern = {P: (lambda P=P: small(a[0], a[1], a[2], a[3], gt, gs, True, g[0], g[1], P))
                    for P in (1, THREADS)}
            same = all(np.array_equal(u, v) for u, v in zip(kern[1]()[:3], kern[THREADS]()[:3]))
            ref = mm.mnn_reference(*a)
            got = mm.mnn_match(*x)
            exact = all(np.array_equal(u, v) for u, v in zip((got.idx0, got.idx1, got.scores),
                                                              (ref.idx0, ref.idx1, ref.scores)))
            t = time_interleaved({"kernel_serial": kern[1], "kernel_parallel": kern[THREADS],
                                  "gemm": lambda: (torch.mm(x[0], x[1].T), torch.mm(x[2], x[3].T)),
                                  "auto": lambda: mm.mnn_match(*x), "naive": lambda: naive_fp32(*x)},
                                 repeats=args.repeats, warmup=3)
            row = {"dims": dims, "shape": [n0, n1], "entries": n0 * n1,
                   "auto_screen_chunks": mm._screen_chunks(n0, n1, THREADS),
                   **{f"{k}_ms": round(v.median_ms, 4) for k, v in t.items()},
                   "parallel_over_serial": round(t["kernel_parallel"].median_ms / t["kernel_serial"].median_ms, 3),
                   "auto_over_naive": round(t["auto"].median_ms / t["naive"].median_ms, 3),
                   "chunks_identical": same, "auto_identical_to_reference": exact,
                   "memory": {"kernel_parallel": measure_peak_rss(kern[THREADS]),
                              "auto": measure_peak_rss(lambda: mm.mnn_match(*x))}}
            rows.append(row)
            log.info("%s", row)
    worst = max(rows, key=lambda r: r["auto_over_naive"])
    write_json(args.json, {"benchmark": "matching_screen_threads", "threads": THREADS, "openmp": omp,
                           "repeats": args.repeats, "machine": machine_info(),
                           "small_parallel_min_entries": mm.SMALL_PARALLEL_MIN_ENTRIES,
                           "load_average": {"before": load_start, "end": load_average()},
                           "worst_auto_over_naive": worst["auto_over_naive"],
                           "worst_at": f"{worst['dims']} {worst['shape'][0]}x{worst['shape'][1]}", "rows": rows})
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", required=True)
    p.add_argument("--repeats", type=int, default=60)
    p.add_argument("--shapes", type=parse_shape, nargs="+", default=list(SHAPES), help="e.g. 256x4096 384x384")
    p.add_argument("--omp-active", action="store_true", help="leave OMP_WAIT_POLICY unset (spin, then sleep)")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return run(p.parse_args())


if __name__ == "__main__":
    sys.exit(main())
