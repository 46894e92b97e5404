"""Position bias of the descriptors (issue #13): do unrelated images match at the same pixels?

``semcond bench position-bias --json OUT [--max-keypoints N]`` measures, for base XFeat-MNN and the
conditioned method (weight-free), each with the CNNs' original zero padding and with reflection
padding (:mod:`semcond_core.padding`):

* **noise pairs** — two independent random images (white noise and smooth noise): nothing in them
  corresponds, so the mutual nearest neighbours should be spread like random pairs (median
  displacement ~250 px at 640×480, 2.6 % within 50 px). Reported: matches, the fraction at identical
  pixels (< 2 px apart), within 50 px, the median displacement, and how many pairs survive the map
  builder's default two-view verification for uncalibrated images (:func:`semcond_core.mapping.verify_pair`:
  COLMAP two-view geometry, 4 px, guessed shared focal length, ≥ 15 inliers and ≥ 30 % of the matches) —
  it should be none — and, for reference, the calibrated-camera variant (≥ 10 %), which even uniformly
  random matches pass now and then (an F matrix fits 7–12 % of random pairs at 4 px);
* **shifted crops** — two crops of one real photo (``../shared/data/photos``), the second shifted by
  (dx, dy): a correct match sits at the true shift, a position-biased one at identical pixels.
  Reported: matches, at the true shift (< 2 px), at identical pixels, and true / (true + identical);
* **dev pairs** — all 55 pairs of Strecha fountain-P11 (every image extracted once): precision
  (epipolar), correct matches and relative-pose AUC@5/10/20 at 1 px, so the fix is also measured
  where it must not cost accuracy.
"""
from __future__ import annotations

import argparse
import itertools
import logging
import math
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from benchmarks.common import machine_info, set_threads, write_json

log = logging.getLogger(__name__)

IDENTICAL_PX = 2.0
NEAR_PX = 50.0
SHIFTS = ((37, 23), (-29, 41), (53, -17), (-45, -31), (61, 11), (13, -57))
VARIANTS = (("xfeat-mnn", "zeros"), ("xfeat-mnn", "reflect"), ("conditioned", "zeros"), ("conditioned", "reflect"))


def noise_pair(rng: np.random.Generator, kind: str, size: tuple[int, int] = (640, 480)) -> tuple[np.ndarray, np.ndarray]:
    """Two independent BGR noise images: ``white`` (per pixel) or ``smooth`` (8× bicubic-upsampled)."""
    import cv2

    W, H = size
    if kind == "white":
        return tuple(rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(2))  # type: ignore[return-value]
    if kind == "smooth":
        return tuple(cv2.resize(rng.integers(0, 256, (H // 8, W // 8, 3), dtype=np.uint8), (W, H),
                                interpolation=cv2.INTER_CUBIC) for _ in range(2))  # type: ignore[return-value]
    raise ValueError(f"unknown noise kind {kind!r}")


def shifted_crops(image: np.ndarray, shift: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Two equal-size crops of ``image``; scene point x in the first is at x − shift in the second."""
    dx, dy = shift
    H, W = image.shape[:2]
    h, w = H - abs(dy), W - abs(dx)
    x0, y0 = max(0, -dx), max(0, -dy)
    a = image[y0:y0 + h, x0:x0 + w]
    b = image[y0 + dy:y0 + dy + h, x0 + dx:x0 + dx + w]
    return np.ascontiguousarray(a), np.ascontiguousarray(b)


def build_variant(name: str, padding: str, max_keypoints: int, device: str = "cpu"):
    """``xfeat-mnn`` or the weight-free ``conditioned`` method with the given CNN border padding."""
    from semcond_core.methods import build_method

    if name == "conditioned":
        method = build_method("conditioned", max_keypoints=max_keypoints, reasoning=False, device=device)
        if method.extractor.extractor.padding != padding or method.extractor.backbone.padding != padding:
            from semcond_core.conditioned import ConditionedConfig, ConditionedExtractor

            cfg = method.extractor.config
            method.extractor = ConditionedExtractor(ConditionedConfig(   # the default's options, other padding
                extractor=cfg.extractor, extractor_options=cfg.extractor_options, semantic=cfg.semantic,
                semantic_options=cfg.semantic_options, reasoning=False, device=device, border_padding=padding))
        return method
    method = build_method(name, max_keypoints=max_keypoints, device=device)
    from semcond_core.padding import set_border_padding

    set_border_padding(method.extractor.net, padding)  # the base extractor, for the comparison only
    return method


def match_points(method: Any, a: np.ndarray, b: np.ndarray):
    """(features a, features b, matches) of one pair."""
    fa, fb = method.extract(a), method.extract(b)
    return fa, fb, method.match(fa, fb)


def noise_stats(method: Any, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> dict:
    from semcond_core.mapping import MapBuildConfig, verify_pair
    from semcond_core.types import Camera

    config = MapBuildConfig()
    disp, survived, survived_cal, identical = [], 0, 0, 0
    for a, b in pairs:
        fa, fb, m = match_points(method, a, b)
        d = np.linalg.norm(fa.keypoints[m.idx0] - fb.keypoints[m.idx1], axis=1)
        disp.append(d)
        identical += int((d < IDENTICAL_PX).sum())
        H, W = a.shape[:2]
        f = 1.2 * max(W, H)  # the map builder's guess for an uncalibrated image
        cam = Camera.from_K(np.array([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]]), W, H)
        # what `map build` does for images without calibration (the noise has none): a guessed focal
        # length, one shared camera, sfm_min_inlier_ratio; and, for reference, as if calibrated
        survived += verify_pair(m, fa.keypoints, fb.keypoints, cam, cam, None, None, False, config,
                                focal_priors=(False, False), camera_ids=(1, 1),
                                min_inlier_ratio=config.sfm_min_inlier_ratio) is not None
        survived_cal += verify_pair(m, fa.keypoints, fb.keypoints, cam, cam, None, None, False, config) is not None
    d = np.concatenate(disp) if disp else np.zeros(0)
    return {"pairs": len(pairs), "matches_mean": float(len(d) / max(1, len(pairs))),
            "identical_fraction": float((d < IDENTICAL_PX).mean()) if len(d) else 0.0,
            "identical_count": identical,
            "within_50px_fraction": float((d < NEAR_PX).mean()) if len(d) else 0.0,
            "median_displacement_px": float(np.median(d)) if len(d) else math.nan,
            "pairs_surviving_verification": int(survived),
            "pairs_surviving_calibrated_verification": int(survived_cal)}


def shift_stats(method: Any, crops: Sequence[tuple[np.ndarray, np.ndarray, tuple[int, int]]]) -> dict:
    n = true = same = 0
    for a, b, (dx, dy) in crops:
        fa, fb, m = match_points(method, a, b)
        pa, pb = fa.keypoints[m.idx0], fb.keypoints[m.idx1]
        true += int((np.linalg.norm(pb - (pa - np.array([dx, dy])), axis=1) < IDENTICAL_PX).sum())
        same += int((np.linalg.norm(pb - pa, axis=1) < IDENTICAL_PX).sum())
        n += len(pa)
    return {"crops": len(crops), "matches": n, "at_true_shift": true, "at_identical_pixels": same,
            "true_shift_fraction_of_matches": true / n if n else 0.0,
            "true_vs_identical": true / (true + same) if true + same else 1.0}


def fountain_stats(method: Any, scene: str) -> dict:
    """Precision / correct matches / AUC@5/10/20 at 1 px over every pair of a posed scene."""
    from semcond_core.datasets import load_dataset
    from semcond_core.pairs import (EPIPOLAR_THRESHOLD, epipolar_sq_error, estimate_relative_pose,
                                    normalize_keypoints, relative_pose_error)

    ds = load_dataset(scene, "all")
    feats = [method.extract(im.load_image()) for im in ds.images]
    prec, corr, errs = [], [], []
    for i, j in itertools.combinations(range(len(ds.images)), 2):
        a, b = ds.images[i], ds.images[j]
        T = (b.cam_from_world @ a.cam_from_world.inverse()).matrix
        m = method.match(feats[i], feats[j])
        k0 = feats[i].keypoints[m.idx0].astype(np.float64)
        k1 = feats[j].keypoints[m.idx1].astype(np.float64)
        ok = epipolar_sq_error(normalize_keypoints(k0, a.camera.K), normalize_keypoints(k1, b.camera.K), T) \
            < EPIPOLAR_THRESHOLD
        prec.append(float(ok.mean()) if len(ok) else 0.0)
        corr.append(int(ok.sum()))
        est = estimate_relative_pose(k0, k1, a.camera.K, b.camera.K, 1.0, (a.camera.width, a.camera.height),
                                     (b.camera.width, b.camera.height))
        errs.append(math.inf if est is None else max(relative_pose_error(est[0], est[1], T[:3, :3], T[:3, 3])))
    e = np.asarray(errs)
    auc = [float(np.mean(np.clip(1 - e / t, 0, 1)) * 100) for t in (5, 10, 20)]
    return {"scene": scene, "pairs": len(errs), "precision": float(np.mean(prec)), "correct_mean": float(np.mean(corr)),
            "auc_1px": [round(x, 2) for x in auc]}


def photo_paths(root: Path, count: int) -> list[Path]:
    photos = sorted(root.glob("*/*.jpg"))
    step = max(1, len(photos) // max(1, count))
    return photos[::step][:count]


def run_benchmark(max_keypoints: int = 1024, noise_pairs: int = 3, photos: Sequence[Path] = (),
                  scene: str | None = None, variants: Sequence[tuple[str, str]] = VARIANTS,
                  seed: int = 0) -> dict:
    import cv2

    rng = np.random.default_rng(seed)
    noise = [noise_pair(rng, kind) for kind in ("white", "smooth") for _ in range(noise_pairs)]
    crops = []
    for k, p in enumerate(photos):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is not None:
            crops.append((*shifted_crops(img, SHIFTS[k % len(SHIFTS)]), SHIFTS[k % len(SHIFTS)]))
    rows = []
    for name, padding in variants:
        t0 = time.perf_counter()
        method = build_variant(name, padding, max_keypoints)
        row: dict[str, Any] = {"method": name, "padding": padding, "noise": noise_stats(method, noise)}
        if crops:
            row["shifted_crops"] = shift_stats(method, crops)
        if scene:
            row["dev_pairs"] = fountain_stats(method, scene)
        row["seconds"] = time.perf_counter() - t0
        log.info("%s/%s: %s", name, padding, row)
        rows.append(row)
    return {"benchmark": "position_bias", "max_keypoints": max_keypoints, "identical_px": IDENTICAL_PX,
            "rows": rows, "machine": machine_info()}


def format_table(result: dict) -> str:
    lines = ["| method | padding | noise: identical px | within 50 px | median disp. px | pairs surviving verification (calibrated) "
             "| crops: at true shift | at identical px | true/(true+identical) | fountain precision | correct | AUC@5/10/20 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        n, c, d = r["noise"], r.get("shifted_crops", {}), r.get("dev_pairs", {})
        lines.append(f"| {r['method']} | {r['padding']} | {n['identical_fraction']:.3f} | {n['within_50px_fraction']:.3f} "
                     f"| {n['median_displacement_px']:.0f} | {n['pairs_surviving_verification']}/{n['pairs']} "
                     f"({n['pairs_surviving_calibrated_verification']}) "
                     f"| {c.get('true_shift_fraction_of_matches', float('nan')):.3f} | {c.get('at_identical_pixels', '-')} "
                     f"| {c.get('true_vs_identical', float('nan')):.3f} | {d.get('precision', float('nan')):.3f} "
                     f"| {d.get('correct_mean', float('nan')):.0f} | {' / '.join(f'{x:.1f}' for x in d.get('auc_1px', []))} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import sys

    set_threads(2)
    shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    photos = photo_paths(shared / "photos", 12) if (shared / "photos").is_dir() else []
    scene = f"strecha:{shared / 'strecha' / 'fountain-P11'}" if (shared / "strecha" / "fountain-P11").is_dir() else None
    result = run_benchmark(max_keypoints=int(args.max_keypoints or 1024), photos=photos, scene=scene)
    sys.stdout.write(format_table(result) + "\n")
    write_json(args.json, result)
    return 0
