"""Speed/accuracy curve of the semantic backbone's input resolution (issue #12: chosen by measurement).

``python -m benchmarks.bench_semantic_resolution --json OUT [--plot PNG]``: EfficientNet-Lite0's input
long edge (``long_edge`` option; ``full`` = the image's own size) against

* **speed**: the backbone on a 640×480 frame (the node's case), all resolutions timed round-robin in one
  process (median wall ms and p95, 2 threads) — the texture branch is not affected;
* **accuracy** on dev pairs — Herz-Jesus-P25 (the dev scene; fountain-P11 stays the held-out one),
  every pair with frame gap 1–3, images resized to 640 px on the long edge, 1024 XFeat keypoints,
  conditioned without reasoning (product MNN): precision (epipolar < 5e-4), correct matches per pair and
  relative-pose AUC@5/10/20 at 1 px (:func:`semcond_core.pairs.evaluate_pairs`). XFeat-MNN (texture only) is
  the floor the semantic cue must stay above.

The default (``semcond_core.semantic.efficientnet.DEFAULT_LONG_EDGE``) is the cheapest resolution whose
correct matches and precision stay within ``KEEP`` of full resolution.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from benchmarks.common import load_average, passive_omp_wait, save_figure, set_threads, time_interleaved, write_json

log = logging.getLogger(__name__)

LONG_EDGES: tuple[int | None, ...] = (None, 512, 448, 384, 320, 256, 192)
KEEP = {"correct": 0.98, "precision": 0.99}
MAX_GAP = 3


class _Method:
    """extract / match of a ConditionedExtractor with product (or texture-only) MNN."""

    def __init__(self, long_edge: int | None, keypoints: int, mode: str = "product") -> None:
        from semcond_core.conditioned import ConditionedConfig, ConditionedExtractor
        from semcond_core.matching import MatcherConfig

        opts = {"long_edge": long_edge} if long_edge else {"long_edge": None}
        self.ext = ConditionedExtractor(ConditionedConfig(
            extractor_options={"top_k": int(keypoints), "detection_threshold": 0.0}, semantic_options=opts,
            reasoning=False, device="cpu"))
        self.cfg = MatcherConfig(mode=mode)
        self.name = f"long_edge={long_edge or 'full'}" if mode == "product" else "xfeat-mnn (texture only)"

    def extract(self, img: np.ndarray):
        return self.ext.extract(img)

    def match(self, f0, f1):
        from semcond_core.matching import match_features

        return match_features(f0, f1, self.cfg)


def dev_pairs(data_root: Path):
    from semcond_core.datasets import load_dataset
    from semcond_core.pairs import make_pairs_from_dataset

    ds = load_dataset(f"strecha:{data_root / 'strecha' / 'Herz-Jesus-P25'}")
    idx = [(i, j) for i in range(len(ds)) for j in range(i + 1, min(len(ds), i + MAX_GAP + 1))]
    return make_pairs_from_dataset(ds, idx), Path(ds.images[0].image_path).parent


def speed(long_edges: Sequence[int | None], repeats: int) -> dict[str, Any]:
    import torch

    from semcond_core.datasets import load_dataset
    from semcond_core.imageio import to_tensor_rgb
    from semcond_core.semantic import build_backbone

    img = to_tensor_rgb(load_dataset("synthetic:small", "test").images[0].load_image(), torch.device("cpu"))
    nets = {str(le or "full"): build_backbone("efficientnet_lite0", long_edge=le).eval() for le in long_edges}

    def call(net):
        def fn():
            with torch.inference_mode():
                net(img)
        return fn

    t = time_interleaved({k: call(n) for k, n in nets.items()}, repeats=repeats, warmup=2)
    return {k: {"p50_ms": round(v.median_ms, 2), "p95_ms": round(v.p95_ms, 2), "min_ms": round(v.min_ms, 2),
                "network_input_hw": list(nets[k].network_size(480, 640))} for k, v in t.items()}


def choose(rows: dict[str, dict]) -> str:
    full = rows["full"]
    ok = [k for k, r in rows.items() if k != "full" and r["correct_mean"] >= KEEP["correct"] * full["correct_mean"]
          and r["precision"] >= KEEP["precision"] * full["precision"]]
    return min(ok, key=lambda k: rows[k]["semantic_p50_ms"], default="full")


def run(long_edges: Sequence[int | None] = LONG_EDGES, keypoints: int = 1024, repeats: int = 15,
        data_root: Path | None = None) -> dict[str, Any]:
    from semcond_core.pairs import evaluate_pairs

    data_root = data_root or Path(__file__).resolve().parents[2] / "shared" / "data"
    load0 = load_average()
    sp = speed(long_edges, repeats)
    pairs, folder = dev_pairs(data_root)
    rows: dict[str, dict] = {}
    for le in list(long_edges) + ["texture"]:
        m = _Method(None, keypoints, "texture") if le == "texture" else _Method(le, keypoints)
        rep = evaluate_pairs(pairs, folder, m, resize=640).to_json()
        key = "texture_only" if le == "texture" else str(le or "full")
        rows[key] = {"precision": round(rep["precision"], 4), "correct_mean": round(rep["correct_mean"], 1),
                     "matches_mean": round(rep["matches_mean"], 1), "auc_fixed": rep["auc_fixed"]}
        if key in sp:
            rows[key].update(semantic_p50_ms=sp[key]["p50_ms"], semantic_p95_ms=sp[key]["p95_ms"],
                             network_input_hw=sp[key]["network_input_hw"])
        log.info("%s: %s", key, rows[key])
    curve = {k: v for k, v in rows.items() if k != "texture_only"}
    chosen = choose(curve)
    return {"benchmark": "semantic_resolution", "backbone": "efficientnet_lite0 (block_4 + block_10)",
            "pairs": f"Herz-Jesus-P25, frame gap 1-{MAX_GAP}, {len(pairs)} pairs, 640 px long edge",
            "keypoints": keypoints, "speed_image": "640x480", "rows": rows, "keep_rule": KEEP, "chosen": chosen,
            "speedup_vs_full": round(rows["full"]["semantic_p50_ms"] / rows[chosen]["semantic_p50_ms"], 3),
            "load_average": {"before": load0, "end": load_average()}}


def plot(payload: dict[str, Any], path: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = {k: v for k, v in payload["rows"].items() if "semantic_p50_ms" in v}
    fig, ax = plt.subplots(figsize=(6, 4))
    x = [r["semantic_p50_ms"] for r in rows.values()]
    y = [r["correct_mean"] for r in rows.values()]
    ax.plot(x, y, "o-")
    for k, xi, yi in zip(rows, x, y):
        ax.annotate(k, (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.axhline(payload["rows"]["texture_only"]["correct_mean"], color="0.5", ls=":", label="texture only (XFeat-MNN)")
    ax.set_xlabel("semantic backbone ms (640×480, p50)")
    ax.set_ylabel("correct matches per pair (Herz-Jesus dev pairs)")
    ax.set_title(f"input long edge: chosen {payload['chosen']}", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True)
    p.add_argument("--plot")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    passive_omp_wait()
    set_threads(2)
    payload = run()
    write_json(args.json, payload)
    if args.plot:
        plot(payload, args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
