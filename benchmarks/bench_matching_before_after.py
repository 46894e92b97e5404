"""The default matcher of this checkout vs the one of an earlier commit, round-robin in one process.

``python -m benchmarks.bench_matching_before_after --before REV --json OUT``: the earlier commit's
``semcond_core.matching`` (and the modules it imports) is read with ``git show`` into a temporary package
``semcond_core_before``, so both versions run side by side on the same descriptors (``bench matching``'s:
the fountain pair's XFeat + EfficientNet-Lite0 features, and their 256+256 isometries), interleaved call by
call (no naive GEMM in that round-robin: a call right after the earlier matcher pays that matcher's torch
thread-count switches — ``--naive`` times "after" against the naive GEMM in a second round-robin of their
own, as the size sweep of ``bench matching`` does). ``--pairs`` picks the single-pair shapes. Cases: single pairs (square and unequal) and the node's
one-to-many call (``match_one_to_many``, one query against ``REFS`` read-only reference images, strategy
``segments``). Every "after" result is checked identical to the "before" one. Writes JSON: per case the
medians and ``after_over_before``.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import numpy as np

from benchmarks.bench_matching_screen_threads import parse_shape
from benchmarks.common import load_average, machine_info, passive_omp_wait, set_threads, time_interleaved, write_json

log = logging.getLogger(__name__)

MODULES = ("__init__", "errors", "types", "match_refs", "match_kernels", "matching")
PAIRS = ((256, 256), (512, 512), (1024, 1024), (2048, 2048), (4096, 4096), (512, 2048))
REFS = 10           # the node's retrieved map images
REF_KEYPOINTS = 1024


def load_before(rev: str, repo: Path, into: Path) -> ModuleType:
    """``semcond_core.matching`` as of ``rev``, imported as ``semcond_core_before.matching``."""
    pkg = into / "semcond_core_before"
    pkg.mkdir()
    for name in MODULES:
        src = subprocess.run(["git", "show", f"{rev}:semcond_core/{name}.py"], cwd=repo, check=True,
                             capture_output=True, text=True).stdout
        (pkg / f"{name}.py").write_text(src)
    sys.path.insert(0, str(into))
    return importlib.import_module("semcond_core_before.matching")


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip((a.idx0, a.idx1, a.scores), (b.idx0, b.idx1, b.scores)))


def run(args: argparse.Namespace) -> int:
    omp = passive_omp_wait()
    set_threads(2)
    import torch

    import semcond_core.matching as after
    from benchmarks.bench_matching import extract_descriptors, isometry, load_pair, naive_fp32

    repo = Path(__file__).resolve().parents[1]
    load_start = load_average()
    with tempfile.TemporaryDirectory() as tmp:
        before = load_before(args.before, repo, Path(tmp))
        imgs = load_pair()
        feats, _ = extract_descriptors(imgs[:2], 4096)
        lift = (isometry(feats[0]["texture"].shape[1], 256, 1), isometry(feats[0]["semantic"].shape[1], 256, 2))
        rows = []
        for dims, lf in (("64+152", None), ("256+256", lift)):
            d = [{k: (f[k] if lf is None else f[k] @ lf[0 if k == "texture" else 1]).astype(np.float32)
                  for k in ("texture", "semantic")} for f in feats]
            for n0, n1 in args.pairs:
                x = [torch.from_numpy(np.ascontiguousarray(a)) for a in
                     (d[0]["texture"][:n0], d[1]["texture"][:n1], d[0]["semantic"][:n0], d[1]["semantic"][:n1])]
                reps = args.repeats if n0 * n1 <= 1024 ** 2 else max(3, args.repeats // 3)
                for approx in args.approx:                    # explicit first stages (their own round-robin)
                    cf = (before.MatcherConfig(approx=approx), after.MatcherConfig(approx=approx))
                    fa = {"before": lambda c=cf[0]: before.mnn_match(*x, config=c),
                          "after": lambda c=cf[1]: after.mnn_match(*x, config=c)}
                    rows.append(_row(dims, f"pair {n0}x{n1} approx={approx}", time_interleaved(fa, repeats=reps),
                                     _same(fa["before"](), fa["after"]())))
                    log.info("%s", rows[-1])
                fns = {"before": lambda: before.mnn_match(*x), "after": lambda: after.mnn_match(*x)}
                same = _same(fns["before"](), fns["after"]())
                t = time_interleaved(fns, repeats=reps)
                if args.naive:                                # its own round-robin (see the docstring)
                    t.update(time_interleaved({"naive": lambda: naive_fp32(*x), "after_vs_naive": fns["after"]},
                                              repeats=args.repeats if n0 * n1 <= 1024 ** 2 else max(3, args.repeats // 3)))
                rows.append(_row(dims, f"pair {n0}x{n1}", t, same))
                log.info("%s", rows[-1])
            if args.one_to_many:
                rows.append(_one_to_many(dims, d, before, after, args.repeats))
                log.info("%s", rows[-1])
    write_json(args.json, {"benchmark": "matching_before_after", "before": args.before,
                           "after": subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True,
                                                   text=True).stdout.strip() + " (+ working tree)",
                           "threads": 2, "openmp": omp, "machine": machine_info(),
                           "load_average": {"before": load_start, "end": load_average()}, "rows": rows})
    return 0


def _one_to_many(dims: str, d: list[dict], before: ModuleType, after: ModuleType, repeats: int) -> dict:
    """One query (1024 keypoints) against REFS read-only images of REF_KEYPOINTS (windows of image 1's)."""
    n = REF_KEYPOINTS
    step = (len(d[1]["texture"]) - n) // (REFS - 1)
    calls = {}
    for name, mod in (("before", before), ("after", after)):
        F = importlib.import_module(mod.__name__.rsplit(".", 1)[0] + ".types").Features

        def feat(t, s, F=F):
            t, s = np.ascontiguousarray(t), np.ascontiguousarray(s)
            t.setflags(write=False)
            s.setflags(write=False)
            return F(np.zeros((len(t), 2), np.float32), np.ones(len(t), np.float32), t, s, (1296, 968))
        q = feat(d[0]["texture"][:n], d[0]["semantic"][:n])
        refs = [feat(d[1]["texture"][k * step:k * step + n], d[1]["semantic"][k * step:k * step + n])
                for k in range(REFS)]
        calls[name] = (lambda mod=mod, q=q, refs=refs: mod.match_one_to_many(q, refs))
    same = all(_same(a, b) for a, b in zip(calls["before"](), calls["after"]()))
    return _row(dims, f"one_to_many {n} x {REFS}x{n}", time_interleaved(calls, repeats=repeats), same)


def _row(dims: str, case: str, t: dict, same: bool) -> dict:
    row = {"dims": dims, "case": case, **{f"{k}_ms": round(v.median_ms, 3) for k, v in t.items()},
           "after_over_before": round(t["after"].median_ms / t["before"].median_ms, 3), "identical": same}
    if "naive" in t:
        row["after_over_naive"] = round(t["after_vs_naive"].median_ms / t["naive"].median_ms, 3)
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--before", required=True, help="git revision of the 'before' matcher")
    p.add_argument("--json", required=True)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--pairs", type=parse_shape, nargs="+", default=list(PAIRS), help="single pairs, e.g. 256x4096")
    p.add_argument("--naive", action="store_true",
                   help="also time 'after' against the naive fp32 GEMM (a separate round-robin per pair)")
    p.add_argument("--no-one-to-many", dest="one_to_many", action="store_false")
    p.add_argument("--approx", nargs="*", default=[], choices=("int8", "bf16", "fp32"),
                   help="also time these explicit first stages per pair (before vs after)")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return run(p.parse_args())


if __name__ == "__main__":
    sys.exit(main())
