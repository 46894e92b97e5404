"""Inference runtime of a method's CNNs on the CPU: torch eager, or OpenVINO when installed (issue #12).

:func:`accelerate` routes networks of a built method that support it (``set_runtime``: the
EfficientNet-Lite0 backbone prefix — in the conditioned extractor and in the global describer of the other
methods — and XFeat's network) through :mod:`semcond_core.semantic.openvino_runtime`. ``auto`` applies it
to the semantic backbone always (2.98× on its stage at load 1–3, ``bench latency``'s
``stages_before_after.semantic_runtime``; 3.9× at load 1.5–2) and to XFeat in fp32 (2.25× on its stage,
84 → 37.5 ms at 640×480 in the same run, load 1.5–2, ``stages_before_after.texture_openvino_f32`` of
``benchmarks/results/latency_quiet_torch_xfeat.json``; poses
identical to torch's on fountain-P11 and llff-fern). Under heavy load from many multi-threaded processes
(load 19–21) an earlier run measured OpenVINO *slower* on XFeat (395 vs 119 ms); ``runtime=torch`` is the
switch for such machines. With ``precision="bf16"`` XFeat stays on torch (autocast) under ``auto``, since
OpenVINO's bf16 XFeat cost one fern query its 5 cm recall; ``openvino`` applies it to every network.
The features equal torch's within that module's tested tolerance in f32, so maps and identities do not depend on it. The localizer (and so the node) uses ``runtime="auto"`` by default; library
users get torch unless they ask. ``precision="bf16"`` runs the networks with OpenVINO's bf16 inference
precision (keypoints may differ slightly from f32: measured by localization accuracy).
"""
from __future__ import annotations

import logging
from typing import Any

from .errors import InputError

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "openvino")


def _networks(method: Any, everything: bool) -> list[Any]:
    found: list[Any] = []
    ext = getattr(method, "extractor", None)
    for obj in (ext, getattr(ext, "extractor", None), getattr(ext, "backbone", None),
                getattr(getattr(method, "global_describer", None), "backbone", None)):
        if obj is not None and hasattr(obj, "set_runtime") and all(obj is not f for f in found) and \
                (everything or hasattr(obj, "layer_table")):   # else the semantic backbone only
            found.append(obj)
    return found


def accelerate(method: Any, runtime: str = "auto") -> str:
    """Apply ``runtime`` to ``method``'s networks; returns what they run with: ``torch``, ``openvino`` or
    ``openvino (partly)``. ``auto``: OpenVINO for the semantic backbone, and for XFeat in fp32; ``openvino``: for every network — on
    the CPU when importable, else torch (logged)."""
    if runtime not in RUNTIMES:
        raise InputError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    precision = getattr(getattr(method, "extractor", None), "precision", None) or \
        getattr(method, "precision", "fp32")
    nets = _networks(method, everything=runtime == "openvino" or (runtime == "auto" and precision == "fp32"))
    device = getattr(method, "device", None)
    if runtime == "torch" or not nets or getattr(device, "type", "cpu") != "cpu":
        return "torch"
    from .semantic.openvino_runtime import enable

    ok = [enable(n, precision) for n in nets]
    used = "openvino" if all(ok) else ("openvino (partly)" if any(ok) else "torch")
    if used == "torch" and runtime == "openvino":
        log.warning("runtime openvino requested but not available (pip install openvino): using torch")
    else:
        log.info("CNN runtime: %s (%d networks, %s)", used, len(nets), precision)
    return used
