"""Inference runtime of a method's CNNs on the CPU: torch eager, or OpenVINO when installed (issue #12).

:func:`accelerate` routes networks of a built method that support it (``set_runtime``: the
EfficientNet-Lite0 backbone prefix — in the conditioned extractor and in the global describer of the other
methods — and XFeat's network) through :mod:`semcond_core.semantic.openvino_runtime`. ``auto`` applies it
to both networks (semantic backbone: 2.98× on its stage at load 1–3, ``bench latency``'s
``stages_before_after.semantic_runtime``; XFeat in f32: 2.25×, 84 → 37.5 ms at 640×480, load 1.5–2,
``stages_before_after.texture_openvino_f32`` of ``benchmarks/results/latency_quiet_torch_xfeat.json``; poses
identical to torch's on fountain-P11 and llff-fern). Under heavy load from many multi-threaded processes
(load 19–21) an earlier run measured OpenVINO *slower* on XFeat (395 vs 119 ms); ``runtime=torch`` is the
switch for such machines.

Precision per network (:func:`network_precisions`, session 10):

* **XFeat runs OpenVINO f32 under ``auto`` whatever ``precision`` says**: OpenVINO's bf16 XFeat cost one
  fern query its 5 cm recall (``dev_localization_runtime.json``), and torch bf16 autocast — what ``auto``
  ran for ``precision="bf16"`` before — is slower than OpenVINO f32 on this CPU (whole extraction 81.1 vs
  54.9 ms in one process, ``benchmarks/results/extract_precision_session10.json``; XFeat alone 50.8 vs
  28.9 ms, ``stages_session10_extract.json``). So ``precision="bf16"`` keeps fp32's keypoints and texture
  descriptors. ``runtime="openvino"`` still runs XFeat in ``precision``.
* **The semantic backbone** follows ``semantic_precision``: ``auto`` (default) = OpenVINO bf16 on CPUs with
  native bf16 (:func:`native_bf16`: AMX or AVX512-BF16), else ``precision`` as before; ``fp32`` forces f32,
  ``bf16`` forces bf16. Its map is only sampled at the keypoints (stride 8/16) and enters the product
  similarity. Measured: backbone 23.7 → 16.6 ms, extraction 62.3 → 52.3 ms (×0.855 per frame); at 25,600
  keypoints of the Herz-Jesus dev pairs the semantic descriptors' cosine to f32 is 0.99964 median / 0.9938
  min (``extract_precision_session10_accuracy.json``; tested per map cell against torch f32:
  ``BF16_COSINE_MIN``), ~2 % of the product-MNN matches per pair change, and dev localization is within
  the RANSAC-seed noise on all five dev scenes (``dev_localization_session10_*.json``, README "CNN precision").

The features equal torch's within that module's tested tolerance in f32, so maps and identities do not
depend on the runtime. The localizer (and so the node) uses ``runtime="auto"`` by default; library users
get torch unless they ask.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from .errors import InputError

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "openvino")
SEMANTIC_PRECISIONS = ("auto", "fp32", "bf16")
#: CPU flags (Linux ``/proc/cpuinfo``) of a native bf16 path: AMX tiles or AVX512-BF16 dot products
NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
#: min cosine of the bf16 semantic map against torch f32, per map cell (tested; measured min 0.990, median
#: 0.9992 on the synthetic 640×480 frame; 0.9938 / 0.99964 at real keypoints)
BF16_COSINE_MIN = 0.98


def cpu_flags(path: str | Path = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags (empty where ``/proc/cpuinfo`` cannot be read, e.g. not Linux)."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def native_bf16(flags: Iterable[str] | None = None) -> bool:
    """Whether the CPU computes bf16 natively (AMX or AVX512-BF16); elsewhere bf16 is emulated and slower."""
    have = cpu_flags() if flags is None else frozenset(flags)
    return any(f in have for f in NATIVE_BF16_FLAGS)


@dataclass(frozen=True)
class NetworkPrecisions:
    """The precision each CNN runs with on OpenVINO (``fp32`` | ``bf16``)."""

    texture: str
    semantic: str


def check_semantic_precision(value: str) -> str:
    """``value`` if it is a valid ``semantic_precision``, else :class:`InputError` (one line)."""
    if value not in SEMANTIC_PRECISIONS:
        raise InputError(f"semantic_precision must be one of {', '.join(SEMANTIC_PRECISIONS)}, got {value!r}")
    return value


def network_precisions(runtime: str, precision: str, semantic_precision: str = "auto",
                       flags: Iterable[str] | None = None) -> NetworkPrecisions:
    """Per-network OpenVINO precision for ``runtime`` (``auto`` | ``openvino``) and the method's
    ``precision`` (module doc)."""
    check_semantic_precision(semantic_precision)
    base = "fp32" if precision == "fp32" else "bf16"
    texture = "fp32" if runtime == "auto" else base
    if semantic_precision == "auto":
        semantic = "bf16" if native_bf16(flags) else base
    else:
        semantic = semantic_precision
    return NetworkPrecisions(texture=texture, semantic=semantic)


def _networks(method: Any) -> list[Any]:
    found: list[Any] = []
    ext = getattr(method, "extractor", None)
    for obj in (ext, getattr(ext, "extractor", None), getattr(ext, "backbone", None),
                getattr(getattr(method, "global_describer", None), "backbone", None)):
        if obj is not None and hasattr(obj, "set_runtime") and all(obj is not f for f in found):
            found.append(obj)
    return found


def accelerate(method: Any, runtime: str = "auto", semantic_precision: str = "auto") -> str:
    """Apply ``runtime`` to ``method``'s networks; returns what they run with: ``torch``, ``openvino`` or
    ``openvino (partly)``. ``auto`` and ``openvino``: both networks on OpenVINO — on the CPU when importable,
    else torch (logged) — at :func:`network_precisions`."""
    if runtime not in RUNTIMES:
        raise InputError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    precision = getattr(getattr(method, "extractor", None), "precision", None) or \
        getattr(method, "precision", "fp32")
    chosen = network_precisions(runtime, precision, semantic_precision)
    nets = _networks(method)
    device = getattr(method, "device", None)
    if runtime == "torch" or not nets or getattr(device, "type", "cpu") != "cpu":
        return "torch"
    from .semantic.openvino_runtime import enable

    ok = [enable(n, chosen.semantic if hasattr(n, "layer_table") else chosen.texture) for n in nets]
    used = "openvino" if all(ok) else ("openvino (partly)" if any(ok) else "torch")
    if used == "torch" and runtime == "openvino":
        log.warning("runtime openvino requested but not available (pip install openvino): using torch")
    else:
        log.info("CNN runtime: %s (%d networks; texture %s, semantic %s)", used, len(nets), chosen.texture,
                 chosen.semantic)
    return used
