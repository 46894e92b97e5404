"""The proof for a reasoning checkpoint on the scenes kept out of its training (issue #13, item 7).

``python -m benchmarks.bench_heldout pairs --checkpoint CKPT --json OUT`` — relative pose on *all* pairs of
the held-out scenes (fountain-P11: 55, llff-fern: 190), with the same LO-RANSAC protocol as
``semcond bench pairs`` (:func:`semcond_core.pairs.evaluate_pairs`), reported per scene and in three
baseline bands (terciles of the camera-centre distance within the scene: narrow / medium / wide), for
the weight-free conditioned variant (the default today), base XFeat-MNN, XFeat + LighterGlue and the
checkpoint (with its ``min_score``, and without). Ratios are given against the weight-free variant
(``vs_weight_free``: the shipping rule) and against XFeat-MNN (``*_ratio``).

``python -m benchmarks.bench_heldout localize --checkpoint CKPT --json OUT`` — for each held-out scene a
map of its even frames (known poses, ``semcond map build``) and its odd frames localized
(``semcond localize`` / ``semcond evaluate``), weight-free vs the checkpoint.

Both record the load average; nothing here asserts anything.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_pairs import CachedExtract, _add_ratios, format_rows
from benchmarks.common import load_average, machine_info, set_threads, write_json

log = logging.getLogger(__name__)

DATA = Path(os.environ.get("SEMCOND_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
HELD_OUT: dict[str, tuple[str, tuple[int, int]]] = {  # scene → (dataset, resize for the pairs)
    "fountain-P11": ("strecha:{data}/strecha/fountain-P11", (640, 427)),
    "llff-fern": ("colmap:{data}/scenes/llff-fern", (640, 480)),
}
BANDS = ("narrow", "medium", "wide")
WEIGHT_FREE = "weight-free (no reasoning)"



# short name (--methods) → (label, build_method spec, matcher mode override); the weight-free variant always runs
METHODS = ("xfeat-mnn", "weight-free", "checkpoint", "checkpoint-no-min-score", "lighterglue")


def variants(checkpoint: Path, methods: tuple[str, ...] = METHODS) -> list[tuple[str, dict, str | None]]:
    c = {"name": "conditioned", "checkpoint": str(checkpoint)}
    table = {"xfeat-mnn": ("xfeat-mnn", {"name": "xfeat-mnn"}, None),
             "weight-free": (WEIGHT_FREE, {"name": "conditioned", "reasoning": False}, None),
             "checkpoint": ("checkpoint", c, None),
             "checkpoint-no-min-score": ("checkpoint, no min_score", c, "product"),
             "lighterglue": ("lighterglue", {"name": "lighterglue"}, None)}
    return [table[m] for m in METHODS if m in methods or m == "weight-free"]


def baseline_bands(pairs: list, ds) -> dict[str, str]:
    """Pair name → band (terciles of the camera-centre distance)."""
    centres = {Path(im.name).name: -im.cam_from_world.matrix[:3, :3].T @ im.cam_from_world.matrix[:3, 3]
               for im in ds.images}
    dist = np.array([np.linalg.norm(centres[Path(p.name0).name] - centres[Path(p.name1).name]) for p in pairs])
    lo, hi = np.quantile(dist, [1 / 3, 2 / 3])
    return {f"{p.name0}|{p.name1}": BANDS[0 if d <= lo else 1 if d <= hi else 2] for p, d in zip(pairs, dist)}


def _vs_weight_free(rows: list[dict]) -> None:
    ref = next(r for r in rows if r["method"] == WEIGHT_FREE)
    for r in rows:
        r["vs_weight_free"] = {
            "precision": r["precision"] / ref["precision"] if ref["precision"] else None,
            "correct": r["correct_mean"] / ref["correct_mean"] if ref["correct_mean"] else None,
            "auc10_best": r["auc_best"]["10"] / ref["auc_best"]["10"] if ref["auc_best"]["10"] else None,
            "auc10_fixed": r["auc_fixed"]["10"] / ref["auc_fixed"]["10"] if ref["auc_fixed"]["10"] else None}


def run_pairs(args: argparse.Namespace) -> int:
    from semcond_core.datasets import load_dataset
    from semcond_core.methods import build_method
    from semcond_core.pairs import evaluate_pairs, make_pairs_from_dataset, summarize_pairs

    set_threads(int(args.threads))
    ckpt = Path(args.checkpoint)
    out: dict[str, Any] = {"benchmark": "heldout_pairs", "machine": machine_info(), "checkpoint": str(ckpt),
                           "methods": list(args.methods),
                           "max_keypoints": int(args.max_keypoints), "load_before": load_average(),
                           "protocol": "LO-RANSAC essential matrix (pycolmap); auc_best oracle over 0.5/1/2/3 px, "
                                       "auc_fixed at 1 px; bands = terciles of the camera-centre distance",
                           "sets": []}
    built: dict[str, Any] = {}
    for scene in args.scenes:
        spec, resize = HELD_OUT[scene]
        ds = load_dataset(spec.format(data=DATA))
        idx = [(i, j) for i in range(len(ds)) for j in range(i + 1, len(ds))]
        if args.max_pairs:
            idx = idx[::max(1, len(idx) // int(args.max_pairs))][: int(args.max_pairs)]
        pairs = make_pairs_from_dataset(ds, idx)
        folder = Path(ds.images[0].image_path).parent
        bands = baseline_bands(pairs, ds)
        rows, reports = [], {}
        caches: dict[str, dict] = {}
        for label, vspec, mode in variants(ckpt, tuple(args.methods)):
            key = repr(sorted(vspec.items()))
            if key not in built:
                kw = dict(vspec)
                built[key] = build_method(kw.pop("name"), max_keypoints=int(args.max_keypoints), device="cpu", **kw)
            method = CachedExtract(built[key], mode, caches.setdefault(key, {}))
            log.info("%s: %s on %d pairs (load %s)", scene, label, len(pairs), load_average())
            rep = evaluate_pairs(pairs, folder, method, resize=resize)
            row = {**{k: v for k, v in rep.to_json().items() if k not in ("per_pair", "method")}, "method": label}
            ext = method.extract_ms()
            row["time_ms"] = {"match": rep.match_ms, "extract_per_image": ext, "total_per_pair": 2 * ext + rep.match_ms}
            if label == "checkpoint":
                out["checkpoint_min_score"] = built[key].min_score
            rows.append(row)
            reports[label] = (rep, row["time_ms"])
        if any(r["method"] == "xfeat-mnn" for r in rows):
            _add_ratios(rows)
        _vs_weight_free(rows)
        out["sets"].append({"name": f"{scene} (held out), all pairs", "num_pairs": len(pairs), "rows": rows})
        for band in BANDS:
            band_rows = []
            for label, (rep, times) in reports.items():
                sub = [r for r in rep.per_pair if bands.get(f"{r.name0}|{r.name1}") == band]
                if sub:
                    b = summarize_pairs(sub, label).to_json()
                    band_rows.append({**{k: v for k, v in b.items() if k not in ("per_pair", "method")},
                                      "method": label, "time_ms": times})
            if band_rows:
                if any(r["method"] == "xfeat-mnn" for r in band_rows):
                    _add_ratios(band_rows)
                _vs_weight_free(band_rows)
                out["sets"].append({"name": f"{scene} {band} baseline", "num_pairs": band_rows[0]["num_pairs"],
                                    "rows": band_rows})
        out["load_after"] = load_average()
        write_json(args.json, out)
    if "xfeat-mnn" in args.methods:
        log.info("\n%s", "\n\n".join(format_rows(s["name"], s["rows"]) for s in out["sets"]))
    return 0


def _cli(*argv: str) -> None:
    cmd = [sys.executable, "-m", "semcond_core.cli", *argv]
    log.info("%s", " ".join(cmd))
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def run_localize(args: argparse.Namespace) -> int:
    out: dict[str, Any] = {"benchmark": "heldout_localization", "machine": machine_info(),
                           "checkpoint": str(args.checkpoint), "max_keypoints": int(args.max_keypoints),
                           "protocol": "map of the even frames (known poses), odd frames localized",
                           "methods": list(args.methods), "scenes": {},
                           "load_before": load_average()}
    work = Path(args.work or tempfile.mkdtemp(prefix="heldout-"))
    for scene in args.scenes:
        dataset = HELD_OUT[scene][0].format(data=DATA)
        res: dict[str, Any] = {}
        for label, flags in ((WEIGHT_FREE, ["--no-reasoning"]), ("checkpoint", ["--checkpoint", str(args.checkpoint)])):
            tag = "wf" if label == WEIGHT_FREE else "ckpt"
            if tag not in args.methods:
                continue
            m, r, j = work / f"{scene}-{tag}", work / f"{scene}-{tag}.txt", work / f"{scene}-{tag}.json"
            _cli("map", "build", dataset, "--out", str(m), "--frames", "even", "--max-keypoints",
                 str(args.max_keypoints), *flags)
            _cli("localize", str(m), dataset, "--frames", "odd", "--results", str(r))
            _cli("evaluate", str(r), dataset, "--frames", "odd", "--json", str(j))
            res[label] = json.loads(j.read_text())
        out["scenes"][scene] = res
        out["load_after"] = load_average()
        write_json(args.json, out)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    for name in ("pairs", "localize"):
        q = sub.add_parser(name)
        q.add_argument("--checkpoint", required=True)
        q.add_argument("--json", required=True)
        q.add_argument("--scenes", nargs="+", default=list(HELD_OUT), choices=list(HELD_OUT))
        q.add_argument("--max-keypoints", type=int, default=1024)
        q.add_argument("--threads", type=int, default=1)
        if name == "pairs":
            q.add_argument("--max-pairs", type=int, default=0, help="evenly spaced subset (0 = all pairs)")
            q.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
        else:
            q.add_argument("--work", default=None, help="folder for the maps (default: a temp folder)")
            q.add_argument("--methods", nargs="+", default=["wf", "ckpt"], choices=["wf", "ckpt"])
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    return run_pairs(args) if args.what == "pairs" else run_localize(args)


if __name__ == "__main__":
    raise SystemExit(main())
