"""OpenVINO CPU compile knobs for the node's two networks (issue #12, fourth round), measured in one process.

For each network the localizer runs through OpenVINO (XFeat's network, the EfficientNet-Lite0 prefix) and
each input shape the node compiled, the cached IR is compiled again with every setting of
:data:`KNOBS` (the runtime's own setting ``default`` first: ``INFERENCE_NUM_THREADS`` = torch's threads,
f32) and the compiled models are timed round-robin on the same random input
(:func:`benchmarks.common.time_interleaved`), outputs compared with ``default``'s. A knob would be kept only
if it measured ≥ ``KEEP_SPEEDUP`` faster in this same run with equal outputs. ``layout`` (session 10,
:func:`measure_layout`): both networks one after the other on the runtime's threads vs at the same time on one
thread each (pinned and unpinned). JSON: ``benchmarks/results/openvino_knobs.json`` (session 10:
``openvino_knobs_session10*.json``).

    python -m benchmarks.bench_openvino_knobs [--json OUT] [--repeats N]
"""
from __future__ import annotations

import argparse
import logging
from typing import Any

import numpy as np

from benchmarks.common import load_average, machine_info, time_interleaved, write_json

log = logging.getLogger(__name__)

#: extra compile properties per variant (on top of the runtime's threads and precision)
KNOBS: dict[str, dict[str, Any]] = {
    "default": {},
    "hint_latency": {"PERFORMANCE_HINT": "LATENCY"},
    "num_streams_1": {"NUM_STREAMS": 1},
    "no_cpu_pinning": {"ENABLE_CPU_PINNING": False},
    "hint_latency_no_pinning": {"PERFORMANCE_HINT": "LATENCY", "ENABLE_CPU_PINNING": False},
    "one_thread": {"INFERENCE_NUM_THREADS": 1},
    "core_type_any": {"SCHEDULING_CORE_TYPE": "ANY_CORE"},
    "core_type_pcore": {"SCHEDULING_CORE_TYPE": "PCORE_ONLY"},
}

#: what the compiled models report (the default already runs one stream, pinned, on torch's threads)
PROPERTIES = ("PERFORMANCE_HINT", "NUM_STREAMS", "INFERENCE_NUM_THREADS", "ENABLE_CPU_PINNING", "SCHEDULING_CORE_TYPE")
#: a knob counts as faster from this same-run speed-up on: ``num_streams_1`` compiles to the default's very
#: properties (see ``effective_properties``), and its "speed-up" — pure noise — reached 1.06× on this shared
#: 2-core machine
KEEP_SPEEDUP = 1.10


def _runtimes(method: Any) -> dict[str, Any]:
    ext = method.extractor
    out = {}
    for name, module in (("xfeat", getattr(ext, "extractor", None)), ("effnet", getattr(ext, "backbone", None))):
        rt = getattr(module, "_runtime", None)
        if rt is not None and hasattr(rt, "ir_path"):
            out[name] = rt
    return out


def measure(runtime: Any, shape: tuple[int, ...], repeats: int) -> dict[str, Any]:
    core = runtime.core
    model = core.read_model(str(runtime.ir_path(shape)))
    base = {"INFERENCE_NUM_THREADS": runtime.threads, "INFERENCE_PRECISION_HINT": runtime.hint}
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    compiled = {k: core.compile_model(model, "CPU", {**base, **v}) for k, v in KNOBS.items()}
    ref = [np.array(v) for v in compiled["default"](x).values()]
    equal = {k: all(np.array_equal(a, np.array(b)) for a, b in zip(ref, c(x).values())) for k, c in compiled.items()}
    t = time_interleaved({k: (lambda c=c: c(x)) for k, c in compiled.items()}, repeats=repeats, warmup=2)
    d = t["default"].median_ms
    return {"shape": list(shape), "median_ms": {k: round(v.median_ms, 2) for k, v in t.items()},
            "p95_ms": {k: round(v.p95_ms, 2) for k, v in t.items()},
            "speedup_vs_default": {k: round(d / v.median_ms, 3) for k, v in t.items()},
            "outputs_equal_default": equal,
            "effective_properties": {k: {p: str(c.get_property(p)) for p in PROPERTIES} for k, c in compiled.items()},
            "faster": [k for k, v in t.items() if k != "default" and d / v.median_ms >= KEEP_SPEEDUP and equal[k]]}


def measure_layout(rts: dict[str, Any], repeats: int) -> dict[str, Any]:
    """The two networks' thread layout on the node's shapes (session 10): one after the other, each on the
    runtime's threads (``sequential``, what the extractor does) vs both at once, each compiled with one
    thread (``concurrent_1_thread``: the semantic request started asynchronously, XFeat's run meanwhile; also
    with CPU pinning off, ``_unpinned``, so the two one-thread models need not share a pinned core)."""
    (xf, xs), (se, ss) = [(rts[n], rts[n].shapes[0]) for n in ("xfeat", "effnet")]
    rng = np.random.default_rng(0)
    xx, xe = rng.random(xs, dtype=np.float32), rng.random(ss, dtype=np.float32)

    def compiled(rt: Any, shape: tuple[int, ...], threads: int, pin: bool = True) -> Any:
        return rt.core.compile_model(rt.core.read_model(str(rt.ir_path(shape))), "CPU",
                                     {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": rt.hint,
                                      **({} if pin else {"ENABLE_CPU_PINNING": False})})

    req = {k: compiled(*v).create_infer_request() for k, v in
           {"x2": (xf, xs, xf.threads), "s2": (se, ss, se.threads), "x1": (xf, xs, 1), "s1": (se, ss, 1),
            "x1u": (xf, xs, 1, False), "s1u": (se, ss, 1, False)}.items()}

    def sequential() -> None:
        req["x2"].infer([xx])
        req["s2"].infer([xe])

    def concurrent(suffix: str) -> Any:
        def fn() -> None:
            req["s1" + suffix].start_async([xe])
            req["x1" + suffix].infer([xx])
            req["s1" + suffix].wait()
        return fn

    fns = {"sequential": sequential, "concurrent_1_thread": concurrent(""),
           "concurrent_1_thread_unpinned": concurrent("u")}
    for fn in fns.values():
        fn()
    equal = all(np.array_equal(a.data, b.data) for p, q in (("x2", "x1"), ("s2", "s1"), ("x2", "x1u"), ("s2", "s1u"))
                for a, b in zip(req[p].output_tensors, req[q].output_tensors))
    t = time_interleaved(fns, repeats=repeats, warmup=2)
    seq = t["sequential"].median_ms
    return {"median_ms": {k: round(v.median_ms, 2) for k, v in t.items()},
            "p95_ms": {k: round(v.p95_ms, 2) for k, v in t.items()},
            "speedup_vs_sequential": {k: round(seq / v.median_ms, 3) for k, v in t.items()},
            "outputs_equal": bool(equal), "precisions": {"xfeat": xf.hint, "effnet": se.hint}}


def run_benchmark(keypoints: int = 1024, repeats: int = 30) -> dict[str, Any]:
    from benchmarks.bench_latency import SCENE, ensure_map
    from semcond_core.datasets import load_dataset
    from semcond_core.localization import Localizer, LocalizerConfig

    before = load_average()
    loc = Localizer.from_map(ensure_map(SCENE, keypoints, progress=False),
                             LocalizerConfig(device="cpu", max_keypoints=keypoints))
    try:
        loc.extract(load_dataset(SCENE, "test").images[0].load_image())   # compiles the node's shapes
        rts = _runtimes(loc.method)
        rows = {name: [measure(rt, s, repeats) for s in rt.shapes] for name, rt in rts.items()}
        layout = measure_layout(rts, repeats) if {"xfeat", "effnet"} <= set(rts) else None
    finally:
        loc.bundle.close()
    return {"benchmark": "openvino_knobs", "scene": SCENE, "keypoints": keypoints, "repeats": repeats,
            "knobs": KNOBS, "networks": rows, "layout": layout, "load_average_before": before, "load_average_after": load_average(),
            "machine": machine_info()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="benchmarks/results/openvino_knobs.json")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    payload = run_benchmark(repeats=args.repeats)
    write_json(args.json, payload)
    for name, rows in payload["networks"].items():
        for r in rows:
            log.info("%s %s: %s (faster than default: %s)", name, r["shape"], r["median_ms"], r["faster"] or "none")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
