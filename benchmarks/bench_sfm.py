"""Scale curve (the paper's supplementary Fig. 1): extract + cache N images, match all N(N−1)/2 pairs.

``semcond bench sfm --json OUT [--plot PNG] [--quick]`` compares, on the same images:

* ``conditioned``: :class:`~semcond_core.methods.ConditionedMethod` (XFeat + EfficientNet-Lite0 +
  reasoning) — extraction is costlier (semantic backbone, reasoning), matching is one product-similarity
  MNN per pair;
* ``lighterglue``: XFeat + LighterGlue (:class:`~semcond_core.methods.LighterGlueMethod`) — cheap
  extraction, a transformer per pair.

What is *measured* (really run, for N in :data:`MEASURED_N`, ``--quick``: :data:`QUICK_N`): each image is
extracted (ms per image), its features written to a ``features.h5`` cache (the project's
:class:`~semcond_core.mapbundle.FeatureStore`), all N read back, and every pair matched (ms per pair).
The two methods run interleaved (image by image, pair by pair) so that a noisy neighbour on the machine
slows both alike. LighterGlue's extraction time excludes the method's global (retrieval) descriptor,
which a plain XFeat + LighterGlue SfM front end does not compute; the conditioned method's global
descriptor is pooled from the semantic map it needs anyway (counted).

What is *modelled*: ``total(N) = N·e + N(N−1)/2·m`` with ``e`` the median extraction ms per image (plus the
caching cost per image) and ``m`` the median matching ms per pair, pooled over every measured N (medians:
a neighbour on a shared machine adds spikes that are not the method's cost). The model is checked against
the measured totals (residuals; a least-squares fit to the totals and the per-item means are reported
too) and extrapolated to N = 5…100. The crossover is the smallest N (≥ 2) where the conditioned total is
below LighterGlue's; the ratio at N = 100 is LighterGlue / conditioned.

Without a packaged reasoning checkpoint the conditioned method runs with a *randomly initialised*
reasoning module attached (timing only — the features are not meaningful, the cost is that of the real
pipeline, 256 + 256-d descriptors); the JSON says which.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from benchmarks.common import load_average, machine_info, passive_omp_wait, save_figure, set_threads, write_json

log = logging.getLogger(__name__)

MEASURED_N = (5, 10, 20)
QUICK_N = (5, 8)
MODEL_N = tuple(range(5, 101))
IMAGE_SIZE = (640, 480)
MAX_KEYPOINTS = 2048
THREADS = 2
METHODS = ("conditioned", "lighterglue")
SEMANTIC = "efficientnet_lite0"


@dataclass(frozen=True)
class SfmBenchConfig:
    ns: tuple[int, ...] = MEASURED_N
    image_size: tuple[int, int] = IMAGE_SIZE
    max_keypoints: int = MAX_KEYPOINTS
    methods: tuple[str, ...] = METHODS
    model_ns: tuple[int, ...] = MODEL_N
    device: str = "cpu"
    progress: bool = True


# ----------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------
def shared_data() -> Path:
    env = os.environ.get("SEMCOND_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def load_images(n: int, size: tuple[int, int] = IMAGE_SIZE) -> tuple[list[tuple[str, np.ndarray]], str]:
    """``n`` BGR images resized to ``size``: Strecha Herz-Jesus-P25 then fountain-P11 (../shared/data),
    else frames of the generated ``synthetic:small`` / ``synthetic:demo`` scenes."""
    import cv2

    def resize(img: np.ndarray) -> np.ndarray:
        interp = cv2.INTER_AREA if img.shape[1] > size[0] else cv2.INTER_LINEAR
        return cv2.resize(img, size, interpolation=interp)

    paths: list[Path] = []
    for scene in ("Herz-Jesus-P25", "fountain-P11"):
        d = shared_data() / "strecha" / scene / "images"
        if d.is_dir():
            paths += sorted(p for p in d.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if len(paths) >= n:
        out = []
        for p in paths[:n]:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise FileNotFoundError(f"cannot read {p}")
            out.append((f"{p.parent.parent.name}/{p.name}", resize(img)))
        return out, f"strecha Herz-Jesus-P25 + fountain-P11 ({shared_data()}), resized to {size[0]}x{size[1]}"
    from semcond_core.datasets import load_dataset

    frames = []
    for spec in ("synthetic:small", "synthetic:demo"):
        frames += list(load_dataset(spec).images)
        if len(frames) >= n:
            break
    if len(frames) < n:
        raise ValueError(f"only {len(frames)} images available, {n} requested")
    return ([(f"{i:03d}-{f.name}", resize(f.load_image())) for i, f in enumerate(frames[:n])],
            f"generated synthetic scenes (no Strecha data at {shared_data()}), resized to {size[0]}x{size[1]}")


# ----------------------------------------------------------------------------------------------
# methods
# ----------------------------------------------------------------------------------------------
def build_methods(names: Sequence[str], max_keypoints: int, device: str = "cpu") -> tuple[dict[str, Any], dict]:
    """The methods from the registry, plus a description of the reasoning weights used."""
    import torch

    from semcond_core.conditioned import default_checkpoint
    from semcond_core.methods import build_method

    info: dict[str, Any] = {}
    methods: dict[str, Any] = {}
    for name in names:
        if name == "conditioned":
            ckpt = default_checkpoint("xfeat", SEMANTIC)
            m = build_method("conditioned", max_keypoints=max_keypoints, semantic=SEMANTIC,
                             reasoning=ckpt is not None, device=device)
            if ckpt is not None:
                info["reasoning_weights"] = f"{ckpt.name} (sha256 {m.extractor.checkpoint_sha256})"
            else:
                from semcond_core.reasoning import ReasoningConfig, ReasoningModule

                torch.manual_seed(0)
                ext = m.extractor
                ext.reasoning = ReasoningModule(ReasoningConfig(
                    texture_dim=int(ext.extractor.descriptor_dim),
                    semantic_dim=int(ext.backbone.out_dim))).to(ext.device).eval().requires_grad_(False)
                info["reasoning_weights"] = ("random-init (timing only): no packaged reasoning checkpoint in "
                                             "semcond_core/weights/; the module is attached so that extraction "
                                             "and matching cost what the real pipeline costs")
            methods[name] = m
        else:
            methods[name] = build_method(name, max_keypoints=max_keypoints, semantic=SEMANTIC, device=device)
    return methods, info


def extraction_ms(name: str, wall_ms: float, timings: dict[str, float]) -> float:
    """Per-image extraction cost charged to the method (LighterGlue: without the retrieval descriptor)."""
    if name != "conditioned":
        return max(0.0, wall_ms - float(timings.get("global", 0.0)))
    return wall_ms


# ----------------------------------------------------------------------------------------------
# one measured point
# ----------------------------------------------------------------------------------------------
def measure_point(methods: dict[str, Any], images: Sequence[tuple[str, np.ndarray]], workdir: Path,
                  progress=None) -> dict[str, dict]:
    """Extract + cache + read back + match all pairs of ``images`` with every method (interleaved).

    Returns per method: ``extract_ms`` (per image), ``cache_write_ms``/``cache_read_ms`` (all images),
    ``match_ms`` (per pair), ``total_ms`` and the median number of matches.
    """
    from semcond_core.mapbundle import FeatureStore

    n = len(images)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    res: dict[str, dict] = {k: {"extract_ms": [], "stages_ms": [], "cache_write_ms": 0.0, "cache_read_ms": 0.0,
                                "match_ms": [], "num_matches": [], "keypoints": []} for k in methods}
    stores = {}
    try:
        for k, m in methods.items():
            path = workdir / f"{k}-{n}.h5"
            path.unlink(missing_ok=True)
            stores[k] = FeatureStore(path, "w")
            stores[k].set_identity(m.identity())
        for name, img in images:
            for k, m in methods.items():
                t0 = time.perf_counter()
                f = m.extract(img)
                t1 = time.perf_counter()
                stores[k].put(name, f)
                t2 = time.perf_counter()
                tm = dict(m.timings)
                res[k]["extract_ms"].append(extraction_ms(k, (t1 - t0) * 1e3, tm))
                res[k]["stages_ms"].append(tm)
                res[k]["cache_write_ms"] += (t2 - t1) * 1e3
                res[k]["keypoints"].append(len(f))
            if progress is not None:
                progress.update(1)
        feats: dict[str, list] = {}
        for k in methods:
            t0 = time.perf_counter()
            feats[k] = [stores[k].get(name) for name, _ in images]
            res[k]["cache_read_ms"] = (time.perf_counter() - t0) * 1e3
        for i, j in pairs:
            for k, m in methods.items():
                t0 = time.perf_counter()
                mt = m.match(feats[k][i], feats[k][j])
                res[k]["match_ms"].append((time.perf_counter() - t0) * 1e3)
                res[k]["num_matches"].append(len(mt))
            if progress is not None:
                progress.update(1)
    finally:
        for s in stores.values():
            s.close()
        for k in methods:
            (workdir / f"{k}-{n}.h5").unlink(missing_ok=True)
    out = {}
    for k, r in res.items():
        stage_names = sorted({s for d in r["stages_ms"] for s in d})
        total = sum(r["extract_ms"]) + r["cache_write_ms"] + r["cache_read_ms"] + sum(r["match_ms"])
        out[k] = {
            "total_ms": round(total, 2),
            "total_s": round(total / 1e3, 4),
            "extract_ms_sum": round(sum(r["extract_ms"]), 2),
            "match_ms_sum": round(sum(r["match_ms"]), 2),
            "cache_write_ms": round(r["cache_write_ms"], 2),
            "cache_read_ms": round(r["cache_read_ms"], 2),
            "extract_ms_per_image_median": round(float(np.median(r["extract_ms"])), 3),
            "extract_ms_per_image_mean": round(float(np.mean(r["extract_ms"])), 3),
            "extract_stages_ms_median": {s: round(float(np.median([d.get(s, 0.0) for d in r["stages_ms"]])), 3)
                                         for s in stage_names},
            "match_ms_per_pair_median": round(float(np.median(r["match_ms"])), 3) if r["match_ms"] else None,
            "match_ms_per_pair_mean": round(float(np.mean(r["match_ms"])), 3) if r["match_ms"] else None,
            "keypoints_median": int(np.median(r["keypoints"])) if r["keypoints"] else 0,
            "num_matches_median": int(np.median(r["num_matches"])) if r["num_matches"] else 0,
            "samples": {"extract_ms": [round(v, 2) for v in r["extract_ms"]],
                        "match_ms": [round(v, 2) for v in r["match_ms"]]},
        }
    return out


# ----------------------------------------------------------------------------------------------
# model
# ----------------------------------------------------------------------------------------------
def num_pairs(n: int | np.ndarray) -> Any:
    return n * (n - 1) // 2


def fit_model(ns: Sequence[int], totals_ms: Sequence[float]) -> tuple[float, float]:
    """Least-squares (e, m) of ``total = N·e + N(N−1)/2·m`` (non-negative; ms per image, ms per pair)."""
    n = np.asarray(ns, np.float64)
    y = np.asarray(totals_ms, np.float64)
    A = np.stack([n, n * (n - 1) / 2.0], axis=1)
    if len(n) >= 2:
        (e, m), *_ = np.linalg.lstsq(A, y, rcond=None)
        if e >= 0 and m >= 0:
            return float(e), float(m)
    # one point, or the unconstrained fit went negative: best single-parameter fit
    cands = []
    for col in (0, 1):
        a = A[:, col]
        c = float(a @ y / (a @ a)) if a @ a > 0 else 0.0
        cands.append((float(np.sum((A[:, col] * c - y) ** 2)), col, max(c, 0.0)))
    _, col, c = min(cands)
    return (c, 0.0) if col == 0 else (0.0, c)


def model_total_ms(n: int | np.ndarray, e: float, m: float) -> Any:
    n = np.asarray(n, np.float64)
    return n * e + n * (n - 1) / 2.0 * m


def crossover(e_c: float, m_c: float, e_l: float, m_l: float, n_max: int = 100) -> dict[str, Any]:
    """Smallest integer N ≥ 2 with conditioned total < LighterGlue total, and the continuous solution of
    ``N·Δe = N(N−1)/2·Δm`` (``N* = 1 + 2Δe/Δm``, Δe = e_c − e_l, Δm = m_l − m_c)."""
    ns = np.arange(2, max(n_max, 2) + 1)
    cheaper = model_total_ms(ns, e_c, m_c) < model_total_ms(ns, e_l, m_l)
    n_int = int(ns[np.argmax(cheaper)]) if cheaper.any() else None
    de, dm = e_c - e_l, m_l - m_c
    if dm > 0:
        n_cont = 1.0 + 2.0 * de / dm
    else:
        n_cont = math.inf if de > 0 or dm < 0 else None
    return {"crossover_n": n_int, "crossover_n_continuous": None if n_cont is None or not math.isfinite(n_cont)
            else round(float(n_cont), 3)}


def per_item_model(measured: list[dict], method: str) -> dict[str, float]:
    """(e, m) from the per-item samples pooled over every measured N: e = median extraction ms per image +
    the caching cost per image (write + read, mean), m = median matching ms per pair. Medians, because a
    neighbour on a shared machine adds spikes that are not the method's cost."""
    ext = [v for r in measured for v in r[method]["samples"]["extract_ms"]]
    mat = [v for r in measured for v in r[method]["samples"]["match_ms"]]
    n_img = sum(r["n"] for r in measured)
    cache = sum(r[method]["cache_write_ms"] + r[method]["cache_read_ms"] for r in measured) / max(n_img, 1)
    return {"extract_ms_per_image": float(np.median(ext)) + cache if ext else 0.0,
            "match_ms_per_pair": float(np.median(mat)) if mat else 0.0,
            "cache_ms_per_image": cache,
            "extract_ms_per_image_mean": float(np.mean(ext)) + cache if ext else 0.0,
            "match_ms_per_pair_mean": float(np.mean(mat)) if mat else 0.0}


def analyse(measured: list[dict], methods: Sequence[str], model_ns: Sequence[int]) -> dict[str, Any]:
    """Fit, residuals against the measured totals, extrapolated curve, crossover, ratio at the largest N."""
    ns = [r["n"] for r in measured]
    fit: dict[str, Any] = {}
    for k in methods:
        totals = [r[k]["total_ms"] for r in measured]
        pm = per_item_model(measured, k)
        e, m = pm["extract_ms_per_image"], pm["match_ms_per_pair"]
        e_ls, m_ls = fit_model(ns, totals)
        residuals = []
        for n, y in zip(ns, totals):
            yh = float(model_total_ms(n, e, m))
            residuals.append({"n": n, "measured_s": round(y / 1e3, 4), "model_s": round(yh / 1e3, 4),
                              "residual_ms": round(y - yh, 2),
                              "residual_pct": round(100.0 * (y - yh) / y, 2) if y > 0 else None})
        fit[k] = {"extract_ms_per_image": round(e, 3), "match_ms_per_pair": round(m, 4),
                  "cache_ms_per_image": round(pm["cache_ms_per_image"], 3),
                  "residuals": residuals,
                  "max_abs_residual_pct": max((abs(r["residual_pct"]) for r in residuals
                                               if r["residual_pct"] is not None), default=None),
                  "alternatives": {
                      "mean_per_item": {"extract_ms_per_image": round(pm["extract_ms_per_image_mean"], 3),
                                        "match_ms_per_pair": round(pm["match_ms_per_pair_mean"], 4)},
                      "least_squares_on_totals": {"extract_ms_per_image": round(e_ls, 3),
                                                  "match_ms_per_pair": round(m_ls, 4)}}}
    model = {"n": list(model_ns),
             "label": "model: total(N) = N·e + N(N−1)/2·m with e, m the per-item medians measured (fit.*)"}
    for k in methods:
        model[f"{k}_s"] = [round(float(v) / 1e3, 4) for v in
                           model_total_ms(np.asarray(model_ns), fit[k]["extract_ms_per_image"],
                                          fit[k]["match_ms_per_pair"])]
    out: dict[str, Any] = {"fit": fit, "model": model}
    if "conditioned" in methods and "lighterglue" in methods:
        c, g = fit["conditioned"], fit["lighterglue"]
        n_end = int(max(model_ns))
        out.update(crossover(c["extract_ms_per_image"], c["match_ms_per_pair"],
                             g["extract_ms_per_image"], g["match_ms_per_pair"], n_end))
        tc = float(model_total_ms(n_end, c["extract_ms_per_image"], c["match_ms_per_pair"]))
        tl = float(model_total_ms(n_end, g["extract_ms_per_image"], g["match_ms_per_pair"]))
        out["ratio_n"] = n_end
        out[f"ratio_at_{n_end}"] = round(tl / tc, 3) if tc > 0 else None
        out["ratio_definition"] = f"lighterglue total / conditioned total at N = {n_end} (model)"
        cheaper = [r["n"] for r in measured if r["conditioned"]["total_ms"] < r["lighterglue"]["total_ms"]]
        out["measured_crossover_n"] = min(cheaper) if cheaper else None
        out["measured_ratios"] = [{"n": r["n"], "lighterglue_over_conditioned":
                                   round(r["lighterglue"]["total_ms"] / r["conditioned"]["total_ms"], 3)}
                                  for r in measured]
    return out


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------
def warm_up(methods: dict[str, Any], img: np.ndarray) -> None:
    """First calls (allocations, lazy init) are not part of the measurement."""
    for m in methods.values():
        f = m.extract(img)
        m.match(f, f)


def run_benchmark(config: SfmBenchConfig = SfmBenchConfig(), images: list | None = None,
                  source: str | None = None) -> dict[str, Any]:
    from tqdm import tqdm

    ns = sorted(set(int(n) for n in config.ns))
    if ns[0] < 2:
        raise ValueError("every measured N must be >= 2")
    if images is None:
        images, source = load_images(max(ns), config.image_size)
    if len(images) < max(ns):
        raise ValueError(f"{len(images)} images given, N up to {max(ns)} requested")
    methods, info = build_methods(config.methods, config.max_keypoints, config.device)
    warm_up(methods, images[0][1])
    load_before = load_average()
    measured = []
    total_steps = sum(n + num_pairs(n) for n in ns)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="semcond-bench-sfm-") as tmp, \
            tqdm(total=total_steps, desc="bench sfm", unit="step", disable=not config.progress) as bar:
        for n in ns:
            bar.set_description(f"bench sfm N={n}")
            point = measure_point(methods, images[:n], Path(tmp), bar)
            measured.append({"n": n, "pairs": num_pairs(n), "label": "measured", **point})
            log.info("N=%d: %s", n, ", ".join(f"{k} {point[k]['total_s']:.1f} s" for k in methods))
    payload: dict[str, Any] = {
        "benchmark": "sfm",
        "threads": THREADS,
        "images": source,
        "image_size": f"{config.image_size[0]}x{config.image_size[1]}",
        "max_keypoints": config.max_keypoints,
        "methods": {k: methods[k].identity().get("matcher", {}) | {"method": k} for k in methods},
        "measured_n": ns,
        "measured": measured,
        **analyse(measured, list(methods), config.model_ns),
        **info,
        "notes": {
            "measured": "really run: extract each image, write it to features.h5 (FeatureStore), read all back, "
                        "match every pair; methods interleaved image by image and pair by pair",
            "model": "total(N) = N·e + N(N−1)/2·m; e = median extraction ms per image (+ caching per image), "
                     "m = median matching ms per pair, pooled over all measured N; residuals = measured total − "
                     "model; fit.*.alternatives gives the per-item means and a least-squares fit to the totals",
            "lighterglue_extraction": "XFeat only: the method's global retrieval descriptor (semantic backbone) "
                                      "is subtracted, a plain XFeat + LighterGlue SfM front end has none",
            "conditioned_extraction": "XFeat + EfficientNet-Lite0 (+ global descriptor pooled from it) + reasoning",
        },
        "load_average": {"before": load_before, "end": load_average(),
                         "note": "1/5/15-min load averages (above the core count: other processes competed)"},
        "bench_wall_s": round(time.perf_counter() - t_start, 1),
    }
    return payload


def plot(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"conditioned": "tab:blue", "lighterglue": "tab:red"}
    labels = {"conditioned": "conditioned (XFeat + semantics + reasoning, MNN)", "lighterglue": "XFeat + LighterGlue"}
    fig, ax = plt.subplots(figsize=(6.6, 4.6))
    model = payload["model"]
    for k in payload["methods"]:
        c = colours.get(k, None)
        ax.plot(model["n"], model[f"{k}_s"], "-", color=c, lw=1.6, label=f"{labels.get(k, k)} — model")
        xs = [r["n"] for r in payload["measured"]]
        ys = [r[k]["total_s"] for r in payload["measured"]]
        ax.plot(xs, ys, "o", color=c, ms=7, mfc="none", mew=1.8, label=f"{labels.get(k, k)} — measured")
    n_x = payload.get("crossover_n")
    if n_x is not None:
        ax.axvline(n_x, color="0.5", ls=":", lw=1)
        ax.text(n_x, 0.03, f" crossover N={n_x} (model)", transform=ax.get_xaxis_transform(), fontsize=8,
                color="0.3", va="bottom")
    n_r = payload.get("ratio_n")
    if n_r is not None and payload.get(f"ratio_at_{n_r}") is not None:
        ax.set_title(f"all-pairs matching of N images, {payload['image_size']}, {payload['max_keypoints']} kp; "
                     f"N={n_r}: LighterGlue / conditioned = {payload[f'ratio_at_{n_r}']:.1f}×", fontsize=8)
    if str(payload.get("reasoning_weights", "")).startswith("random"):
        ax.text(0.01, 0.99, "reasoning: random-init weights (timing only, no packaged checkpoint)",
                transform=ax.transAxes, ha="left", va="top", fontsize=7, color="0.4")
    ax.set_yscale("log")
    ax.set_xlabel("N images (extract + cache + match all N(N−1)/2 pairs)")
    ax.set_ylabel("total time (s)")
    m = payload.get("machine") or machine_info()
    ax.text(0.99, 0.01, f"{m.get('cpu_model', '')}, {payload.get('threads', THREADS)} threads", transform=ax.transAxes,
            ha="right", va="bottom", fontsize=7, color="0.4")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right", bbox_to_anchor=(1.0, 0.05))
    fig.tight_layout()
    return save_figure(fig, path)


def run(args: argparse.Namespace) -> int:
    omp = passive_omp_wait()          # before torch is loaded (see benchmarks.common.passive_omp_wait)
    set_threads(THREADS)
    quick = bool(getattr(args, "quick", False))
    config = SfmBenchConfig(ns=QUICK_N if quick else MEASURED_N)
    payload = run_benchmark(config)
    payload["quick"] = quick
    payload["openmp"] = omp
    payload["machine"] = machine_info()
    write_json(args.json, payload)
    if getattr(args, "plot", None):
        plot(payload, args.plot)
    n_r = payload.get("ratio_n")
    log.info("sfm: crossover N = %s, ratio at N = %s: %s", payload.get("crossover_n"), n_r,
             payload.get(f"ratio_at_{n_r}"))
    return 0
