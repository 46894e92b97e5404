"""Where the verify stage's time goes in the node's pipeline: a per-frame timeline of its sub-steps.

``python -m benchmarks.profile_verify_stage --json OUT [--keypoints 1024] [--passes 3]`` localizes the latency
bench's frames (``synthetic:small`` test frames, its cached map, :func:`benchmarks.bench_latency.ensure_map`) in
this process as the node does — extract, then ``localize_features`` — with the default verification, and records
every sub-step with ``time.perf_counter_ns``: the merged PnP, each group PnP (and the group's merge), each
hypothesis' support, whole-map scores, the winner's re-solve, the merged pose's covariance and the caller thread's
waits for pool results. Per sub-step it reports the time spent on the caller's thread — what the frame waits for,
waits included — and on the pool's threads, and per frame which pool jobs the caller had to wait for (the
critical path's group PnPs). Instrumentation only wraps the functions; the decisions are the localizer's own.
"""
from __future__ import annotations

import argparse
import logging
import statistics
import threading
import time
from collections import defaultdict
from dataclasses import replace
from typing import Any, Callable

from .common import load_average, passive_omp_wait, set_threads, write_json

log = logging.getLogger(__name__)


class Timeline:
    """(thread, label, start ns, end ns) events of the instrumented calls, per frame."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, int, int, int]] = []   # … and the thread's CPU ns
        self.local = threading.local()
        self.lock = threading.Lock()

    def record(self, label: str, t0: int, t1: int, cpu: int = 0) -> None:
        with self.lock:
            self.events.append((threading.current_thread().name, label, t0, t1, cpu))

    def wrap(self, fn: Callable, label: str | Callable[..., str]) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            name = label(*args, **kwargs) if callable(label) else label
            prev = getattr(self.local, "label", None)
            self.local.label = name
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                self.record(name, t0, time.perf_counter_ns(), time.thread_time_ns() - c0)
                self.local.label = prev
        return timed


def instrument(loc, tl: Timeline) -> None:
    """Wrap the localizer's and verifier's sub-steps (instance and module attributes) to record into ``tl``."""
    import semcond_core.localization as localization
    import semcond_core.solve_pool as solve_pool
    import semcond_core.verification as verification

    solve = loc._solve

    def solve_label(*args: Any, **kwargs: Any) -> str:
        outer = getattr(tl.local, "label", None)
        return {"group_pnp": "group_pnp.ransac", "resolve": "resolve.solve"}.get(outer, "merged_pnp")
    loc._solve = tl.wrap(solve, solve_label)
    solve_pose = loc._solve_pose
    loc._solve_pose = tl.wrap(solve_pose, lambda *a, **k: "resolve" if (a[3] if len(a) > 3 else k.get("final", True))
                              else "group_pnp")
    loc._covariance = tl.wrap(loc._covariance, "covariance")
    loc.image_matches = tl.wrap(loc.image_matches, "matching")
    verification._group_solve = tl.wrap(verification._group_solve, "group_job")
    verification.merge_best = tl.wrap(verification.merge_best, "merge_best")
    verification.Candidates.hypothesis = tl.wrap(verification.Candidates.hypothesis, "support")
    localization.guided_score = tl.wrap(localization.guided_score, "whole_map_score")
    verification.Verifier.verify = tl.wrap(verification.Verifier.verify, "verify_call")
    verification.Verifier._resolve = tl.wrap(verification.Verifier._resolve, "resolve_submit")
    verification.Verifier.prepare = tl.wrap(verification.Verifier.prepare, "prepare")
    result = solve_pool.Pending.result

    def waited(self: Any) -> Any:
        if self.done():
            return result(self)
        t0 = time.perf_counter_ns()
        try:
            return result(self)
        finally:
            tl.record(f"wait:{getattr(self, 'label', '?')}", t0, time.perf_counter_ns())
    solve_pool.Pending.result = waited
    submit = solve_pool.SolvePool.submit

    def labelled(self: Any, fn: Callable, *args: Any, **kwargs: Any) -> Any:
        p = submit(self, fn, *args, **kwargs)
        p.label = {"_group_solve": "group_pnp", "timed": "group_pnp"}.get(getattr(fn, "__name__", ""), "") or \
            ("whole_map_score" if args else "resolve")
        return p
    solve_pool.SolvePool.submit = labelled


def frame_summary(events: list[tuple[str, str, int, int, int]], t0: int, t1: int, caller: str) -> dict[str, Any]:
    """Per label: ms (wall; CPU) on the caller's thread and on pool threads; the frame's verify window; when the
    group jobs end after the merged PnP."""
    own: dict[str, float] = defaultdict(float)
    pool: dict[str, float] = defaultdict(float)
    cpu: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    merged_end = None
    verify_span = None
    for th, label, a, b, c in events:
        if a < t0 or b > t1:
            continue
        ms = (b - a) / 1e6
        (own if th == caller else pool)[label] += ms
        cpu[label] += c / 1e6
        counts[label] += 1
        if label == "merged_pnp" and th == caller:
            merged_end = b
        if label == "verify_call" and th == caller and verify_span is None:
            verify_span = (a, b)
    group_ends = [b for th, label, a, b, _ in events if label == "group_job" and t0 <= a and b <= t1]
    out = {"total_ms": (t1 - t0) / 1e6, "caller_ms": dict(own), "pool_ms": dict(pool), "cpu_ms": dict(cpu),
           "counts": dict(counts),
           "group_jobs_after_merged_pnp_ms": [round((e - merged_end) / 1e6, 3) for e in group_ends]
           if merged_end else []}
    if verify_span:
        out["first_verify_call_ms"] = (verify_span[1] - verify_span[0]) / 1e6
        out["merged_pnp_end_to_verify_start_ms"] = (verify_span[0] - merged_end) / 1e6 if merged_end else None
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True)
    p.add_argument("--keypoints", type=int, default=1024)
    p.add_argument("--passes", type=int, default=3)
    args = p.parse_args(argv)
    passive_omp_wait()
    set_threads(2)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from semcond_core.datasets import load_dataset
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.verification import VerificationConfig

    from .bench_latency import SCENE, ensure_map

    load0 = load_average()
    frames = list(load_dataset(SCENE, "test").images)
    loc = Localizer.from_map(ensure_map(SCENE, args.keypoints, progress=False),
                             LocalizerConfig(max_keypoints=args.keypoints, device="cpu"))
    off = Localizer(loc.bundle, loc.method, replace(loc.config, verification=VerificationConfig(enabled=False)))
    loc.map_points()
    loc.prepare_matching()
    imgs = [f.load_image() for f in frames]
    for f, img in zip(frames[:2], imgs[:2]):     # warm-up, as the node's
        loc.localize_features(loc.extract(img), f.camera)
    tl = Timeline()
    instrument(loc, tl)
    caller = threading.current_thread().name
    rows = []
    for _ in range(args.passes):
        for f, img in zip(frames, imgs):
            feats = loc.extract(img)
            t0 = time.perf_counter_ns()
            res = loc.localize_features(feats, f.camera)
            t1 = time.perf_counter_ns()
            row = frame_summary(tl.events, t0, t1, caller)
            t2 = time.perf_counter_ns()
            res_off = off.localize_features(feats, f.camera)       # the same frame, verification off
            row["events"] = [(th[-1:], label, round((a - t0) / 1e6, 2), round((b - t0) / 1e6, 2))
                             for th, label, a, b, _ in tl.events if t0 <= a and b <= t1]
            row.update(name=f.name, success=res.success, timings_ms=res.timings_ms,
                       off_timings_ms={**res_off.timings_ms, "total": (time.perf_counter_ns() - t2) / 1e6})
            rows.append(row)
            tl.events.clear()
    labels = sorted({k for r in rows for k in list(r["caller_ms"]) + list(r["pool_ms"])})

    def med(key: str, label: str) -> float:
        return statistics.median(r[key].get(label, 0.0) for r in rows)

    def mean(key: str, label: str) -> float:
        return statistics.fmean(r[key].get(label, 0.0) for r in rows)
    summary = {label: {"caller_ms_median": round(med("caller_ms", label), 3),
                       "caller_ms_mean": round(mean("caller_ms", label), 3),
                       "pool_ms_median": round(med("pool_ms", label), 3),
                       "pool_ms_mean": round(mean("pool_ms", label), 3),
                       "cpu_ms_mean": round(mean("cpu_ms", label), 3),
                       "calls_per_frame": round(statistics.fmean(r["counts"].get(label, 0) for r in rows), 2)}
               for label in labels}
    stages = {k: round(statistics.median(r["timings_ms"].get(k, 0.0) for r in rows), 3)
              for k in ("matching", "pnp", "verify", "total")}
    stages_off = {k: round(statistics.median(r["off_timings_ms"].get(k, 0.0) for r in rows), 3)
                  for k in ("matching", "pnp", "total")}
    payload = {"benchmark": "profile_verify_stage", "keypoints": args.keypoints, "frames": len(rows),
               "load_average_start": load0, "load_average_end": load_average(), "stages_ms_median": stages,
               "stages_ms_median_verification_off": stages_off,
               "substeps": summary, "per_frame": rows}
    write_json(args.json, payload)
    for label, s in summary.items():
        log.info("%-24s caller %6.2f ms (mean %6.2f)  pool %6.2f ms (mean %6.2f)  CPU mean %6.2f ms  %.2f calls",
                 label, s["caller_ms_median"], s["caller_ms_mean"], s["pool_ms_median"], s["pool_ms_mean"],
                 s["cpu_ms_mean"], s["calls_per_frame"])
    log.info("stages (median): %s; verification off: %s; load %s -> %s", stages, stages_off, load0,
             payload["load_average_end"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
