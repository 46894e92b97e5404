"""Is the true place among the retrieved map images? Per query of a scene (refused ones first).

``python -m benchmarks.retrieval_misses --scene NAME=DATASET@MAP_FRAMES@QUERY_FRAMES ... --json OUT``
(maps built or reused in ``--work``, as ``bench_verification``). For every query, localized with ``--variant``'s
verification (default ``no-distinct-pass``: the default before the second pass this measurement led to):

* the *true-place images*: map images that observe at least ``--min-shared`` (the covisibility grouping's 15) of
  the map points the query matches at its ground-truth pose on the whole map (``guided.guided_score``'s
  matching: predicted visible, a query keypoint within 4 px with ``C_f`` ≥ 0.8);
* the rank of the first true-place image in the full appearance ranking (1-based; ``retrieval_k`` 10 retrieves
  ranks 1–10), how many of the top k are true-place images;
* the places among the top k: covisibility groups (``verification.group_images``), each with its images'
  mean camera-centre distance from the ground truth and whether it holds a true-place image;
* for a refused query, whether any hypothesis the verifier weighs lies at the true place (≤ 0.25 m, 5°);
* for a refused query, what the default verification decides when the first true-place images by rank are
  matched *in addition* (``oracle``: candidates = top k + those images): the ceiling of any retrieval change
  that brings more of the true place in; and when a hypothesis *at the true pose* is weighed too
  (``oracle_true_hypothesis``: the prior-guided source of ``prior_hypothesis`` given the ground truth as its
  prediction, σ 5 cm / 2°): the ceiling of any change of the hypotheses under the same acceptance rules.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from .bench_verification import VARIANTS, _build_map, explain
from .common import load_average, peak_rss_mb

log = logging.getLogger(__name__)


def true_place_images(loc, feats, camera, gt, min_shared: int) -> tuple[np.ndarray, int]:
    """(map image indices observing ≥ ``min_shared`` of the points matched at ``gt``, most first; matched count)."""
    from semcond_core.keypoint_grid import KeypointGrid

    points = loc.map_points()
    cfg = loc.config.verification.guided
    rows, uv = points.predicted_visible(gt, camera, cfg)
    a, b = KeypointGrid(np.asarray(feats.keypoints, np.float64), cfg.radius_px).pairs_unordered(uv)
    if not len(a):
        return np.zeros(0, np.int64), 0
    ok = points.similarity(rows[a], feats, b) >= cfg.min_similarity
    matched = set(points.ids[np.unique(rows[a[ok]])].tolist())
    counts = []
    for i in range(len(loc.bundle)):
        pids = loc.bundle.point3D_ids(i)
        counts.append(len(matched.intersection(pids[pids >= 0].tolist())))
    counts = np.asarray(counts)
    order = np.argsort(-counts, kind="stable")
    return order[counts[order] >= min_shared].astype(np.int64), len(matched)


def query_record(loc, feats, camera, gt, name: str, reason: str, min_shared: int, oracle_images: int) -> dict:
    from semcond_core.prior_hypothesis import Prediction, PriorHypothesisSource
    from semcond_core.retrieval import similarity
    from semcond_core.verification import group_images, pose_distance

    k = loc.config.retrieval_k
    sim = similarity(feats.global_descriptor, loc.bundle.global_descriptors).astype(np.float64)
    ranking = np.argsort(-sim, kind="stable")
    rank_of = np.empty(len(ranking), np.int64)
    rank_of[ranking] = np.arange(1, len(ranking) + 1)
    true_imgs, n_matched = true_place_images(loc, feats, camera, gt, min_shared)
    true_set = set(true_imgs.tolist())
    top = ranking[:k]
    centres = loc.bundle.centers
    groups = group_images(top.tolist(), loc._shared_points, loc.config.verification.min_group_shared)
    places = []
    for g in sorted(groups, key=lambda g: min(rank_of[i] for i in g)):
        d = float(np.mean(np.linalg.norm(centres[g] - gt.center[None], axis=1)))
        places.append({"images": [loc.bundle.names[i] for i in g], "best_rank": int(min(rank_of[i] for i in g)),
                       "mean_centre_distance": round(d, 3), "true_place": bool(true_set.intersection(g))})
    first = int(min(rank_of[i] for i in true_imgs)) if len(true_imgs) else None
    rec = {"name": name, "refused": bool(reason), "reason": reason[:200], "gt_matched_points": n_matched,
           "true_images": len(true_imgs), "first_true_rank": first,
           "true_in_top_k": int(sum(i in true_set for i in top)), "top_k_places": len(groups),
           "top_k_true_places": sum(p["true_place"] for p in places), "places": places}
    if reason:
        weighed = [h for h in explain(loc, feats, camera, gt) if h["source"] != "ground truth"]
        rec["hypothesis_at_true_place"] = any(h["error_m"] <= 0.25 and h["error_deg"] <= 5.0 for h in weighed)
        rec["hypotheses_error_m"] = [h["error_m"] for h in weighed]
        add = [int(i) for i in sorted(true_imgs, key=lambda i: rank_of[i]) if int(i) not in set(top.tolist())]
        add = add[:oracle_images]
        if add and len(true_imgs):
            t0 = time.perf_counter()
            res = loc._attempt(feats, camera, np.asarray(top.tolist() + add, np.int64), {"retrieval": 0.0, "matching": 0.0, "pnp": 0.0}, t0)
            err = pose_distance(res.pose, gt) if res.success else None
            rec["oracle"] = {"added": [loc.bundle.names[i] for i in add], "added_ranks": [int(rank_of[i]) for i in add],
                             "localized": res.success, "reason": res.reason[:300],
                             "error_m": None if err is None else round(err[0], 4),
                             "error_deg": None if err is None else round(err[1], 2)}
        pred = Prediction(gt, 0.05, 2.0)
        source = PriorHypothesisSource(loc)
        res = loc.localize_features(feats, camera, prior_source=lambda f, c: source.matches(pred, f, c))
        err = pose_distance(res.pose, gt) if res.success else None
        rec["oracle_true_hypothesis"] = {"localized": res.success, "reason": res.reason[:300],
                                         "error_m": None if err is None else round(err[0], 4)}
    return rec


def run_scene(name: str, spec: str, work: Path, method: str, max_keypoints: int, min_shared: int,
              oracle_images: int, variant: str = "no-distinct-pass") -> dict:
    from semcond_core.datasets import load_dataset
    from semcond_core.localization import Localizer, LocalizerConfig

    dataset, map_frames, query_frames, *other = spec.split("@")
    query_dataset = other[0] if other else dataset
    slug = "".join(c if c.isalnum() else "_" for c in f"{dataset}@{map_frames}")[-60:]
    map_dir = work / f"{slug}-{method}-{max_keypoints}"
    _build_map(dataset, map_frames, map_dir, method, max_keypoints)
    loc = Localizer.from_map(map_dir, LocalizerConfig(verification=VARIANTS[variant]))
    queries = load_dataset(query_dataset, query_frames).images
    recs = []
    for im in queries:
        feats = loc.extract(im.load_image())
        res = loc.localize_features(feats, im.camera)
        recs.append(query_record(loc, feats, im.camera, im.cam_from_world, im.name, res.reason, min_shared,
                                 oracle_images))
    refused = [r for r in recs if r["refused"]]
    miss = [r for r in refused if not r["true_in_top_k"]]
    summary = {"queries": len(recs), "refused": len(refused),
               "refused_true_place_not_retrieved": [r["name"] for r in miss],
               "refused_first_true_rank": {r["name"]: r["first_true_rank"] for r in refused},
               "localized_true_place_not_retrieved": [r["name"] for r in recs if not r["refused"] and
                                                      not r["true_in_top_k"]],
               "top_k_places_median": float(np.median([r["top_k_places"] for r in recs])) if recs else 0.0,
               "oracle_localized": {r["name"]: [r["oracle"]["localized"], r["oracle"]["error_m"]]
                                    for r in refused if "oracle" in r},
               "oracle_true_hypothesis_localized": {r["name"]: [r["oracle_true_hypothesis"]["localized"],
                                                                r["oracle_true_hypothesis"]["error_m"]]
                                                    for r in refused if r["oracle_true_hypothesis"]["localized"]},
               "refused_without_hypothesis_at_true_place": [r["name"] for r in refused
                                                            if not r["hypothesis_at_true_place"]],
               "refused_true_place_at_rank_1_or_2": sum(r["first_true_rank"] is not None and r["first_true_rank"] <= 2
                                                        for r in refused)}
    log.info("%s: %s", name, summary)
    return {"dataset": dataset, "map_frames": map_frames, "query_frames": query_frames, "variant": variant,
            "summary": summary,
            "queries": recs}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", action="append", required=True, help="NAME=DATASET@MAP_FRAMES@QUERY_FRAMES")
    p.add_argument("--work", default="out/bench_verification")
    p.add_argument("--method", default="conditioned")
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--min-shared", type=int, default=15)
    p.add_argument("--oracle-images", type=int, default=3, help="true-place images added in the oracle run")
    p.add_argument("--variant", default="no-distinct-pass", choices=sorted(VARIANTS),
                   help="the verification whose refusals are examined (bench_verification's variants; "
                        "no-distinct-pass = the default before the distinct-points second pass)")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out = {"load_average_start": load_average(), "scenes": {}}
    for sc in args.scene:
        name, spec = sc.split("=", 1)
        out["scenes"][name] = run_scene(name, spec, Path(args.work), args.method, args.max_keypoints,
                                        args.min_shared, args.oracle_images, args.variant)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    out["load_average_end"] = load_average()
    out["peak_rss_mb"] = peak_rss_mb()
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
