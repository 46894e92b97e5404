"""How much of a dev-localization difference is noise: the same queries under several RANSAC seeds.

``python -m benchmarks.bench_dev_seed_noise --json OUT [--seeds N] [--scenes A,B] [--semantic-precisions fp32,bf16]``:
for every dev scene (:data:`benchmarks.bench_dev_localization.SCENES`, maps of its even frames), the odd
frames are extracted once per semantic precision (``LocalizerConfig.semantic_precision``) and localized
with ``ransac_seed`` 0 … N−1. Per precision: recall at (5 cm, 5°) and median camera-centre error over the
seeds (min / mean / max), and every query's error per seed — so a query on the 5 cm border shows as one.
A precision is "within noise" of the first when its seed range of recall and median error overlaps the
first's (:func:`within_noise`).
"""
from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from typing import Any, Sequence

import numpy as np

from benchmarks.bench_dev_localization import DATA, SCENES, ensure_dev_map
from benchmarks.common import load_average, passive_omp_wait, set_threads, write_json

log = logging.getLogger(__name__)


def _spread(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, float)
    return {"min": round(float(v.min()), 5), "mean": round(float(v.mean()), 5), "max": round(float(v.max()), 5)}


def scene_rows(scene: str, precisions: Sequence[str], seeds: int, max_keypoints: int = 1024) -> dict[str, Any]:
    from semcond_core.datasets import load_dataset
    from semcond_core.evaluation import evaluate_localization, recall_key
    from semcond_core.localization import Localizer, LocalizerConfig

    dataset = SCENES[scene].format(data=str(DATA))
    map_dir = ensure_dev_map(scene, dataset, max_keypoints)
    queries = list(load_dataset(dataset, "odd").images)
    gt = {q.name: q.cam_from_world for q in queries}
    out: dict[str, Any] = {"queries": len(queries)}
    for sp in precisions:
        loc = Localizer.from_map(map_dir, LocalizerConfig(device="cpu", max_keypoints=max_keypoints,
                                                          semantic_precision=sp))
        try:
            feats = [(q, loc.extract(q.load_image())) for q in queries]
            base = loc.config
            recall, median, per_query = [], [], {q.name: [] for q in queries}
            for seed in range(seeds):
                loc.config = replace(base, ransac_seed=seed)
                est = {}
                for q, f in feats:
                    r = loc.localize_features(f, q.camera)
                    est[q.name] = r.pose if r.success else None
                ev = evaluate_localization(est, gt)
                recall.append(ev.recall[recall_key(0.05, 5.0)])
                median.append(ev.to_json()["median_translation_m"])
                for q in queries:
                    p = est[q.name]
                    per_query[q.name].append(None if p is None else round(float(np.linalg.norm(
                        p.center - q.cam_from_world.center)), 5))
            out[sp] = {"recall_5cm_5deg": _spread(recall), "median_error_m": _spread(median),
                       "recall_per_seed": recall, "median_error_per_seed": [round(m, 5) for m in median],
                       "error_m_per_query_and_seed": per_query}
        finally:
            loc.bundle.close()
    first = precisions[0]
    for sp in precisions[1:]:
        out[sp]["within_noise_of_" + first] = within_noise(out[first], out[sp])
    return out


def within_noise(ref: dict, alt: dict) -> bool:
    """Overlapping seed ranges of recall at 5 cm and of median error (``alt`` not outside ``ref``'s noise)."""
    r, a = ref["recall_5cm_5deg"], alt["recall_5cm_5deg"]
    e, b = ref["median_error_m"], alt["median_error_m"]
    return a["max"] >= r["min"] and b["min"] <= e["max"]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--semantic-precisions", default="fp32,bf16")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    passive_omp_wait()
    set_threads(2)
    before = load_average()
    precisions = tuple(args.semantic_precisions.split(","))
    rows = {}
    for scene in args.scenes.split(","):
        rows[scene] = scene_rows(scene, precisions, args.seeds)
        log.info("%s: %s", scene, {sp: (rows[scene][sp]["recall_5cm_5deg"], rows[scene][sp]["median_error_m"])
                                   for sp in precisions})
    write_json(args.json, {"benchmark": "dev_seed_noise", "seeds": args.seeds, "semantic_precisions": precisions,
                           "map": "even frames, known poses, conditioned without reasoning", "queries": "odd frames",
                           "scenes": rows, "load_average_before": before, "load_average_after": load_average()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
