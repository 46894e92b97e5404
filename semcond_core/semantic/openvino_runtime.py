"""OpenVINO (PyPI ``openvino``) runtime for the EfficientNet-Lite0 network prefix on the CPU (issue #12).

Kept because it pays: on this project's 2-core CPU the semantic stage runs ≥ 1.5× faster than torch eager
(``bench latency``'s ``stages_before_after.semantic_runtime``), with outputs equal to torch within
``TOLERANCE`` in f32 (tested). Torch stays the fallback whenever ``openvino`` is not importable, the device
is not the CPU, or a conversion fails — the features are the same either way, so the map identity does
not depend on the runtime.

Only networks run here: the backbone's convolutional prefix (stem → the deepest used block → per-layer L2
normalisation and the stride-8 concatenation; resizing and normalisation stay in torch) and XFeat's network
(detection, NMS, top-k and sampling stay in torch). One compiled model per input shape,
converted on first use (torch tracing, tens of seconds) and saved as OpenVINO IR under the cache dir
(``$SEMCOND_CACHE`` or ``~/.cache/semcond``, ``openvino/``), so later processes only compile (~1 s).
``precision`` bf16/fp16 → OpenVINO's bf16 inference precision; fp32 → f32.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

log = logging.getLogger(__name__)

#: max |openvino − torch| on the backbone's L2-normalised output in f32 (tested)
TOLERANCE = 1e-4


def available() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def cache_dir() -> Path:
    root = os.environ.get("SEMCOND_CACHE") or str(Path.home() / ".cache" / "semcond")
    return Path(root) / "openvino"


class _Prefix(torch.nn.Module):
    """The part of EfficientNetLite0Backbone.forward after resize + normalisation (traceable)."""

    def __init__(self, backbone: Any) -> None:
        super().__init__()
        self.net = backbone.net
        self.wanted = {idx: name for name, (idx, _, _) in backbone.layer_table().items()}
        self.last = backbone._last
        self.layers = backbone.layers

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        net = self.net
        x = net._swish(net._bn0(net._conv_stem(x)))
        feats = {}
        for i, block in enumerate(net._blocks[: min(self.last, 15) + 1]):
            x = block(x)
            if i in self.wanted:
                feats[self.wanted[i]] = x
        if self.last == 16:
            feats["head"] = net._swish(net._bn1(net._conv_head(x)))
        if len(self.layers) == 1:
            return feats[self.layers[0]]
        size = feats[self.layers[0]].shape[-2:]
        maps = [F.normalize(F.interpolate(feats[n], size, mode="bilinear", align_corners=False)
                            if feats[n].shape[-2:] != size else feats[n], dim=1) for n in self.layers]
        return torch.cat(maps, dim=1)


class OpenVinoModule:
    """Callable: a float CPU tensor → ``module``'s output(s) as torch tensors, via OpenVINO; one compiled
    model per input shape (IR cached on disk under ``name`` + a hash of ``identity``)."""

    def __init__(self, module: torch.nn.Module, name: str, identity: Any, precision: str = "fp32",
                 threads: int | None = None) -> None:
        import openvino as ov

        self._ov = ov
        self.core = ov.Core()
        self.module = module
        self.name = name
        self.hint = "f32" if precision == "fp32" else "bf16"
        self.threads = int(threads or torch.get_num_threads())
        self._compiled: dict[tuple[int, ...], Any] = {}
        self._lock = threading.Lock()
        ident = json.dumps(identity, sort_keys=True, default=str)
        self._key = hashlib.sha1(ident.encode()).hexdigest()[:16]

    def ir_path(self, shape: tuple[int, ...]) -> Path:
        """Where the converted model for input ``shape`` is cached (OpenVINO IR ``.xml`` + ``.bin``)."""
        return cache_dir() / f"{self.name}-{self._key}-{'x'.join(map(str, shape))}.xml"

    @property
    def shapes(self) -> list[tuple[int, ...]]:
        """Input shapes compiled so far in this process."""
        return list(self._compiled)

    def _model(self, shape: tuple[int, ...]) -> Any:
        with self._lock:
            c = self._compiled.get(shape)
            if c is not None:
                return c
            path = self.ir_path(shape)
            if path.is_file():
                model = self.core.read_model(str(path))
            else:
                log.info("converting %s to OpenVINO for input %s (once; cached in %s)", self.name, shape,
                         path.parent)
                # tracing warns (TracerWarning) where a size is computed in Python: fixed per input shape, which is
                # why there is one model per shape; the warnings only alarmed users on each new image size
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore", torch.jit.TracerWarning)
                    model = self._ov.convert_model(self.module.eval(), example_input=torch.zeros(shape))
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.stem}.{os.getpid()}.xml")
                self._ov.save_model(model, str(tmp), compress_to_fp16=False)
                os.replace(tmp.with_suffix(".bin"), path.with_suffix(".bin"))
                os.replace(tmp, path)
            c = self.core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": self.threads,
                                                       "INFERENCE_PRECISION_HINT": self.hint})
            self._compiled[shape] = c
            return c

    def __call__(self, x: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        x = x.detach().float().contiguous()
        compiled = self._model(tuple(int(s) for s in x.shape))
        res = compiled(x.numpy())
        outs = tuple(torch.from_numpy(res[o].copy()) for o in compiled.outputs)
        return outs[0] if len(outs) == 1 else outs


def enable(module: Any, precision: str = "fp32") -> bool:
    """Route a backbone's network prefix, or XFeat's network, through OpenVINO when possible (the module's
    ``set_runtime``); False (torch kept) otherwise."""
    if not hasattr(module, "set_runtime") or not available():
        return False
    dev = getattr(module, "device", torch.device("cpu"))
    if torch.device(dev).type != "cpu":
        return False
    try:
        if hasattr(module, "layer_table"):     # EfficientNet-Lite0 backbone
            runtime = OpenVinoModule(_Prefix(module), "effnet", module.identity(), precision)
        else:                                   # XFeat: the network only (detection/NMS stay in torch)
            runtime = OpenVinoModule(module.net, "xfeat", module.identity(), precision)
        module.set_runtime(runtime)
    except Exception as err:  # any OpenVINO problem: torch keeps working
        log.warning("OpenVINO unavailable for %s (%s): using torch", type(module).__name__, err)
        return False
    return True
