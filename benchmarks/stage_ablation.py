"""Before/after timing of each node stage, in one process, under the same load (``bench latency``'s
``stages_before_after``).

For every keypoint count, on the benchmark's own test frames and map, each pair below is timed round-robin
(:func:`benchmarks.common.time_interleaved`, median ms), so background load hits both sides alike:

* ``semantic``: the backbone at the image's full resolution with torch (before) vs what the node runs —
  the chosen input resolution (``semcond_core.semantic.resolution``) on the localizer's runtime (after);
  split into ``semantic_resolution`` (full → chosen, torch) and ``semantic_runtime`` (torch → OpenVINO);
* ``texture``: XFeat with torch vs the localizer's runtime; ``texture_bf16_torch``: torch bf16 autocast;
  ``texture_nms``: XFeat (torch) with torch's stride-1 max pooling for the NMS (the code before issue #12's
  second round) vs the separable max filter; ``texture_total``: that "before" vs the localizer's XFeat;
  ``texture_openvino_f32``: XFeat torch vs OpenVINO f32 (``runtime=openvino``);
  ``texture_openvino_bf16`` / ``semantic_openvino_bf16``: torch f32 vs OpenVINO with bf16 inference precision;
  ``semantic_precision``: the backbone on OpenVINO f32 vs what the node runs (bf16 on native-bf16 CPUs, session 10);
* ``branches``: texture then semantic in sequence (what the extractor does) vs both at once in two threads
  (``concurrent``, one torch thread each) — kept only if faster;
* ``matching``: 2D–3D correspondences per retrieved image with all keypoints (``per_image``, before) vs
  the default strategy, and every other strategy of :mod:`semcond_core.correspondence`;
  ``matching_kernels``: the default strategy with the matcher's torch ops only (numba absent) vs with its
  compiled kernels (:mod:`semcond_core.match_kernels`); ``matching_prepared``: the default strategy with
  every map image's query-independent parts recomputed per query vs prepared once
  (:mod:`semcond_core.match_refs`);
* ``pnp``: unchanged (reported by the node rows' ``stages_ms``).
"""
from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from benchmarks.common import time_interleaved, without_kernels

log = logging.getLogger(__name__)


@contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _ratio(before: float, after: float) -> float | None:
    return round(before / after, 3) if after > 0 else None


def _pairs(timings: dict[str, Any], pairs: Sequence[tuple[str, str, str]]) -> dict[str, dict]:
    out = {}
    for stage, before, after in pairs:
        b, a = timings[before].median_ms, timings[after].median_ms
        out[stage] = {"before": before, "after": after, "before_ms": round(b, 2), "after_ms": round(a, 2),
                      "speedup": _ratio(b, a)}
    return out


def unprepared(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` with the matcher's prepared map images off (:mod:`semcond_core.match_refs`): the same-run
    "before" of preparing them once."""
    from semcond_core import match_refs

    real = match_refs.cacheable
    match_refs.cacheable = lambda f: False
    try:
        return fn()
    finally:
        match_refs.cacheable = real


def extraction_fns(loc: Any, image: np.ndarray) -> dict[str, Callable[[], Any]]:
    import torch

    from semcond_core.imageio import to_tensor_rgb
    from semcond_core.semantic import build_backbone

    from semcond_core.extract import build_extractor

    ext = loc.method.extractor              # ConditionedExtractor (its networks on the localizer's runtime)
    x = to_tensor_rgb(image, ext.device)
    full = build_backbone(ext.config.semantic, weights=ext.config.semantic_weights,
                          **{**dict(ext.config.semantic_options), "long_edge": None, "scale": None}).to(ext.device).eval()
    chosen_torch = build_backbone(ext.config.semantic, weights=ext.config.semantic_weights,
                                  **dict(ext.config.semantic_options)).to(ext.device).eval()
    xfeat_torch = build_extractor(ext.config.extractor, **dict(ext.config.extractor_options)).to(ext.device).eval()
    xfeat_maxpool = build_extractor(ext.config.extractor, **dict(ext.config.extractor_options)).to(ext.device).eval()
    xfeat_maxpool.nms_impl = "max_pool"
    xfeat_ov_bf16 = build_extractor(ext.config.extractor, **dict(ext.config.extractor_options)).to(ext.device).eval()
    sem_ov_bf16 = build_backbone(ext.config.semantic, weights=ext.config.semantic_weights,
                                 **dict(ext.config.semantic_options)).to(ext.device).eval()
    from semcond_core.semantic.openvino_runtime import enable

    bf16_ok = ext.device.type == "cpu" and enable(xfeat_ov_bf16, "bf16") and enable(sem_ov_bf16, "bf16")
    xfeat_ov_f32 = build_extractor(ext.config.extractor, **dict(ext.config.extractor_options)).to(ext.device).eval()
    sem_ov_f32 = build_backbone(ext.config.semantic, weights=ext.config.semantic_weights,
                                **dict(ext.config.semantic_options)).to(ext.device).eval()
    f32_ok = ext.device.type == "cpu" and enable(xfeat_ov_f32, "fp32") and enable(sem_ov_f32, "fp32")
    pool = ThreadPoolExecutor(1)

    def run(fn: Callable[[], Any], bf16: bool = False) -> Callable[[], Any]:
        def call():
            with torch.inference_mode():
                if bf16:
                    with torch.autocast(ext.device.type, dtype=torch.bfloat16 if ext.device.type == "cpu"
                                        else torch.float16):
                        return fn()
                return fn()
        return call

    def concurrent():
        def sem():
            with _torch_threads(1):
                return run(lambda: ext.backbone(x))()
        fut = pool.submit(sem)
        with _torch_threads(1):
            run(lambda: ext.extractor(x))()
        fut.result()

    return {"semantic_full": run(lambda: full(x)), "semantic_chosen_torch": run(lambda: chosen_torch(x)),
            "semantic_chosen": run(lambda: ext.backbone(x)),
            "texture_torch": run(lambda: xfeat_torch(x)), "texture": run(lambda: ext.extractor(x)),
            "texture_torch_bf16": run(lambda: xfeat_torch(x), True),
            "texture_torch_maxpool": run(lambda: xfeat_maxpool(x)),
            **({"texture_openvino_f32": run(lambda: xfeat_ov_f32(x)),
                "semantic_openvino_f32": run(lambda: sem_ov_f32(x))} if f32_ok else {}),
            **({"texture_openvino_bf16": run(lambda: xfeat_ov_bf16(x)),
                "semantic_openvino_bf16": run(lambda: sem_ov_bf16(x))} if bf16_ok else {}),
            "branches_sequential": run(lambda: (ext.extractor(x), ext.backbone(x))),
            "branches_concurrent": concurrent}


def matching_fns(loc: Any, feats: Any, candidates: Sequence[int]) -> dict[str, Callable[[], Any]]:
    from semcond_core.correspondence import STRATEGIES, CorrespondenceMatcher

    out = {}
    for s in STRATEGIES:
        m = CorrespondenceMatcher(loc.bundle, loc.method, s)
        m(feats, candidates)   # fill its cache
        out[f"matching_{s}"] = (lambda m=m: m(feats, candidates))
        if s == loc.config.matching:                          # before the compiled kernels: torch only
            out[f"matching_{s}_torch"] = (lambda m=m: without_kernels(lambda: m(feats, candidates)))
            out[f"matching_{s}_unprepared"] = (lambda m=m: unprepared(lambda: m(feats, candidates)))
    return out


def run_ablation(maps: Sequence[tuple[int, str]], frames: Sequence[tuple[Any, np.ndarray]], repeats: int = 5,
                 n_frames: int = 2, device: str = "cpu") -> dict[str, Any]:
    """``maps``: (keypoints, conditioned map dir); ``frames``: (PosedImage, BGR image)."""
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.retrieval import retrieve

    out: dict[str, Any] = {}
    for kp, map_dir in maps:
        loc = Localizer.from_map(map_dir, LocalizerConfig(device=device, max_keypoints=kp))
        default = loc.config.matching
        try:
            rows: dict[str, list[float]] = {}
            for frame, img in list(frames)[:n_frames]:
                feats = loc.extract(img)
                cand = retrieve(feats.global_descriptor, loc.bundle.global_descriptors, loc.config.retrieval_k)
                fns = {**extraction_fns(loc, img), **matching_fns(loc, feats, [int(c) for c in cand])}
                for k, t in time_interleaved(fns, repeats=repeats, warmup=1).items():
                    rows.setdefault(k, []).append(t.median_ms)

            class _T:  # median over frames of the per-frame medians
                def __init__(self, v: list[float]) -> None:
                    self.median_ms = float(np.median(v))

            t = {k: _T(v) for k, v in rows.items()}
            pairs = [("semantic", "semantic_full", "semantic_chosen"),
                     ("semantic_resolution", "semantic_full", "semantic_chosen_torch"),
                     ("semantic_runtime", "semantic_chosen_torch", "semantic_chosen"),
                     ("texture", "texture_torch", "texture"),
                     ("texture_bf16_torch", "texture_torch", "texture_torch_bf16"),
                     ("texture_nms", "texture_torch_maxpool", "texture_torch"),
                     ("texture_total", "texture_torch_maxpool", "texture"),
                     ("branches", "branches_sequential", "branches_concurrent"),
                     ("matching", "matching_per_image", f"matching_{default}"),
                     ("matching_kernels", f"matching_{default}_torch", f"matching_{default}"),
                     ("matching_prepared", f"matching_{default}_unprepared", f"matching_{default}")]
            if "texture_openvino_f32" in t:
                pairs += [("texture_openvino_f32", "texture_torch", "texture_openvino_f32"),
                          ("semantic_precision", "semantic_openvino_f32", "semantic_chosen")]
            if "texture_openvino_bf16" in t:
                pairs += [("texture_openvino_bf16", "texture_torch", "texture_openvino_bf16"),
                          ("semantic_openvino_bf16", "semantic_chosen_torch", "semantic_openvino_bf16")]
            res = _pairs(t, pairs)
            res["runtime"] = loc.runtime
            res["matching_all_strategies_ms"] = {k[len("matching_"):]: round(v.median_ms, 2)
                                                 for k, v in t.items()
                                                 if k.startswith("matching_") and not k.endswith(("_torch", "_unprepared"))}
            res["default_matching"] = default
            res["frames"] = min(n_frames, len(frames))
            res["repeats"] = repeats
            out[str(kp)] = res
            log.info("stage before/after at %d kp: %s", kp, res)
        finally:
            loc.bundle.close()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m benchmarks.stage_ablation --json OUT [--keypoints 1024] [--repeats 5] [--frames 2]``: the
    before/after pairs alone, on ``bench latency``'s map and test frames (no nodes)."""
    import argparse

    from benchmarks.bench_latency import SCENE, ensure_map
    from benchmarks.common import load_average, machine_info, passive_omp_wait, set_threads, write_json
    from semcond_core.datasets import load_dataset

    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--keypoints", type=int, nargs="+", default=[1024])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frames", type=int, default=2)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    passive_omp_wait()
    set_threads(2)
    before = load_average()
    frames = [(f, f.load_image()) for f in load_dataset(SCENE, "test").images[:args.frames]]
    maps = [(kp, str(ensure_map(SCENE, kp, progress=False))) for kp in args.keypoints]
    out = run_ablation(maps, frames, repeats=args.repeats, n_frames=args.frames)
    write_json(args.json, {"benchmark": "stages_before_after", "scene": SCENE, "stages_before_after": out,
                           "load_average_before": before, "load_average_after": load_average(),
                           "machine": machine_info()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
