"""Dev localization check for speed changes: same maps, same queries, each variant side by side.

``python -m benchmarks.bench_dev_localization --json OUT [--variants union,points,per_image]
[--scenes NAME,...] [--max-keypoints N]``: for every dev scene, a map of its even frames (known poses,
conditioned method without reasoning, cached under ``$SEMCOND_BENCH_CACHE``), then its odd frames
localized with each matching strategy (:mod:`semcond_core.correspondence`) → median camera-centre /
rotation error, recall at (5 cm, 5°), localized count and the median matching time. A strategy "loses
nothing" when it localizes as many queries, its recall at 5 cm is not lower and its median error is within
``TOLERANCE`` of the reference (``per_image``).

A variant ``<strategy>_torch`` runs that strategy with the matcher's torch ops only (numba absent): the
before/after of the compiled matcher kernels (``poses_sha1`` equal = identical poses). A variant
``<strategy>_noverify`` runs it with pose verification off — the only setting in which ``union`` and
``points`` apply (with verification the localizer matches per image, i.e. ``segments``).

``--runtimes torch,auto --precisions fp32,bf16 --variants segments`` (issue #12): the queries are also
extracted with every CNN runtime × precision (:mod:`semcond_core.runtime`; the map stays as built), each
combination one row ``<strategy>@<runtime>-<precision>``, compared with the first one
(``loses_nothing_vs_first``) — the before/after check of a runtime change, same maps and queries, same run.
``--semantic-precisions fp32,auto`` (session 10) adds the semantic backbone's precision
(``LocalizerConfig.semantic_precision``) to the combinations: rows ``<strategy>@<runtime>-<precision>-sem_<sp>``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from benchmarks.common import load_average, passive_omp_wait, set_threads, without_kernels, write_json

log = logging.getLogger(__name__)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SCENES: dict[str, str] = {
    "fountain-P11": "strecha:{data}/strecha/fountain-P11",
    "Herz-Jesus-P25": "strecha:{data}/strecha/Herz-Jesus-P25",
    "bundler-kermit": "colmap:{data}/scenes/bundler-kermit",
    "llff-fern": "colmap:{data}/scenes/llff-fern",
    "nerf-beer": "colmap:{data}/scenes/nerf-beer",
}
VARIANTS = ("per_image", "union", "points")
RUNTIMES = ("auto",)
PRECISIONS = ("fp32",)
SEMANTIC_PRECISIONS = ("auto",)
TOLERANCE = {"median_error_m": 0.002, "relative": 0.15}


@dataclass(frozen=True)
class DevConfig:
    scenes: tuple[str, ...] = tuple(SCENES)
    variants: tuple[str, ...] = VARIANTS
    max_keypoints: int = 1024
    runtimes: tuple[str, ...] = RUNTIMES
    precisions: tuple[str, ...] = PRECISIONS
    semantic_precisions: tuple[str, ...] = SEMANTIC_PRECISIONS
    data_root: str = str(DATA)
    threads: int = 2


def ensure_dev_map(scene: str, dataset: str, max_keypoints: int) -> Path:
    from benchmarks.bench_latency import cache_root
    from semcond_core.datasets import load_dataset
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    settings = MethodSettings(name="conditioned", max_keypoints=int(max_keypoints), reasoning=False)
    method = settings.build(device="cpu")
    key = json.dumps({"dataset": dataset, "settings": settings.to_dict(), "identity": method.identity()},
                     sort_keys=True, default=str)
    out = cache_root() / f"dev-{scene}-{hashlib.sha1(key.encode()).hexdigest()[:10]}"
    stamp = out / ".semcond-bench-key"
    if not ((out / "map.yaml").is_file() and stamp.is_file() and stamp.read_text() == key):
        build_map(load_dataset(dataset, "even"), out, method, MapBuildConfig(settings=settings, progress=False))
        stamp.write_text(key)
    return out


def localize_variants(map_dir: Path, dataset: str, variants: Sequence[str], max_keypoints: int,
                      runtime: str = "auto", precision: str = "fp32", suffix: str = "",
                      semantic_precision: str = "auto") -> dict[str, Any]:
    from semcond_core.correspondence import CorrespondenceMatcher
    from semcond_core.datasets import load_dataset
    from semcond_core.evaluation import evaluate_localization, recall_key
    from semcond_core.localization import Localizer, LocalizerConfig

    loc = Localizer.from_map(map_dir, LocalizerConfig(device="cpu", max_keypoints=max_keypoints, runtime=runtime,
                                                      precision=precision, semantic_precision=semantic_precision))
    queries = list(load_dataset(dataset, "odd").images)
    feats = [(q, loc.extract(q.load_image())) for q in queries]
    cfg = loc.config
    gt = {q.name: q.cam_from_world for q in queries}
    out: dict[str, Any] = {"queries": len(queries)}
    try:
        for v in variants:
            noverify = v.endswith("_noverify")
            base = v[:-len("_noverify")] if noverify else v
            torch_only = base.endswith("_torch")              # the matcher without its compiled kernels
            strategy = base[:-len("_torch")] if torch_only else base
            loc._matcher = CorrespondenceMatcher(loc.bundle, loc.method, strategy)
            loc.config = replace(cfg, matching=strategy, verification=replace(cfg.verification, enabled=False)) \
                if noverify else replace(cfg, matching=strategy)
            est, ms, inl = {}, [], []
            for q, f in feats:
                r = without_kernels(lambda: loc.localize_features(f, q.camera)) if torch_only else \
                    loc.localize_features(f, q.camera)
                ms.append(r.timings_ms.get("matching", math.nan))
                inl.append(r.num_inliers)
                est[q.name] = r.pose if r.success else None
            ev = evaluate_localization(est, gt)
            d = ev.to_json()
            out[v + suffix] = {"localized": sum(p is not None for p in est.values()),
                      "median_error_m": d["median_translation_m"], "median_error_deg": d["median_rotation_deg"],
                      "recall_5cm_5deg": ev.recall[recall_key(0.05, 5.0)],
                      "recall_1cm_1deg": ev.recall[recall_key(0.01, 1.0)],
                      "median_inliers": float(np.median(inl)), "matching_ms_median": round(float(np.median(ms)), 2),
                      "poses_sha1": _pose_digest(est)}
    finally:
        loc.config = cfg
        loc.bundle.close()
    return out


def _pose_digest(est: dict[str, Any]) -> str:
    """sha1 over the estimated poses (float64 bytes, by query name): equal digests = identical poses."""
    h = hashlib.sha1()
    for name in sorted(est):
        p = est[name]
        h.update(name.encode())
        if p is not None:
            h.update(np.asarray(p.matrix, np.float64).tobytes())
    return h.hexdigest()


def loses_nothing(ref: dict, alt: dict) -> bool:
    if alt["localized"] < ref["localized"] or alt["recall_5cm_5deg"] < ref["recall_5cm_5deg"]:
        return False
    a, b = ref["median_error_m"], alt["median_error_m"]
    if a is None or b is None:
        return a is None and b is None
    return b - a <= max(TOLERANCE["median_error_m"], TOLERANCE["relative"] * a)


def run_dev(config: DevConfig = DevConfig()) -> dict[str, Any]:
    from semcond_core.runtime import native_bf16

    before = load_average()
    rows = {}
    for scene in config.scenes:
        dataset = SCENES[scene].format(data=config.data_root)
        t = time.perf_counter()
        map_dir = ensure_dev_map(scene, dataset, config.max_keypoints)
        sems = config.semantic_precisions
        combos = [(r, p, sp) for r in config.runtimes for p in config.precisions for sp in sems]

        def tag(r: str, p: str, sp: str) -> str:
            return f"@{r}-{p}" + (f"-sem_{sp}" if len(sems) > 1 else "")

        res: dict[str, Any] = {}
        for r, p, sp in combos:
            suffix = "" if len(combos) == 1 else tag(r, p, sp)
            res.update(localize_variants(map_dir, dataset, config.variants, config.max_keypoints, r, p, suffix, sp))
        if len(combos) > 1:
            first = [k for k in res if k.endswith(tag(*combos[0]))]
            for k in first:
                base = k.split("@")[0]
                for c in combos[1:]:
                    res[base + tag(*c)]["loses_nothing_vs_first"] = loses_nothing(res[k], res[base + tag(*c)])
        elif "per_image" in res:
            for v in config.variants:
                if v != "per_image":
                    res[v]["loses_nothing_vs_per_image"] = loses_nothing(res["per_image"], res[v])
        res["wall_s"] = round(time.perf_counter() - t, 1)
        rows[scene] = res
        log.info("%s: %s", scene, json.dumps(res))
    return {"benchmark": "dev_localization", "max_keypoints": config.max_keypoints,
            "map": "even frames, known poses, conditioned without reasoning", "queries": "odd frames",
            "tolerance": TOLERANCE, "scenes": rows, "load_average": load_average(), "load_average_before": before,
            "native_bf16": native_bf16()}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--runtimes", default=",".join(RUNTIMES), help="CNN runtimes for the queries: torch,auto,openvino")
    p.add_argument("--precisions", default=",".join(PRECISIONS), help="fp32,bf16")
    p.add_argument("--semantic-precisions", default=",".join(SEMANTIC_PRECISIONS), help="auto,fp32,bf16")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    passive_omp_wait()
    set_threads(2)
    cfg = DevConfig(scenes=tuple(args.scenes.split(",")), variants=tuple(args.variants.split(",")),
                    max_keypoints=args.max_keypoints, runtimes=tuple(args.runtimes.split(",")),
                    precisions=tuple(args.precisions.split(",")),
                    semantic_precisions=tuple(args.semantic_precisions.split(",")))
    write_json(args.json, run_dev(cfg))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
