"""Statue-of-liberty (135 internet photos) built from images alone under several configurations, scored against
the ground truth (issue #16, session 10).

``python -m benchmarks.bench_sfm_statue --json OUT --work DIR [--features FEATURES_H5] [--configs a,b]``

Each configuration picks the frames (``every=K``), the pairs (``all`` / ``retrieval=K``) and
:class:`~semcond_core.mapping.MapBuildConfig` overrides (mapper options, pair acceptance). Configurations with the
same frames and pairs share one work folder, so the pair matching + verification cached in its ``pairs.h5`` is
done once and later configurations redo only the database and SfM; ``--features`` seeds every folder with one
``features.h5`` (the same method) so nothing is extracted twice. Per configuration: the accuracy of
:func:`benchmarks.bench_sfm_accuracy.sfm_accuracy`, the view-graph check, and the per-pair evidence against the
ground-truth labels (:mod:`benchmarks.sfm_pair_stats`).

``--variants CONFIG:v1,v2`` instead re-runs only SfM on the database that configuration built, one thing changed
(:func:`variant_specs`: the GT-false pairs dropped — an oracle of perfect pair acceptance —, acceptance rules,
COLMAP options, cameras), and adds them to the JSON under ``variants``.
"""
from __future__ import annotations

import argparse
import logging
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from benchmarks.bench_sfm import shared_data
from benchmarks.bench_sfm_accuracy import MAX_KEYPOINTS, Scene, scene_dataset, sfm_accuracy, view_graph_filter_score
from benchmarks.common import load_average, machine_info, measure_peak_rss, script_setup, write_json
from benchmarks.sfm_pair_stats import pair_stats, summarize

log = logging.getLogger(__name__)

SPEC = "colmap:scenes/statue-of-liberty"


@dataclass(frozen=True)
class Config:
    name: str
    frames: str
    pairs: str
    overrides: dict = field(default_factory=dict)   # MapBuildConfig fields


CONFIGS: tuple[Config, ...] = (
    Config("every6_all", "every=6", "all"),
    Config("every3_retrieval10", "every=3", "retrieval=10"),
    Config("every2_retrieval15", "every=2", "retrieval=15"),
    Config("all_retrieval10", "all", "retrieval=10"),
)


def run_config(cfg: Config, root: Path, work: Path, features: Path | None) -> dict:
    import pycolmap

    from semcond_core.camera_priors import withhold_calibration
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    scene = Scene("statue-of-liberty", SPEC, cfg.frames, cfg.pairs)
    gt = scene_dataset(scene, root)
    ds = withhold_calibration(gt)
    settings = MethodSettings(name="conditioned", max_keypoints=MAX_KEYPOINTS, reasoning=False)
    method = settings.build(device="cpu")
    out = work / f"{cfg.frames.replace('=', '')}_{cfg.pairs.replace('=', '')}"
    out.mkdir(parents=True, exist_ok=True)
    if features is not None and not (out / "features.h5").exists():
        shutil.copyfile(features, out / "features.h5")
    build_cfg = replace(MapBuildConfig(settings=settings, pairs=cfg.pairs, progress=False), **cfg.overrides)
    holder: dict = {}
    t0 = time.perf_counter()
    mem = measure_peak_rss(lambda: holder.update(report=build_map(ds, out, method, build_cfg)))
    wall = time.perf_counter() - t0
    report = holder["report"]
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    acc = sfm_accuracy(rec, gt).to_dict()
    stats = pair_stats(out, gt)
    labels = {tuple(s["pair"]): s["real"] for s in stats}
    res = {"config": cfg.name, "frames": cfg.frames, "pairs": cfg.pairs,
           "overrides": {k: (v if isinstance(v, (int, float, str, bool, dict)) else repr(v))
                         for k, v in cfg.overrides.items()},
           "images": len(gt.images), "accuracy": acc, "build_s": round(wall, 1), "timings_s": report.timings_s,
           "num_pairs": report.num_pairs, "num_verified_pairs": report.num_verified_pairs,
           "num_pairs_cached": report.num_pairs_cached, "cameras": list(report.cameras),
           "consistency": report.consistency,
           "view_graph_vs_gt": view_graph_filter_score(labels, report.consistency),
           "pair_summary": summarize(stats), "pair_stats": stats, "load_avg": load_average(), **mem}
    log.info("%s: %d/%d registered, centre %.1f %% / %.1f %% of radius, rotation %.1f deg, focal %.1f %%; "
             "%d verified pairs (%d GT-false); view graph %s (%.0f s)", cfg.name, acc["num_registered"],
             acc["num_images"], 100 * acc["centre_error_median_frac"], 100 * acc["centre_error_max_frac"],
             acc["rotation_error_median_deg"], 100 * acc["focal_error_median"], len(stats),
             res["pair_summary"]["false"], (report.consistency or {}).get("contradicted_fraction"), wall)
    return res


def sfm_variant(map_dir: Path, gt, name: str, drop: set = frozenset(), sfm_options: tuple = (),
                edit_cameras: str | None = None, consistency: bool = True, gt_focal: float = 0.0) -> dict:
    """SfM again on a copy of a built map's database: ``drop`` (pairs of image names) removed, COLMAP options
    ``sfm_options`` (:attr:`~semcond_core.mapping.MapBuildConfig.sfm_options`), cameras edited like
    :func:`benchmarks.bench_sfm_diagnosis._edit_cameras` (``per_image``), the view-graph check as in a build."""
    import numpy as np
    import pycolmap

    from benchmarks.bench_sfm_diagnosis import _edit_cameras
    from semcond_core.mapping import MapBuildConfig, _check_view_graph, _incremental_sfm, sfm_pipeline_options

    work = map_dir / f"variant_{name}"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir()
    db_path = work / "database.db"
    shutil.copyfile(map_dir / "database.db", db_path)
    db = pycolmap.Database.open(str(db_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for a, b in drop:
            db.delete_two_view_geometry(ids[a], ids[b])
        n_img = len(ids)
        kps = [db.read_keypoints(k + 1)[:, :2] - 0.5 for k in range(n_img)]
        pair_ids, tvgs = db.read_two_view_geometries()
        verified = {}
        for pid, tvg in zip(pair_ids, tvgs):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            verified[(min(a, b) - 1, max(a, b) - 1)] = tvg
    finally:
        db.close()
    if edit_cameras:
        _edit_cameras(db_path, edit_cameras, gt_focal)
    config = MapBuildConfig(sfm_options=tuple(sfm_options))
    opts = sfm_pipeline_options(config, True, False)
    t0 = time.perf_counter()
    rec = _incremental_sfm(db_path, str(work), work / "models", opts)
    vg = None
    if rec is not None and consistency:
        vg = _check_view_graph(rec, kps, verified, db_path, str(work), work / "models", opts, config.consistency)
        rec = vg.reconstruction
    wall = time.perf_counter() - t0
    res = {"variant": name, "dropped_pairs": len(drop), "sfm_options": [list(o) for o in sfm_options],
           "cameras": edit_cameras or "shared", "verified_pairs": len(verified), "sfm_s": round(wall, 1),
           "load_avg": load_average()}
    if rec is None:
        return {**res, "error": "no reconstruction"}
    res["accuracy"] = sfm_accuracy(rec, gt).to_dict()
    from benchmarks.bench_sfm_diagnosis import per_image_errors

    res["per_image"] = per_image_errors(rec, gt)
    if vg is not None:
        res["consistency"] = {"first": vg.first.contradicted_fraction, "final": vg.final.contradicted_fraction,
                              "checked": vg.first.num_checked, "dropped": len(vg.dropped), "rounds": vg.rounds}
    a = res["accuracy"]
    log.info("  variant %s: %d/%d registered, centre %.1f %% / %.1f %%, rotation %.1f deg, focal %.1f %%; view graph %s",
             name, a["num_registered"], a["num_images"], 100 * a["centre_error_median_frac"],
             100 * a["centre_error_max_frac"], a["rotation_error_median_deg"], 100 * a["focal_error_median"],
             res.get("consistency"))
    shutil.rmtree(work, ignore_errors=True)
    return res


_FOCAL_FIXED = (("ba_refine_focal_length", False), ("ba_refine_extra_params", False),
                ("mapper.abs_pose_refine_focal_length", False), ("mapper.abs_pose_refine_extra_params", False))


def variant_specs(stats: list[dict], gt_focal: float) -> dict[str, dict]:
    """The SfM variants (keyword arguments of :func:`sfm_variant`) on one built database, from its pair evidence:
    the build again (run-to-run spread), the GT-false pairs dropped (an oracle: what perfect pair acceptance would
    give), acceptance rules the verification does not apply (inlier ratio, coverage), COLMAP's registration defaults,
    one camera per image, a stricter initial pair, and the oracle with the GT focal length (``gt_focal``) fixed or
    per-image cameras."""
    false = {tuple(x["pair"]) for x in stats if not x["real"]}
    return {
        "as_built": {},
        "oracle_gt_false_dropped": {"drop": false},
        "colmap_abs_pose_defaults": {"sfm_options": (("mapper.abs_pose_min_num_inliers", 30),
                                                     ("mapper.abs_pose_min_inlier_ratio", 0.25))},
        "ratio_ge_0.4": {"drop": {tuple(x["pair"]) for x in stats if x["inlier_ratio"] < 0.4}},
        "ratio_ge_0.5": {"drop": {tuple(x["pair"]) for x in stats if x["inlier_ratio"] < 0.5}},
        "coverage_ge_0.2": {"drop": {tuple(x["pair"]) for x in stats if x["coverage"] < 0.2}},
        "per_image_cameras": {"edit_cameras": "per_image"},
        "init_min_inliers_200": {"sfm_options": (("mapper.init_min_num_inliers", 200),)},
        "oracle_gt_focal_fixed": {"drop": false, "edit_cameras": "gt_focal_fixed", "gt_focal": gt_focal,
                                  "sfm_options": _FOCAL_FIXED},
        "oracle_per_image": {"drop": false, "edit_cameras": "per_image"},
    }


def run_variants(map_dir: Path, frames: str, names: list[str], root: Path) -> dict:
    """:func:`sfm_variant` ``names`` on the database of ``map_dir`` (built for ``frames``)."""
    from benchmarks.bench_sfm_diagnosis import dataset_mean_focal

    gt = scene_dataset(Scene("statue-of-liberty", SPEC, frames), root)
    stats = pair_stats(map_dir, gt)
    false = {tuple(x["pair"]) for x in stats if not x["real"]}
    specs = variant_specs(stats, dataset_mean_focal(gt))
    out = {}
    for name in names:
        r = sfm_variant(map_dir, gt, name, **specs[name])
        r["dropped_gt_false"] = len(set(specs[name].get("drop", set())) & false)
        out[name] = r
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--work", required=True)
    ap.add_argument("--features", default=None, help="features.h5 of all 135 images (same method) to seed from")
    ap.add_argument("--configs", default=None, help="comma-separated names (default: all)")
    ap.add_argument("--variants", default=None,
                    help="CONFIG:v1,v2,... SfM variants on that configuration's built database instead of building")
    args = ap.parse_args(argv)
    script_setup()
    if args.variants:
        import json

        name, _, names = args.variants.partition(":")
        cfg = next(c for c in CONFIGS if c.name == name)
        map_dir = Path(args.work) / f"{cfg.frames.replace('=', '')}_{cfg.pairs.replace('=', '')}"
        path = Path(args.json)
        data = json.loads(path.read_text()) if path.is_file() else {"results": []}
        variants = data.setdefault("variants", {}).setdefault(cfg.name, {})
        for v in names.split(","):
            variants.update(run_variants(map_dir, cfg.frames, [v], shared_data()))
            write_json(path, data)
        return 0
    wanted = args.configs.split(",") if args.configs else None
    todo = [c for c in CONFIGS if wanted is None or c.name in wanted]
    path = Path(args.json)
    results = []
    if path.is_file():   # keep what an earlier invocation measured (other configurations)
        import json

        results = [r for r in json.loads(path.read_text()).get("results", []) if r["config"] not in
                   {c.name for c in todo}]
    for cfg in todo:
        try:
            results.append(run_config(cfg, shared_data(), Path(args.work),
                                      Path(args.features) if args.features else None))
        except Exception as err:  # a failed configuration is a result too
            log.warning("%s failed: %s", cfg.name, err)
            results.append({"config": cfg.name, "frames": cfg.frames, "pairs": cfg.pairs, "error": str(err),
                            "load_avg": load_average()})
        write_json(path, {"benchmark": "sfm-accuracy statue-of-liberty configurations (session 10)",
                          "dataset": SPEC, "method": "conditioned, no reasoning", "max_keypoints": MAX_KEYPOINTS,
                          "results": results, "machine": machine_info()})
    return 0



if __name__ == "__main__":
    raise SystemExit(main())
