"""Inference runtime of a method's CNNs on the CPU: torch eager, or OpenVINO when installed (issue #12).

:func:`accelerate` routes networks of a built method that support it (``set_runtime``: the
EfficientNet-Lite0 backbone prefix — in the conditioned extractor and in the global describer of the other
methods — and XFeat's network) through :mod:`semcond_core.semantic.openvino_runtime`. ``auto`` (and
``openvino``) apply it to every such network; ``bench latency``'s ``stages_before_after`` measures each
stage torch vs OpenVINO in the same run (``semantic_runtime``, ``texture``). History: XFeat was first left
on torch (0.69× at load 8–18 in an early run); with the separable NMS max filter (``extract/xfeat.py``) and
OpenVINO 2026.4 its network runs 3× faster on a quiet machine (64 → 21 ms at 640×480, f32) and on par at
load 8, so it is included. The features equal torch's within that module's tested tolerance in f32, so
maps and identities do not depend on it. The localizer (and so the node) uses ``runtime="auto"`` by
default; library users get torch unless they ask. ``precision="bf16"`` runs the networks with OpenVINO's
bf16 inference precision (keypoints may differ slightly from f32: measured by localization accuracy).
"""
from __future__ import annotations

import logging
from typing import Any

from .errors import InputError

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "openvino")


def _networks(method: Any) -> list[Any]:
    found: list[Any] = []
    ext = getattr(method, "extractor", None)
    for obj in (ext, getattr(ext, "extractor", None), getattr(ext, "backbone", None),
                getattr(getattr(method, "global_describer", None), "backbone", None)):
        if obj is not None and hasattr(obj, "set_runtime") and all(obj is not f for f in found):
            found.append(obj)
    return found


def accelerate(method: Any, runtime: str = "auto") -> str:
    """Apply ``runtime`` to ``method``'s networks; returns what they run with: ``torch``, ``openvino`` or
    ``openvino (partly)``. ``auto`` / ``openvino``: OpenVINO for every network that supports it — on the CPU
    when importable, else torch (logged; a warning when ``openvino`` was asked for)."""
    if runtime not in RUNTIMES:
        raise InputError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    nets = _networks(method)
    device = getattr(method, "device", None)
    if runtime == "torch" or not nets or getattr(device, "type", "cpu") != "cpu":
        return "torch"
    from .semantic.openvino_runtime import enable

    precision = getattr(getattr(method, "extractor", None), "precision", None) or \
        getattr(method, "precision", "fp32")
    ok = [enable(n, precision) for n in nets]
    used = "openvino" if all(ok) else ("openvino (partly)" if any(ok) else "torch")
    if used == "torch" and runtime == "openvino":
        log.warning("runtime openvino requested but not available (pip install openvino): using torch")
    else:
        log.info("CNN runtime: %s (%d networks, %s)", used, len(nets), precision)
    return used
