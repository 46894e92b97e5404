"""Precision of the extraction stage's two CNNs on OpenVINO, same process (issue #12, session 10).

``python -m benchmarks.bench_extract_precision --json OUT [--repeats N] [--parts speed,accuracy]``:

* **speed** (round-robin, :func:`benchmarks.common.time_interleaved`, on each of the latency bench scene's 30
  640×480 frames, 1024 keypoints, weight-free conditioned): the semantic backbone alone in f32 vs bf16
  (``semantic_*``), and the whole ``extract`` of every combination in :data:`COMBOS` (``extract_*``) —
  fp32 with the semantic map in f32 (before) or bf16 (after), and for ``precision="bf16"`` the combination
  ``auto`` ran before (XFeat on torch bf16 autocast), the one it runs now (XFeat on OpenVINO f32) and
  ``runtime=openvino`` (XFeat on OpenVINO bf16);
* **deviation** of the bf16 semantic descriptors from f32 at the same keypoints (XFeat is f32 in both, so
  the keypoints are identical — checked): cosine and relative error per keypoint, on the Herz-Jesus dev pairs'
  images (640 px long edge);
* **matches**: product-MNN matches per dev pair with f32 vs bf16 semantics — how many differ — and the pair
  benchmark (precision, correct matches, AUC@5/10/20 at 1 px, :func:`semcond_core.pairs.evaluate_pairs`).

Dev *localization* (median error, recall at 5 cm) is ``benchmarks.bench_dev_localization --semantic-precisions``.
"""
from __future__ import annotations

import argparse
import hashlib
import logging
from typing import Any, Callable, Sequence

import numpy as np

from benchmarks.common import load_average, machine_info, passive_omp_wait, set_threads, time_interleaved, write_json

log = logging.getLogger(__name__)

#: name → (method precision, runtime, semantic precision, XFeat on torch even under OpenVINO: the old bf16 combo)
COMBOS: dict[str, tuple[str, str, str, bool]] = {
    "fp32_semantic_f32": ("fp32", "auto", "fp32", False),
    "fp32_semantic_bf16": ("fp32", "auto", "bf16", False),
    "bf16_xfeat_torch_autocast": ("bf16", "auto", "bf16", True),
    "bf16_xfeat_openvino_f32": ("bf16", "auto", "bf16", False),
    "bf16_xfeat_openvino_bf16": ("bf16", "openvino", "bf16", False),
}
KEYPOINTS = 1024


def build(precision: str, runtime: str, semantic_precision: str, xfeat_torch: bool = False,
          keypoints: int = KEYPOINTS) -> Any:
    """The weight-free conditioned method with its CNNs on ``runtime`` at the given precisions."""
    from semcond_core.methods import build_method
    from semcond_core.runtime import accelerate

    m = build_method("conditioned", max_keypoints=keypoints, reasoning=False, device="cpu", precision=precision)
    accelerate(m, runtime, semantic_precision)
    if xfeat_torch:
        m.extractor.extractor.set_runtime(None)          # XFeat back on torch (autocast in bf16)
    return m


def speed(repeats: int, n_frames: int = 30) -> dict[str, Any]:
    """Every variant timed round-robin on each of ``n_frames`` test frames (``repeats`` rounds per frame);
    per variant the median over frames of the per-frame medians, and the per-frame ratio to the f32 baseline
    (min / median / max: the pairing — both sides of a ratio saw the same frame and the same load)."""
    import torch

    from benchmarks.bench_latency import SCENE
    from semcond_core.datasets import load_dataset
    from semcond_core.imageio import to_tensor_rgb

    methods = {k: build(*v) for k, v in COMBOS.items()}
    frames = [im.load_image() for im in load_dataset(SCENE, "all").images[:n_frames]]
    rows: dict[str, list[float]] = {}
    for img in frames:
        x = to_tensor_rgb(img, torch.device("cpu"))

        def sem(m: Any) -> Callable[[], Any]:
            def fn() -> Any:
                with torch.inference_mode():
                    return m.extractor.backbone(x)
            return fn

        fns = {"semantic_f32": sem(methods["fp32_semantic_f32"]), "semantic_bf16": sem(methods["fp32_semantic_bf16"])}
        fns.update({f"extract_{k}": (lambda m=m: m.extract(img)) for k, m in methods.items()})
        for k, t in time_interleaved(fns, repeats=repeats, warmup=2).items():
            rows.setdefault(k, []).append(t.median_ms)
    base = {"semantic": np.asarray(rows["semantic_f32"]), "extract": np.asarray(rows["extract_fp32_semantic_f32"])}
    out: dict[str, Any] = {}
    for k, v in rows.items():
        r = np.asarray(v) / base[k.split("_")[0]]
        out[k] = {"median_ms": round(float(np.median(v)), 2), "per_frame_ms": [round(x, 2) for x in v],
                  "ratio_to_f32_per_frame": {"min": round(float(r.min()), 3), "median": round(float(np.median(r)), 3),
                                             "max": round(float(r.max()), 3)}}
    out["frames"], out["rounds_per_frame"] = len(frames), repeats
    return out


class _Cached:
    """``extract`` memoised by image bytes (pairs share images) + product-MNN ``match``."""

    def __init__(self, method: Any) -> None:
        from semcond_core.matching import MatcherConfig

        self.method, self.cfg, self.cache = method, MatcherConfig(mode="product"), {}

    def extract(self, img: np.ndarray) -> Any:
        key = hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest()
        if key not in self.cache:
            self.cache[key] = self.method.extract(img)
        return self.cache[key]

    def match(self, f0: Any, f1: Any) -> Any:
        from semcond_core.matching import match_features

        return match_features(f0, f1, self.cfg)


def deviation_and_matches(skip_auc: bool = False) -> dict[str, Any]:
    from benchmarks.bench_semantic_resolution import dev_pairs
    from semcond_core.pairs import evaluate_pairs, load_pair_image

    from benchmarks.bench_dev_localization import DATA

    pairs, folder = dev_pairs(DATA)
    a, b = _Cached(build("fp32", "auto", "fp32")), _Cached(build("fp32", "auto", "bf16"))
    cos, rel, same_kp = [], [], True
    changed, total_a, total_b = [], 0, 0
    for p in pairs:
        fa, fb = [], []
        for name, K, rot in ((p.name0, p.K0, p.rot0), (p.name1, p.K1, p.rot1)):
            img, _ = load_pair_image(folder, name, K, rot, 640)
            fa.append(a.extract(img))
            fb.append(b.extract(img))
        for x, y in zip(fa, fb):
            same_kp &= bool(np.array_equal(x.keypoints, y.keypoints) and np.array_equal(x.desc_texture, y.desc_texture))
        ma, mb = a.match(*fa), b.match(*fb)
        sa = set(zip(np.asarray(ma.idx0).tolist(), np.asarray(ma.idx1).tolist()))
        sb = set(zip(np.asarray(mb.idx0).tolist(), np.asarray(mb.idx1).tolist()))
        total_a, total_b = total_a + len(sa), total_b + len(sb)
        changed.append(len(sa ^ sb) / max(1, len(sa)))
    for key, fa in a.cache.items():
        fb = b.cache[key]
        da, db = fa.desc_semantic.astype(np.float64), fb.desc_semantic.astype(np.float64)
        cos.append(np.sum(da * db, 1) / (np.linalg.norm(da, axis=1) * np.linalg.norm(db, axis=1) + 1e-12))
        rel.append(np.linalg.norm(da - db, axis=1) / (np.linalg.norm(da, axis=1) + 1e-12))
    c, r = np.concatenate(cos), np.concatenate(rel)
    out: dict[str, Any] = {
        "pairs": f"Herz-Jesus-P25, frame gap 1-3, {len(pairs)} pairs, 640 px long edge, {KEYPOINTS} keypoints",
        "keypoints_and_texture_identical": same_kp, "images": len(a.cache), "keypoints_compared": int(len(c)),
        "semantic_cosine": {"median": float(np.median(c)), "p1": float(np.percentile(c, 1)), "min": float(c.min())},
        "semantic_relative_error": {"median": float(np.median(r)), "p99": float(np.percentile(r, 99)),
                                    "max": float(r.max())},
        "matches_f32": total_a, "matches_bf16": total_b,
        "matches_changed_fraction": {"median": float(np.median(changed)), "mean": float(np.mean(changed)),
                                     "max": float(np.max(changed))},
    }
    if not skip_auc:
        for name, m in (("pairs_f32", a), ("pairs_bf16", b)):
            rep = evaluate_pairs(pairs, folder, m, resize=640).to_json()
            out[name] = {"precision": round(rep["precision"], 4), "correct_mean": round(rep["correct_mean"], 1),
                         "matches_mean": round(rep["matches_mean"], 1), "auc_fixed": rep["auc_fixed"]}
    return out


def run(repeats: int = 5, parts: Sequence[str] = ("speed", "accuracy")) -> dict[str, Any]:
    before = load_average()
    payload: dict[str, Any] = {"benchmark": "extract_precision", "keypoints": KEYPOINTS,
                               "combos": {k: dict(zip(("precision", "runtime", "semantic_precision", "xfeat_torch"), v))
                                          for k, v in COMBOS.items()}}
    if "speed" in parts:
        payload.update(speed=speed(repeats), load_average_after_speed=load_average())
    if "accuracy" in parts:
        payload["accuracy"] = deviation_and_matches()
    payload.update(load_average_before=before, load_average_after=load_average(), machine=machine_info())
    return payload


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--repeats", type=int, default=5, help="rounds per frame (30 frames)")
    ap.add_argument("--parts", default="speed,accuracy", help="speed, accuracy or both")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    passive_omp_wait()
    set_threads(2)
    payload = run(args.repeats, tuple(args.parts.split(",")))
    write_json(args.json, payload)
    if "speed" in payload:
        log.info("speed: %s", payload["speed"])
    if "accuracy" in payload:
        log.info("accuracy: %s", payload["accuracy"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
