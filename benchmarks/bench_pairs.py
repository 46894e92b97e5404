"""The proof for the reasoning checkpoint: relative pose on held-out real pairs (issue: "Proof").

``semcond bench pairs --json OUT`` builds SuperGlue/LoFTR-format pairs from Strecha fountain-P11 (the
scene kept fully out of training): every pair of its 11 images (55 pairs, frame gaps 1–10), reported as a
whole and in three baseline bands (narrow: gap 1–2, medium: 3–5, wide: 6–10), plus pairs from an unseen
synthetic scene, and evaluates, with the same pairs and the same LO-RANSAC protocol
(:func:`semcond_core.pairs.evaluate_pairs`):

* ``xfeat-mnn`` — the base extractor with plain MNN (the baseline to beat),
* ``conditioned`` — XFeat + EfficientNet-Lite0 + the packaged reasoning checkpoint: product MNN with the
  checkpoint's calibrated ``min_score`` (the default), and the same without a threshold,
* ablations of the same checkpoint: texture-only ``C_t``, semantic-only ``C_s`` (no threshold);
  and ``conditioned --no-reasoning`` (raw descriptors, product MNN),
* ``lighterglue`` (XFeat + LighterGlue) and ``sift``.

Each method extracts every image once (cached by image content), so ablations share extraction.
``auc_best`` is oracle-tuned over the RANSAC threshold sweep, as in the paper's protocol; ``auc_fixed``
is at 1 px. Ratios against ``xfeat-mnn`` are reported for precision, correct matches and AUC@10.
"""
from __future__ import annotations

import argparse
import hashlib
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import machine_info, set_threads, write_json
from semcond_core.errors import SemcondError

log = logging.getLogger(__name__)

BANDS = (("narrow, gap 1-2", 1, 2), ("medium, gap 3-5", 3, 5), ("wide, gap 6-10", 6, 10))
SYNTHETIC_SCENE = "synthetic:heldout-pairs"


class CachedExtract:
    """Wraps a method so that an image (by content) is extracted once; matching can be swapped."""

    def __init__(self, method: Any, matcher_mode: str | None = None, cache: dict[str, Any] | None = None) -> None:
        self.method = method
        self.cache: dict[str, Any] = {} if cache is None else cache  # share it between wrappers of one method
        self.matcher_mode = matcher_mode

    def extract(self, image: np.ndarray):
        key = hashlib.sha1(image.tobytes()).hexdigest() + str(image.shape)
        if key not in self.cache:
            t0 = time.perf_counter()
            feats = self.method.extract(image)
            self.cache[key] = (feats, 1000.0 * (time.perf_counter() - t0))
        return self.cache[key][0]

    def extract_ms(self) -> float:
        """Mean extraction time per image of this method (measured when each image was first seen)."""
        times = [t for _, t in self.cache.values()]
        return float(np.mean(times)) if times else float("nan")

    def match(self, f0, f1):
        if self.matcher_mode is None:
            return self.method.match(f0, f1)
        from semcond_core.matching import MatcherConfig, match_features

        return match_features(f0, f1, MatcherConfig(mode=self.matcher_mode))


def shared_data_dir() -> Path | None:
    env = os.environ.get("SEMCOND_SHARED_DATA")
    cands = [Path(env)] if env else []
    cands.append(Path(__file__).resolve().parents[2] / "shared" / "data")
    return next((c for c in cands if (c / "strecha").is_dir()), None)


def build_pair_sets(max_synthetic: int) -> list[tuple[str, list, Path]]:
    from semcond_core.datasets import load_dataset
    from semcond_core.pairs import make_pairs_from_dataset

    sets = []
    data = shared_data_dir()
    if data is not None:
        ds = load_dataset(f"strecha:{data / 'strecha' / 'fountain-P11'}")
        folder = Path(ds.images[0].image_path).parent
        idx = [(i, j) for i in range(len(ds)) for j in range(i + 1, len(ds))]
        sets.append(("fountain-P11 (real, held out), all pairs", make_pairs_from_dataset(ds, idx), folder))
    else:
        log.warning("shared data not found: real held-out pairs skipped (set SEMCOND_SHARED_DATA)")
    ds = load_dataset(SYNTHETIC_SCENE, "train")
    idx = [(i, i + 2) for i in range(0, len(ds) - 2, 2)][:max_synthetic]
    pairs = make_pairs_from_dataset(ds, idx)
    # synthetic names are relative to the scene root
    sets.append(("synthetic (unseen scene)", pairs, Path(ds.root)))
    return sets


def variants(checkpoint: Path | None) -> list[tuple[str, dict, str | None]]:
    v: list[tuple[str, dict, str | None]] = [("xfeat-mnn", {"name": "xfeat-mnn"}, None)]
    if checkpoint is not None:
        c = {"name": "conditioned", "checkpoint": str(checkpoint)}
        v += [("conditioned", c, None), ("conditioned, no min_score", c, "product"),
              ("conditioned C_t only", c, "texture"), ("conditioned C_s only", c, "semantic")]
    v += [("conditioned, no reasoning", {"name": "conditioned", "reasoning": False}, None),
          ("no reasoning, C_t only", {"name": "conditioned", "reasoning": False}, "texture"),
          ("lighterglue", {"name": "lighterglue"}, None),
          ("sift", {"name": "sift"}, None)]
    return v


def run(args: argparse.Namespace) -> int:
    from semcond_core.conditioned import default_checkpoint
    from semcond_core.methods import build_method
    from semcond_core.pairs import evaluate_pairs, summarize_pairs

    set_threads(2)
    max_kp = int(getattr(args, "max_keypoints", None) or 2048)
    if max_kp < 1:
        raise SemcondError(f"--max-keypoints must be >= 1, got {max_kp}")
    resize = (640, 427) if not args.quick else (480, 320)
    ckpt = Path(args.checkpoint) if getattr(args, "checkpoint", None) else default_checkpoint("xfeat", "efficientnet_lite0")
    sets = build_pair_sets(max_synthetic=4 if args.quick else 8)
    if args.quick:
        sets = [(n, p[:3], d) for n, p, d in sets]
    out: dict[str, Any] = {"benchmark": "pairs", "machine": machine_info(), "max_keypoints": max_kp,
                           "resize": f"{resize[0]}x{resize[1]}", "checkpoint": str(ckpt) if ckpt else None,
                           "protocol": "LO-RANSAC essential matrix (pycolmap, confidence 0.99999, at most 10k trials); "
                                       "auc_best is oracle-tuned over 0.5/1/2/3 px like the paper's protocol; "
                                       "auc_fixed at 1 px; bands summarise the all-pairs runs by frame gap",
                           "sets": []}
    built: dict[str, Any] = {}
    caches: dict[str, dict[str, Any]] = {}
    for set_name, pairs, images_dir in sets:
        rows = []
        reports: dict[str, Any] = {}
        for label, spec, mode in variants(ckpt):
            key = repr(sorted(spec.items()))
            if key not in built:
                spec = dict(spec)
                built[key] = build_method(spec.pop("name"), max_keypoints=max_kp, device="cpu", **spec)
            method = CachedExtract(built[key], mode, caches.setdefault(key, {}))
            if label == "conditioned":
                out["conditioned_min_score"] = built[key].min_score
            log.info("%s: %s on %d pairs", set_name, label, len(pairs))
            rep = evaluate_pairs(pairs, images_dir, method, resize=resize if "fountain" in set_name else None)
            row = {**{k: v for k, v in rep.to_json().items() if k not in ("per_pair", "method")}, "method": label}
            # images are extracted once per method: report its real extraction cost in every row
            ext = method.extract_ms()
            row["time_ms"] = {"match": rep.match_ms, "extract_per_image": ext, "total_per_pair": 2 * ext + rep.match_ms}
            rows.append(row)
            reports[label] = (rep, row["time_ms"])
        _add_ratios(rows)
        out["sets"].append({"name": set_name, "num_pairs": len(pairs), "rows": rows})
        if "fountain" in set_name:  # the same runs, summarised per baseline band
            for band, lo, hi in BANDS:
                band_rows = []
                for label, (rep, times) in reports.items():
                    sub = [r for r in rep.per_pair if lo <= _gap(r) <= hi]
                    if not sub:  # --quick keeps only a few pairs
                        continue
                    b = summarize_pairs(sub, label).to_json()
                    band_rows.append({**{k: v for k, v in b.items() if k not in ("per_pair", "method")},
                                      "method": label, "time_ms": times})
                if not band_rows:
                    continue
                _add_ratios(band_rows)
                out["sets"].append({"name": f"fountain-P11 {band}", "num_pairs": band_rows[0]["num_pairs"],
                                    "rows": band_rows})
        write_json(args.json, out)  # partial results survive an interrupted run
        log.info("\n%s", format_rows(set_name, rows))
    write_json(args.json, out)
    print("\n\n".join(format_rows(s["name"], s["rows"]) for s in out["sets"]))
    return 0


def _gap(result) -> int:
    """Frame gap of a Strecha pair from its image names (0000.jpg … 0010.jpg)."""
    return abs(int(Path(result.name1).stem) - int(Path(result.name0).stem))


def _add_ratios(rows: list[dict]) -> None:
    base = next(r for r in rows if r["method"] == "xfeat-mnn")
    for r in rows:
        r["precision_ratio"] = r["precision"] / base["precision"] if base["precision"] else None
        r["correct_ratio"] = r["correct_mean"] / base["correct_mean"] if base["correct_mean"] else None
        b10 = base["auc_best"]["10"]
        r["auc10_ratio"] = r["auc_best"]["10"] / b10 if b10 else None


def format_rows(name: str, rows: list[dict]) -> str:
    head = (f"{name}\n| method | AUC@5/10/20 best (%) | AUC@5/10/20 @1px (%) | matches | precision | correct "
            f"| prec. ×base | correct ×base | AUC@10 ×base | ms/pair |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        ab, af = r["auc_best"], r["auc_fixed"]
        lines.append(f"| {r['method']} | {ab['5']:.1f} / {ab['10']:.1f} / {ab['20']:.1f} | "
                     f"{af['5']:.1f} / {af['10']:.1f} / {af['20']:.1f} | {r['matches_mean']:.0f} | "
                     f"{r['precision']:.3f} | {r['correct_mean']:.0f} | {r['precision_ratio']:.2f} | "
                     f"{r['correct_ratio']:.2f} | {r['auc10_ratio']:.2f} | {r['time_ms']['total_per_pair']:.0f} |")
    return "\n".join(lines)
