"""Cost of the verify stage, before/after in the same run: same queries, same map, round-robin.

``python -m benchmarks.bench_verify_cost --scene NAME=DATASET@MAP_FRAMES@QUERY_FRAMES[@QUERY_DATASET] ...
--json OUT`` builds each map once (``--work DIR``, the cache of :mod:`benchmarks.bench_verification`),
extracts every query once, then localizes the cached features with each variant, round-robin per query
(``--repeats`` times), so machine load hits them alike. ``reference`` is the verification as it was
before issue #11's cost work (group PnPs one after another after the merged PnP, whole-map scores with the
numpy path); ``default`` is today's. Per variant: median verify-stage and verify+PnP milliseconds (the
group PnPs of ``default`` run during the merged PnP, so ``pnp+verify`` is the figure that counts), total
``localize_features`` time, and the decision of every query compared with ``reference``'s: published /
refused, refusal reason, pose and covariance (``identical`` means bit-equal).

``--before-ref GITREF`` adds ``before`` (and ``before-1``, its one-thread path: the CPU work, to compare with
``reference``): the verifier of ``semcond_core/verification.py`` at that commit (loaded
from git next to today's, same map, same features) with the whole-map score as it was
(:func:`semcond_core.guided.guided_score_reference`): today's code against the code it replaces, in the same run;
decisions are then compared with ``before``'s. ``off`` (verification disabled) gives the stage's cost in
the same run: ``overhead_ms`` = median total minus ``off``'s, per query.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from semcond_core.verification import VerificationConfig

from .bench_verification import scene_map
from .common import load_average, peak_rss_mb

log = logging.getLogger(__name__)

VARIANTS: dict[str, VerificationConfig] = {
    "off": VerificationConfig(enabled=False),
    "reference": VerificationConfig(threads=1),
    "default": VerificationConfig(),
}


def before_verifier(ref: str) -> type:
    """The ``Verifier`` class of ``semcond_core/verification.py`` at git ``ref``, imported as a module of today's
    package (its relative imports resolve to today's ``guided``, ``solve_pool``, ``types``)."""
    import importlib.util
    import subprocess
    import sys

    import semcond_core

    root = Path(semcond_core.__file__).resolve().parent.parent
    src = subprocess.run(["git", "-C", str(root), "show", f"{ref}:semcond_core/verification.py"], check=True,
                         capture_output=True, text=True).stdout
    name = "semcond_core._verification_before"
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "semcond_core"
    sys.modules[name] = mod
    exec(compile(src, f"{ref}:semcond_core/verification.py", "exec"), mod.__dict__)
    return mod.Verifier


def _before_localizer(base, config: VerificationConfig, verifier_cls: type):
    """A localizer sharing ``base``'s map and method, with the ``before`` verifier and whole-map score."""
    from semcond_core.guided import guided_score_reference
    from semcond_core.localization import Localizer

    class Before(Localizer):
        def _guided_scorer(self, features, camera):
            points, cfg = self.map_points(), self.config.verification.guided
            return lambda pose: guided_score_reference(pose, camera, features, points, cfg)

    class BeforeVerifier(verifier_cls):
        def verify(self, *args, idle=None, added=(), **kwargs):   # the replaced verifier had no idle-time hook
            return super().verify(*args, **kwargs)               # … nor the second pass' added matches

        def prepare(self, *args, known=None, **kwargs):           # … nor the retry's reused group PnPs
            return super().prepare(*args, **kwargs)

    loc = Before(base.bundle, base.method, replace(base.config, verification=config))
    loc.verifier = BeforeVerifier(config)
    return loc


def _same(a, b) -> dict:
    """How result ``b`` differs from ``a`` (the reference's)."""
    out = {"success": a.success == b.success, "reason": a.reason == b.reason}
    if a.success and b.success:
        out["pose"] = bool(np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t))
        out["covariance"] = bool(a.covariance is None and b.covariance is None or
                                 np.array_equal(a.covariance, b.covariance))
    return out


def run_scene(name: str, spec: str, work: Path, max_keypoints: int, variants: dict[str, VerificationConfig],
              repeats: int, before: type | None = None) -> dict:
    from semcond_core.datasets import load_dataset
    from semcond_core.localization import Localizer

    base, dataset, map_frames, query_frames, query_dataset = scene_map(spec, work, "conditioned", max_keypoints)
    locs, configs = {}, {}
    if before is not None:       # first: the decisions are compared with its; "before-1": one thread (its CPU work)
        configs = {"before": VerificationConfig(), "before-1": VerificationConfig(threads=1)}
        locs = {k: _before_localizer(base, c, before) for k, c in configs.items()}
    locs.update({k: Localizer(base.bundle, base.method, replace(base.config, verification=v))
                 for k, v in variants.items()})
    configs.update(variants)
    compared = [k for k in locs if configs[k].enabled]
    for loc in locs.values():
        loc._map_points = base.map_points()        # one index (and its twins) for all: built once, not timed
    queries = load_dataset(query_dataset, query_frames).images
    feats = [base.extract(im.load_image()) for im in queries]
    for k, loc in locs.items():                    # warm-up: compiled kernels, thread pools
        loc.localize_features(feats[0], queries[0].camera)
    ms = {k: {"verify": [], "pnp+verify": [], "total": []} for k in locs}
    diffs = {k: [] for k in locs}
    for r in range(repeats):
        for i, (im, f) in enumerate(zip(queries, feats)):
            res = {}
            order = list(locs) if (i + r) % 2 == 0 else list(locs)[::-1]
            for k in order:
                t = time.perf_counter()
                res[k] = locs[k].localize_features(f, im.camera)
                ms[k]["total"].append((time.perf_counter() - t) * 1e3)
                ms[k]["verify"].append(res[k].timings_ms.get("verify", 0.0))
                ms[k]["pnp+verify"].append(res[k].timings_ms.get("verify", 0.0) + res[k].timings_ms.get("pnp", 0.0))
            if r == 0:
                ref = res[compared[0]]
                for k in compared:
                    d = _same(ref, res[k])
                    if not all(d.values()):
                        diffs[k].append({"name": im.name, **d, "reference": ref.reason[:200],
                                         "this": res[k].reason[:200]})
    out = {"dataset": dataset, "map_frames": map_frames, "query_frames": query_frames,
           "query_dataset": query_dataset, "queries": len(queries), "repeats": repeats,
           "map_points": len(base.map_points()), "variants": {}}
    first = compared[0]
    off = next((k for k in locs if not configs[k].enabled), None)
    for k in locs:
        med = {s: float(np.median(v)) for s, v in ms[k].items()}
        over = None if off is None else float(np.median(np.asarray(ms[k]["total"]) - np.asarray(ms[off]["total"])))
        out["variants"][k] = {
            "config": {f: getattr(configs[k], f) for f in ("enabled", "threads")},
            "overhead_ms_median": over,
            "ratio_total_vs_off": med["total"] / float(np.median(ms[off]["total"])) if off else None,
            "verify_ms_median": med["verify"], "pnp_verify_ms_median": med["pnp+verify"],
            "total_ms_median": med["total"],
            "ratio_pnp_verify_vs_reference": med["pnp+verify"] / max(np.median(ms[first]["pnp+verify"]), 1e-9),
            "ratio_verify_vs_reference": med["verify"] / max(np.median(ms[first]["verify"]), 1e-9),
            "decisions_differing": diffs[k], "identical": not diffs[k] if k in compared else None,
            "decisions_compared_with": first if k in compared else None}
        log.info("%s %-10s verify %.1f ms, pnp+verify %.1f ms, total %.1f ms (%s ms over off); %d decisions differ "
                 "from %s", name, k, med["verify"], med["pnp+verify"], med["total"],
                 "-" if over is None else f"{over:.1f}", len(diffs[k]), first)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", action="append", required=True, help="NAME=DATASET@MAP_FRAMES@QUERY_FRAMES[@QUERY_DATASET]")
    p.add_argument("--work", default="out/bench_verification", help="map cache directory")
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--before-ref", help="also time the verifier of this git commit ('before', module doc)")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    variants = {k: VARIANTS[k] for k in args.variants.split(",")}
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    before = before_verifier(args.before_ref) if args.before_ref else None
    result = {"load_average_start": load_average(), "max_keypoints": args.max_keypoints, "before_ref": args.before_ref,
              "scenes": {}}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    for sc in args.scene:
        name, spec = sc.split("=", 1)
        result["scenes"][name] = run_scene(name, spec, work, args.max_keypoints, variants, args.repeats, before)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    result["load_average_end"] = load_average()
    result["peak_rss_mb"] = peak_rss_mb()
    Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
