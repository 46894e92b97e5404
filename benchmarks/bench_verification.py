"""Verification stages, measured: wrong poses, localized fraction, accuracy, NEES and latency per stage.

``python -m benchmarks.bench_verification --scene NAME=MAP_DATASET@MAP_FRAMES@QUERY_FRAMES ... --json OUT``
builds each map once (``--work DIR``, reused; ``QUERY_FRAMES`` ``rest`` = the frames the map leaves out), extracts every query once, then localizes the cached
query features with each variant of :class:`~semcond_core.verification.VerificationConfig` in the same
run (round-robin per query, so machine load hits all variants alike). ``today`` is verification off —
the localizer before issue #11; ``support-only`` the verification before the whole-map scoring. Latency is the ``localize_features`` time (retrieval → matching →
PnP → verification) plus the shared extraction time, so ratios are end-to-end per query.

``--sequence`` adds the node's view (:class:`semcond_core.tracking.Tracker`, the code the node runs): the
queries localized in trajectory order (dataset order) with the last published pose as the tracking prior —
it narrows retrieval, picks the one prior-consistent place of an ambiguous query and gates — with stamps
``Δt`` apart, ``Δt`` the smallest at which the trajectory's fastest step (translation and rotation) stays
within ``--sequence-speed-fraction`` of the gate's ``max_speed_mps`` / ``max_angular_dps``. Sequence
variants: ``seq-default`` (as the node: choice by the prior, the prior-guided hypothesis source, a prediction
tolerance growing with the time since the last pose, ``max_prior_age_s`` 3 s), ``seq-source`` (the source with
the gate of before: fixed tolerance, 1 s), ``seq-choose-only`` (the node before issue #11c: no source, fixed
tolerance, 1 s), ``seq-no-disambiguation`` (gate only), ``seq-before`` (prior retrieval and gate).
``--merge-sequence`` writes only the sequence records into an existing ``--json`` file (the per-query variants
of an earlier run stay).
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from semcond_core.focal_check import FocalCheckConfig
from semcond_core.gating import GateConfig
from semcond_core.prior_hypothesis import PriorSourceConfig, helped
from semcond_core.verification import VerificationConfig

from .common import load_average, peak_rss_mb

log = logging.getLogger(__name__)

#: the session-8 passes off: the variants measured before them keep their meaning
BEFORE_S8 = {"distinct_pass": False, "expand_images": 0}

VARIANTS: dict[str, VerificationConfig] = {
    "today": VerificationConfig(enabled=False),
    "ratio0.9": VerificationConfig(**BEFORE_S8, hypotheses=False, max_ratio=0.9),
    "hypotheses": VerificationConfig(**BEFORE_S8, covariance_scale=1.0, whole_map=False),
    "hypotheses+ratio0.9": VerificationConfig(**BEFORE_S8, max_ratio=0.9, covariance_scale=1.0, whole_map=False),
    "hypotheses+sanity": VerificationConfig(**BEFORE_S8, min_spread=0.25, max_view_angle_deg=60.0,
                                            covariance_scale=1.0, whole_map=False),
    "margin1.3": VerificationConfig(**BEFORE_S8, min_margin=1.3, whole_map=False),
    "support-only": VerificationConfig(**BEFORE_S8, whole_map=False),   # the default before the whole-map scoring
    "per-image": VerificationConfig(**BEFORE_S8, min_group_shared=10 ** 9),  # one hypothesis per retrieved image
    "previous": VerificationConfig(**BEFORE_S8, min_rival_contradiction_rate=0.0, min_distinct=0),  # before #11b
    "rival-rate": VerificationConfig(**BEFORE_S8, min_distinct=0),      # … + the contradicted-rival margin rule
    "no-distinct-pass": VerificationConfig(**BEFORE_S8),               # … + the distinct-evidence rule (session 7)
    "no-expansion": VerificationConfig(expand_images=0),               # … + the distinct-points second pass
    "no-focal-check": VerificationConfig(focal=FocalCheckConfig(max_deviation=None)),  # the default of session 11
    "focal-exact-covariance": VerificationConfig(focal=FocalCheckConfig(prior_sigma=None)),  # session 12's default
    "no-parallax": VerificationConfig(min_parallax_deg=None),          # session 13's default
    "no-consistency-floor": VerificationConfig(consistency=None),      # session 14's default
    "default": VerificationConfig(),                                   # … + a retry with 5 covisible images more,
                                                                       # the camera-fit check (session 12), the focal
                                                                       # length's uncertainty in the covariance (13),
                                                                       # the inliers' parallax (14), the map's
                                                                       # consistency floor (15)
    "focal-prior0.01": VerificationConfig(focal=FocalCheckConfig(prior_sigma=0.01)),
    "focal-prior0.05": VerificationConfig(focal=FocalCheckConfig(prior_sigma=0.05)),
    "expand10": VerificationConfig(expand_images=10),
    "refined": VerificationConfig(**BEFORE_S8, refine_hypotheses=True),
    "extra10": VerificationConfig(**BEFORE_S8, extra_images=10),
    "refined+extra10": VerificationConfig(**BEFORE_S8, refine_hypotheses=True, extra_images=10),
}


#: name → (gate, prior retrieval, prior-guided hypotheses): ``seq-before`` is the node before the prior
#: disambiguated (it retrieved the map images near the prior)
SEQUENCE_VARIANTS: dict[str, tuple[GateConfig, bool, PriorSourceConfig | None]] = {
    "seq-before": (GateConfig(disambiguate=False), True, None),
    "seq-no-disambiguation": (GateConfig(disambiguate=False), False, None),
    "seq-choose-only": (GateConfig(max_prior_age_s=1.0, predict_accel_mps2=0.0, predict_accel_dps2=0.0), False, None),
    "seq-source": (GateConfig(max_prior_age_s=1.0, predict_accel_mps2=0.0, predict_accel_dps2=0.0), False,
                   PriorSourceConfig()),
    "seq-default": (GateConfig(), False, PriorSourceConfig()),
}


def sequence_dt(poses: list, gate: GateConfig, fraction: float) -> tuple[float, float, float]:
    """(Δt s, fastest speed m/s, fastest rotation deg/s): the smallest Δt at which every step between
    consecutive ``poses`` moves at most ``fraction`` of the gate's maximum speeds."""
    from semcond_core.verification import pose_distance

    steps = np.array([pose_distance(a, b) for a, b in zip(poses, poses[1:])]).reshape(-1, 2)
    if not len(steps):
        return 1.0, 0.0, 0.0
    dt = max(steps[:, 0].max() / (fraction * gate.max_speed_mps), steps[:, 1].max() / (fraction * gate.max_angular_dps),
             1e-3)
    return float(dt), float(steps[:, 0].max() / dt), float(steps[:, 1].max() / dt)


def run_sequence(loc, queries, feats: list, gate: GateConfig, fraction: float, prior_retrieval: bool = False,
                 source: PriorSourceConfig | None = None, dt: float | None = None) -> dict:
    """Localize ``queries`` in order as the node does (module doc); published poses scored like the rest.
    ``dt``: the frame interval (default: from the trajectory's fastest step, :func:`sequence_dt`)."""
    from semcond_core.evaluation import evaluate_localization
    from semcond_core.gating import PoseGate
    from semcond_core.tracking import Tracker
    from semcond_core.verification import pose_distance

    dt0, v, w = sequence_dt([im.cam_from_world for im in queries], gate, fraction)
    if dt is None:
        dt = dt0
    else:
        v, w = v * dt0 / dt, w * dt0 / dt
    tracker = Tracker(loc, PoseGate(gate), prior_retrieval=prior_retrieval, prior_hypotheses=source)
    est, cov, why, frames, ms, source_ms = {}, {}, {}, [], [], []
    for k, (im, f) in enumerate(zip(queries, feats)):
        t = time.perf_counter()
        tr = tracker.step(f, im.camera, k * dt)
        ms.append((time.perf_counter() - t) * 1e3)
        r = tr.result
        source_ms.append(float((r.timings_ms or {}).get("prior_source", 0.0)))
        err = pose_distance(r.pose, im.cam_from_world) if r.success else None
        frames.append({"name": im.name, "published": r.success, "gate": tr.gate_state,
                       "disambiguated": tr.disambiguated, "reason": r.reason[:300],
                       "prior_hypothesis": bool(r.success and helped(r.disambiguated)),
                       "error_m": None if err is None else round(err[0], 4),
                       "error_deg": None if err is None else round(err[1], 2), "prior_source_ms": round(source_ms[-1], 2)})
        if r.success:
            est[im.name], cov[im.name] = r.pose, r.covariance
        else:
            why[im.name] = r.reason
    j = evaluate_localization(est, {im.name: im.cam_from_world for im in queries}, cov, why).to_json()
    n = len(queries)
    ran = [m for m in source_ms if m > 0]
    return {"gate": asdict(gate), "prior_retrieval": prior_retrieval, "prior_hypotheses": asdict(source) if source else None,
            "prior_source_runs": len(ran), "prior_source_ms_median_when_run": float(np.median(ran)) if ran else 0.0,
            "prior_source_ms_mean_per_frame": float(np.mean(source_ms)) if source_ms else 0.0,
            "prior_hypothesis_published": sum(f["prior_hypothesis"] for f in frames),
            "dt_s": dt, "fastest_mps": v, "fastest_dps": w, "speed_fraction": fraction,
            "localized_fraction": j["localized_fraction"], "wrong_count": j["wrong_count"],
            "wrong_names": j["wrong_names"], "correct_fraction": j["localized_fraction"] - j["wrong_count"] / n,
            "held": sum(f["gate"] == "held" for f in frames),
            "disambiguated": sum(f["disambiguated"] for f in frames),
            "refused": sum(not f["published"] and f["gate"] != "held" for f in frames),
            "median_translation_m": j["median_translation_m"], "recall_5cm_5deg": j["recall"]["0.05m,5deg"],
            "nees_median": j["nees_median"], "within_3sigma_fraction": j["within_3sigma_fraction"],
            "localize_ms_median": float(np.median(ms)), "frames": frames}


def _build_map(dataset: str, frames: str, out: Path, method: str, max_keypoints: int) -> None:
    if (out / "map.yaml").is_file():
        return
    from semcond_core.cli import main
    args = ["map", "build", dataset, "--frames", frames, "--out", str(out), "--method", method,
            "--max-keypoints", str(max_keypoints)]
    if method == "conditioned":
        args.append("--no-reasoning")
    if main(args) != 0:
        raise RuntimeError(f"map build failed for {dataset}")


def explain(loc, feats, camera, gt) -> list[dict]:
    """Every pose hypothesis the verifier weighs for one query (as ``localize_features`` without a prior
    builds them), with its error against the ground truth, its support and its whole-map score: the
    evidence behind a refusal (is the true pose among them, and how far ahead is it?)."""
    from semcond_core.retrieval import retrieve
    from semcond_core.verification import Candidates, merge_best, pose_distance

    cand = retrieve(feats.global_descriptor, loc.bundle.global_descriptors, loc.config.retrieval_k)
    groups = loc.image_matches(feats, cand)
    q, p, _ = merge_best(groups)
    solve = lambda a, b, final: loc._solve_pose(a, b, camera, final)  # noqa: E731
    merged = solve(feats.keypoints[q].astype(np.float64), loc.bundle.points_xyz(p), True)
    if merged is None:
        return []
    cands = Candidates.of(groups, feats.keypoints, loc.bundle.points_xyz)
    hyps = loc.verifier.hypotheses(groups, cands, feats.keypoints, camera, loc.bundle.points_xyz, solve, merged[0],
                                   loc._shared_points)
    scorer = loc._guided_scorer(feats, camera)
    out = []
    for h in sorted(hyps, key=lambda h: -h.support):
        e_m, e_deg = pose_distance(h.pose, gt)
        g = scorer(h.pose)
        out.append({"source": h.source, "error_m": round(e_m, 4), "error_deg": round(e_deg, 2), "support": h.support,
                    "map_predicted": g.predicted, "map_matched": g.matched, "map_contradicted": g.contradicted,
                    "contradiction_rate": round(g.contradiction_rate, 4)})
    truth = scorer(gt)
    out.append({"source": "ground truth", "error_m": 0.0, "error_deg": 0.0, "support": cands.support(
        gt, camera, loc.config.verification.support_px)[0], "map_predicted": truth.predicted,
        "map_matched": truth.matched, "map_contradicted": truth.contradicted,
        "contradiction_rate": round(truth.contradiction_rate, 4)})
    return out


def query_images(dataset: str, map_frames: str, query_dataset: str, query_frames: str) -> tuple:
    """The queries of a scene spec: ``query_frames`` of ``query_dataset``, or with ``rest`` every frame of it that
    ``map_frames`` leaves out of the map (``every=3`` → ``rest``: the other two thirds), in dataset order."""
    from semcond_core.datasets import load_dataset

    if query_frames != "rest":
        return load_dataset(query_dataset, query_frames).images
    mapped = {im.name for im in load_dataset(dataset, map_frames).images} if query_dataset == dataset else set()
    return tuple(im for im in load_dataset(query_dataset, "all").images if im.name not in mapped)


def scene_map(spec: str, work: Path, method: str = "conditioned", max_keypoints: int = 1024):
    """The map of a scene spec (``MAP_DATASET@MAP_FRAMES@QUERY_FRAMES[@QUERY_DATASET]``), built once into ``work``:
    (a :class:`~semcond_core.localization.Localizer` on it, dataset, map frames, query frames, query dataset)."""
    from semcond_core.localization import Localizer, LocalizerConfig

    dataset, map_frames, query_frames, *other = spec.split("@")
    query_dataset = other[0] if other else dataset          # e.g. a camera track through the mapped room
    slug = "".join(c if c.isalnum() else "_" for c in f"{dataset}@{map_frames}")[-60:]
    map_dir = work / f"{slug}-{method}-{max_keypoints}"
    _build_map(dataset, map_frames, map_dir, method, max_keypoints)
    return Localizer.from_map(map_dir, LocalizerConfig()), dataset, map_frames, query_frames, query_dataset


def run_scene(name: str, spec: str, work: Path, method: str, max_keypoints: int,
              variants: dict[str, VerificationConfig],
              sequence: dict[str, tuple[GateConfig, bool, PriorSourceConfig | None]] | None = None,
              speed_fraction: float = 0.75) -> dict:
    from semcond_core.evaluation import evaluate_localization
    from semcond_core.localization import Localizer

    base, dataset, map_frames, query_frames, query_dataset = scene_map(spec, work, method, max_keypoints)
    locs = {k: Localizer(base.bundle, base.method, replace(base.config, verification=v)) for k, v in variants.items()}
    queries = query_images(dataset, map_frames, query_dataset, query_frames)
    gt = {im.name: im.cam_from_world for im in queries}
    est: dict[str, dict] = {k: {} for k in variants}
    cov: dict[str, dict] = {k: {} for k in variants}
    why: dict[str, dict] = {k: {} for k in variants}
    ms: dict[str, list] = {k: [] for k in variants}
    stage: dict[str, list] = {k: [] for k in variants}
    second: dict[str, list] = {k: [] for k in variants}     # the distinct-points pass's ms, on the frames it ran
    retry: dict[str, list] = {k: [] for k in variants}      # the covisible retry's ms, on the frames it ran
    t = time.perf_counter()     # the map's consistency floor, computed once (as the node's warm-up) before any query
    consistency = {**base.bundle.consistency().summary(), "seconds": time.perf_counter() - t}
    log.info("%s map consistency %s", name, consistency)
    extract_ms = []
    query_feats = []
    for im in queries:
        t = time.perf_counter()
        feats = base.extract(im.load_image())
        extract_ms.append((time.perf_counter() - t) * 1e3)
        query_feats.append(feats)
        for k, loc in locs.items():
            t = time.perf_counter()
            res = loc.localize_features(feats, im.camera)
            ms[k].append((time.perf_counter() - t) * 1e3)
            stage[k].append(res.timings_ms.get("verify", 0.0))
            second[k].append(res.timings_ms.get("distinct_pass"))
            retry[k].append(res.timings_ms.get("expanded"))
            if res.success:
                est[k][im.name] = res.pose
                cov[k][im.name] = res.covariance
            else:
                why[k][im.name] = res.reason
    out = {"dataset": dataset, "map_frames": map_frames, "query_frames": query_frames, "query_dataset": query_dataset,
           "method": method,
           "max_keypoints": max_keypoints, "queries": len(queries),
           "extract_ms_median": float(np.median(extract_ms)), "map_consistency": consistency, "variants": {}}
    e0 = float(np.median(extract_ms))
    base_total = float(np.median(np.asarray(ms["today"]) + np.asarray(extract_ms))) if "today" in ms else None
    for k in variants:
        m = evaluate_localization(est[k], gt, cov[k], why[k])
        j = m.to_json()
        total = float(np.median(np.asarray(ms[k]) + np.asarray(extract_ms)))
        nees_ok = [m.nees[n] for n, t, r in m.errors if n in m.nees and n not in m.wrong_names]
        out["variants"][k] = {
            "config": asdict(variants[k]),
            "localized_fraction": j["localized_fraction"], "wrong_fraction": j["wrong_fraction"],
            "wrong_count": j["wrong_count"], "wrong_names": j["wrong_names"],
            "median_translation_m": j["median_translation_m"], "median_rotation_deg": j["median_rotation_deg"],
            "recall_5cm_5deg": j["recall"]["0.05m,5deg"], "nees_median": j["nees_median"],
            "within_3sigma_fraction": j["within_3sigma_fraction"],
            "nees_correct_p50_p90": [float(np.percentile(nees_ok, q)) for q in (50, 90)] if nees_ok else None,
            "localize_ms_median": float(np.median(ms[k])), "verify_ms_median": float(np.median(stage[k])),
            "distinct_pass_runs": sum(x is not None for x in second[k]),
            "distinct_pass_ms_median_when_run": float(np.median([x for x in second[k] if x is not None]))
            if any(x is not None for x in second[k]) else 0.0,
            "localize_ms_when_distinct_pass_ran": float(np.median([m for m, x in zip(ms[k], second[k]) if x is not None]))
            if any(x is not None for x in second[k]) else 0.0,
            "retry_runs": sum(x is not None for x in retry[k]),
            "retry_ms_median_when_run": float(np.median([x for x in retry[k] if x is not None]))
            if any(x is not None for x in retry[k]) else 0.0,
            "total_ms_median": total, "latency_ratio_vs_today": total / base_total if base_total else None,
            "refusals": sorted({r.split(":")[0] for r in why[k].values()}),
            "failed": why[k],
            "errors": {n: [t, r] for n, t, r in m.errors if n in est[k]},   # published queries: (m, deg)
        }
        if k == "default":
            feats_of = dict(zip([im.name for im in queries], query_feats))
            cams = {im.name: im.camera for im in queries}
            out["variants"][k]["refusal_evidence"] = {
                n: explain(locs[k], feats_of[n], cams[n], gt[n]) for n in why[k] if why[k][n].startswith("ambiguous")}
            out["variants"][k]["correct_fraction"] = j["localized_fraction"] - j["wrong_count"] / len(queries)
        log.info("%s %-22s localized %.3f wrong %d within3σ %s median %.2f cm  total %.0f ms (extract %.0f)",
                 name, k, j["localized_fraction"], j["wrong_count"], j["within_3sigma_fraction"],
                 100 * (j["median_translation_m"] or np.inf), total, e0)
    seq_loc = Localizer(base.bundle, base.method, base.config)     # default verification, as the node
    for k, (gate, by_prior, source) in (sequence or {}).items():
        r = out.setdefault("sequence", {})[k] = run_sequence(seq_loc, queries, query_feats, gate, speed_fraction,
                                                             by_prior, source)
        log.info("%s %-22s dt %.3f s (≤ %.2f m/s, %.0f deg/s): correct %.3f wrong %d held %d refused %d "
                 "disambiguated %d", name, k, r["dt_s"], r["fastest_mps"], r["fastest_dps"], r["correct_fraction"],
                 r["wrong_count"], r["held"], r["refused"], r["disambiguated"])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", action="append", required=True,
                   help="NAME=DATASET@MAP_FRAMES@QUERY_FRAMES[@QUERY_DATASET] (queries from DATASET by default; "
                        "QUERY_FRAMES 'rest' = the frames MAP_FRAMES leaves out, e.g. every=3@rest)")
    p.add_argument("--work", default="out/bench_verification", help="map cache directory")
    p.add_argument("--method", default="conditioned")
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--json", required=True)
    p.add_argument("--sequence", action="store_true", help="also localize the queries in order as the node does")
    p.add_argument("--sequence-variants", default=",".join(SEQUENCE_VARIANTS))
    p.add_argument("--merge-sequence", action="store_true",
                   help="update the sequence records of the scenes in an existing --json file, keep the rest")
    p.add_argument("--sequence-speed-fraction", type=float, default=0.75,
                   help="the trajectory's fastest step moves this fraction of the gate's max speeds (sets Δt)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    variants = {k: VARIANTS[k] for k in args.variants.split(",")}
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    sequence = {k: SEQUENCE_VARIANTS[k] for k in args.sequence_variants.split(",")} if args.sequence else None
    out = Path(args.json) if not args.merge_sequence else Path(args.json).with_suffix(".partial.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"load_average_start": load_average(), "scenes": {}}
    for sc in args.scene:
        name, spec = sc.split("=", 1)
        result["scenes"][name] = run_scene(name, spec, work, args.method, args.max_keypoints, variants,
                                           sequence, args.sequence_speed_fraction)
        out.write_text(json.dumps(result, indent=1) + "\n")
    result["load_average_end"] = load_average()
    result["peak_rss_mb"] = peak_rss_mb()
    out.write_text(json.dumps(result, indent=1) + "\n")
    if args.merge_sequence:
        merge_sequence(Path(args.json), result)
        out.unlink()
    return 0


def merge_sequence(path: Path, result: dict) -> None:
    """Write ``result``'s sequence records into the scenes of the JSON file ``path`` (the rest stays), with the
    run's load averages under ``sequence_run``."""
    old = json.loads(path.read_text()) if path.is_file() else {"scenes": {}}
    for name, scene in result["scenes"].items():
        old["scenes"].setdefault(name, {k: v for k, v in scene.items() if k != "variants"})["sequence"] = \
            scene.get("sequence", {})
    old["sequence_run"] = {k: result.get(k) for k in ("load_average_start", "load_average_end", "peak_rss_mb")}
    path.write_text(json.dumps(old, indent=1) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
