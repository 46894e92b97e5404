"""ConditionedExtractor: base extractor + semantic backbone + reasoning module → :class:`Features`.

Per image (DESIGN.md "The method", steps 1–3):

1. *texture*: the base extractor gives keypoints, scores and raw texture descriptors;
2. *semantic*: the frozen backbone gives a dense map; raw semantic descriptors are sampled at the
   keypoints (bicubic) and the map is pooled into the global (retrieval) descriptor;
3. *reasoning*: the trained module turns both into L2-normalised 256-d ``desc_texture``/``desc_semantic``.

Reasoning policy (:func:`resolve_reasoning`): the untrained module is never used silently.
``reasoning=None`` (the default, "best available") uses ``config.checkpoint`` when given, else the packaged
``semcond_core/weights/reasoning_<extractor>_<semantic>.pt`` when one is shipped, else the weight-free
variant — logged once at INFO, never an error. ``reasoning=True`` insists on a checkpoint and raises
:class:`CheckpointError` when there is none. ``reasoning=False`` ("raw", ``--no-reasoning``) returns the
L2-normalised raw descriptors (texture: the base extractor's size, semantic: the backbone's channels); the
product similarity ``(D_t D_tᵀ) ⊙ (D_s D_sᵀ)`` works on those as well.

A keypoint whose raw descriptors are not finite is dropped before reasoning (one NaN key would poison
every attention row). An image without any intensity variation yields no features.
"""
from __future__ import annotations

import importlib.resources
import logging
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import input_identity, load_checkpoint
from .errors import CheckpointError, InputError
from .imageio import to_tensor_rgb
from .types import Features

log = logging.getLogger(__name__)

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
#: border padding of both CNNs in conditioned features: reflection removes the position bias of zero
#: padding (padding.py; measured in benchmarks/bench_position_bias.py, README "Position bias")
DEFAULT_BORDER_PADDING = "reflect"
_FLAT_RANGE = 0.5 / 255.0


def _default_extractor_options() -> dict:
    return {"top_k": 2048, "detection_threshold": 0.0}


@dataclass(frozen=True)
class ConditionedConfig:
    extractor: str = "xfeat"
    extractor_options: dict = field(default_factory=_default_extractor_options)
    semantic: str = "efficientnet_lite0"
    semantic_weights: str | None = None
    semantic_options: dict = field(default_factory=dict)
    checkpoint: str | None = None       # None: the packaged default for (extractor, semantic)
    reasoning: bool | None = None       # None: best available (resolve_reasoning); True: a checkpoint is
                                        # required; False: raw (L2-normalised) descriptors, no learned module
    device: str = "auto"                # cpu | cuda | cuda:N | auto
    precision: str = "fp32"             # fp32 | bf16 | fp16 (fp16 on CUDA only)
    border_padding: str | None = None   # CNN border padding (padding.py); None: DEFAULT_BORDER_PADDING, or
                                        # what a reasoning checkpoint was trained with


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """"auto" → CUDA when available, else CPU; an unavailable CUDA request raises InputError."""
    if isinstance(device, torch.device):
        dev = device
    else:
        name = str(device).strip().lower()
        if name == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        try:
            dev = torch.device(name)
        except RuntimeError as err:
            raise InputError(f"unknown device {device!r}: use cpu, cuda, cuda:N or auto") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} requested but CUDA is not available here: use --device cpu or auto")
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"unsupported device {device!r}: use cpu, cuda, cuda:N or auto")
    return dev


def resolve_precision(precision: str, device: torch.device) -> str:
    """Validate ``precision``; fp16 on CPU falls back to bf16 with a warning."""
    if precision not in PRECISIONS:
        raise InputError(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    if precision == "fp16" and device.type != "cuda":
        log.warning("fp16 autocast needs CUDA; using bf16 on the CPU instead")
        return "bf16"
    return precision


def autocast_context(device: torch.device, precision: str):
    """Autocast for the networks (nothing for fp32)."""
    if precision == "fp32":
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=PRECISIONS[precision])


class StageTimer:
    """Milliseconds per named stage of the last call (CUDA synchronised)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.timings: dict[str, float] = {}

    def reset(self, *stages: str) -> None:
        self.timings = {s: 0.0 for s in stages}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.timings[stage] = self.timings.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3


def extract_one(image: Any, device: torch.device, run: Callable[[torch.Tensor], list[Features]]) -> Features:
    """``run`` (a (B, 3, H, W) batch → features per image) on one image, as :func:`to_tensor_rgb` reads it."""
    batch = to_tensor_rgb(image, device)
    if batch.shape[0] != 1:
        raise InputError(f"extract() takes one image, got a batch of {batch.shape[0]}: use extract_batch()")
    return run(batch)[0]


def extract_by_size(images: Sequence[Any] | torch.Tensor, device: torch.device,
                    run: Callable[[torch.Tensor], list[Features]], timer: StageTimer,
                    stages: Sequence[str]) -> list[Features]:
    """``run`` on several images, those of one size as one batch (results equal single-image calls); ``timer``
    ends with each stage's milliseconds summed over the batches (``stages`` at 0 for no images)."""
    if isinstance(images, torch.Tensor) and images.ndim == 4:
        return run(to_tensor_rgb(images, device))
    tensors = [to_tensor_rgb(im, device) for im in images]
    for i, t in enumerate(tensors):
        if t.shape[0] != 1:
            raise InputError(f"extract_batch(): item {i} is itself a batch of {t.shape[0]} images")
    out: list[Features | None] = [None] * len(tensors)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, t in enumerate(tensors):
        groups.setdefault(tuple(t.shape[-2:]), []).append(i)
    timings: dict[str, float] = {}
    for idx in groups.values():
        for i, f in zip(idx, run(torch.cat([tensors[i] for i in idx]))):
            out[i] = f
        for k, v in timer.timings.items():
            timings[k] = timings.get(k, 0.0) + v
    timer.timings = timings or {s: 0.0 for s in stages}
    return out  # type: ignore[return-value]


def default_checkpoint(extractor: str, semantic: str) -> Path | None:
    """The packaged reasoning checkpoint for (extractor, semantic), or None when not shipped."""
    try:
        res = importlib.resources.files("semcond_core").joinpath("weights", f"reasoning_{extractor}_{semantic}.pt")
    except (ModuleNotFoundError, TypeError):  # pragma: no cover - broken install
        return None
    path = Path(str(res))
    return path if path.is_file() else None


_LOGGED_DEFAULTS: set[tuple[str, str, str]] = set()


def resolve_reasoning(extractor: str, semantic: str, checkpoint: str | None,
                      reasoning: bool | None) -> tuple[bool, str | None]:
    """(use reasoning?, checkpoint path) for the requested policy (module doc).

    ``None`` = best available: the explicit ``checkpoint``, else the packaged one, else the weight-free
    variant (logged once per process at INFO). ``True`` without any checkpoint raises
    :class:`CheckpointError`; ``False`` never loads one (an explicit ``checkpoint`` is then an error)."""
    if reasoning is False:
        if checkpoint:
            raise CheckpointError(f"--checkpoint {checkpoint} and --no-reasoning contradict each other: pass one")
        return False, None
    if checkpoint:
        return True, str(checkpoint)
    packaged = default_checkpoint(extractor, semantic)
    if packaged is not None:
        choice, found = (True, str(packaged))
    elif reasoning:
        raise CheckpointError(f"no reasoning checkpoint for ({extractor}, {semantic}): "
                              "pass --checkpoint PATH or --no-reasoning")
    else:
        choice, found = (False, None)
    key = (extractor, semantic, found or "")
    if key not in _LOGGED_DEFAULTS:
        _LOGGED_DEFAULTS.add(key)
        if found:
            log.info("conditioned method: packaged reasoning checkpoint %s for (%s, %s)", found, extractor, semantic)
        else:
            log.info("conditioned method: no packaged reasoning checkpoint for (%s, %s), using the weight-free "
                     "variant (raw descriptors; --checkpoint PATH to use a trained module)", extractor, semantic)
    return choice, found


def _with_padding(options: dict, cls: Any, padding: str | None, trained_on: dict | None, section: str) -> dict:
    """``options`` plus the border padding for a network that takes one (explicit options win): the
    requested one, else what the reasoning checkpoint's inputs had (absent = "zeros"), else the default."""
    opts = dict(options)
    if cls is None or not getattr(cls, "pads_borders", False) or "padding" in opts:
        return opts
    if padding is None:
        padding = ((trained_on.get(section) or {}).get("padding", "zeros") if trained_on is not None
                   else DEFAULT_BORDER_PADDING)
    opts["padding"] = padding
    return opts


def _with_trained_scale(options: dict, trained_on: dict) -> dict:
    """``options`` with the semantic input ``scale`` of a checkpoint's training features (absent = none)."""
    opts = {k: v for k, v in options.items() if k != "scale"}
    scale = (trained_on.get("semantic") or {}).get("scale")
    if scale is not None:
        opts["scale"] = scale
    return opts


def _normalize(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x.float(), dim=-1)


class ConditionedExtractor:
    """Semantically conditioned features of single images (nothing here needs the other image)."""

    def __init__(self, config: ConditionedConfig = ConditionedConfig()) -> None:
        from .extract import build_extractor
        from .semantic import build_backbone

        self.config = config
        self.device = resolve_device(config.device)
        self.precision = resolve_precision(config.precision, self.device)
        use, found = resolve_reasoning(config.extractor, config.semantic, config.checkpoint, config.reasoning)
        path = Path(found) if use and found else None
        if path is not None:  # fail before loading any network
            if not path.is_file():
                raise CheckpointError(f"reasoning checkpoint {path} does not exist "
                                      "(pass an existing file to --checkpoint, or --no-reasoning)")
        from .checkpoint import read_checkpoint
        from .extract import EXTRACTORS
        from .semantic import BACKBONES

        trained_on = read_checkpoint(path)["identity"] if path is not None else None
        ext_opts = _with_padding(config.extractor_options, EXTRACTORS.get(config.extractor), config.border_padding,
                                 trained_on, "extractor")
        sem_opts = _with_padding(config.semantic_options, BACKBONES.get(config.semantic), config.border_padding,
                                 trained_on, "semantic")
        if trained_on is not None:  # the backbone's input scale is the one the checkpoint was trained with
            sem_opts = _with_trained_scale(sem_opts, trained_on)
        self.extractor = build_extractor(config.extractor, **ext_opts).to(self.device).eval()
        self.backbone = build_backbone(config.semantic, weights=config.semantic_weights, **sem_opts).to(self.device).eval()
        self.reasoning = None
        self.checkpoint_path: Path | None = None
        self.checkpoint_sha256 = "none"
        self.checkpoint_meta: dict[str, Any] = {}
        if path is not None:
            expected = input_identity(self.extractor, self.backbone)
            module, meta = load_checkpoint(path, expected, self.device)
            cfg = meta["config"]
            if cfg.texture_dim != self.extractor.descriptor_dim or cfg.semantic_dim != self.backbone.out_dim:
                raise CheckpointError(
                    f"reasoning checkpoint {path} takes descriptors of size ({cfg.texture_dim}, {cfg.semantic_dim}) "
                    f"but {config.extractor}/{config.semantic} give ({self.extractor.descriptor_dim}, "
                    f"{self.backbone.out_dim}); use a checkpoint trained for them")
            self.reasoning = module.eval().requires_grad_(False)
            self.checkpoint_path, self.checkpoint_sha256, self.checkpoint_meta = path, meta["sha256"], meta
            log.info("reasoning checkpoint %s (sha256 %s)", path, self.checkpoint_sha256)
        else:
            log.info("conditioned features without reasoning (raw descriptors)")
        self._timer = StageTimer(self.device)

    # ------------------------------------------------------------------ properties
    @property
    def texture_dim(self) -> int:
        return self.reasoning.config.dim if self.reasoning is not None else int(self.extractor.descriptor_dim)

    @property
    def semantic_dim(self) -> int:
        return self.reasoning.config.dim if self.reasoning is not None else int(self.backbone.out_dim)

    @property
    def global_dim(self) -> int:
        return int(self.backbone.out_dim)

    @property
    def timings(self) -> dict[str, float]:
        """Milliseconds per stage of the last call: texture, semantic, reasoning."""
        return dict(self._timer.timings)

    def identity(self) -> dict[str, Any]:
        ident = input_identity(self.extractor, self.backbone)
        ident["checkpoint"] = self.checkpoint_sha256
        ident["reasoning"] = self.reasoning is not None
        return ident

    # ------------------------------------------------------------------ extraction
    def extract(self, image: Any) -> Features:
        """One image: numpy uint8 BGR (H, W, 3) / grey (H, W), numpy float [0, 1], or torch RGB (3, H, W)."""
        return extract_one(image, self.device, self._run)

    def extract_batch(self, images: Sequence[Any] | torch.Tensor) -> list[Features]:
        """Several images; images of one size run as one batch (results equal single-image calls)."""
        return extract_by_size(images, self.device, self._run, self._timer, ("texture", "semantic", "reasoning"))

    @torch.inference_mode()
    def _run(self, images: torch.Tensor) -> list[Features]:
        from .semantic.sampling import global_descriptor, sample_at_keypoints

        timer = self._timer
        timer.reset("texture", "semantic", "reasoning")
        B, _, H, W = images.shape
        amp = autocast_context(self.device, self.precision)
        with timer("texture"), amp:
            kpsets = self.extractor(images)
        with timer("semantic"):
            with amp:
                fmap = self.backbone(images)
            fmap = fmap.float()
            gdesc = _normalize(global_descriptor(torch.nan_to_num(fmap, nan=0.0, posinf=0.0, neginf=0.0)))
            gray = images.mean(1).flatten(1)
            flat = (gray.amax(1) - gray.amin(1)) < _FLAT_RANGE
            raw = []
            for b, ks in enumerate(kpsets):
                kp = ks.keypoints.float()
                if flat[b] or len(kp) == 0:
                    kp = kp[:0]
                st = ks.descriptors.float()[: len(kp)]
                ss = sample_at_keypoints(fmap[b], kp, (W, H)).float() if len(kp) else \
                    fmap.new_zeros((0, fmap.shape[1]))
                sc = ks.scores.float()[: len(kp)]
                ok = torch.isfinite(kp).all(-1) & torch.isfinite(st).all(-1) & torch.isfinite(ss).all(-1) \
                    & torch.isfinite(sc)
                if not bool(ok.all()):
                    log.warning("dropping %d keypoints with non-finite values", int((~ok).sum()))
                    kp, st, ss, sc = kp[ok], st[ok], ss[ok], sc[ok]
                raw.append((kp, sc, _normalize(st), _normalize(ss)))
        with timer("reasoning"):
            descs = self._reason([r[2] for r in raw], [r[3] for r in raw])
        out = []
        for b, ((kp, sc, _, _), (dt, ds)) in enumerate(zip(raw, descs)):
            g = gdesc[b]
            out.append(Features(
                keypoints=kp.cpu().numpy().astype(np.float32),
                scores=sc.cpu().numpy().astype(np.float32),
                desc_texture=dt.cpu().numpy().astype(np.float32),
                desc_semantic=ds.cpu().numpy().astype(np.float32),
                image_size=(int(W), int(H)),
                global_descriptor=g.cpu().numpy().astype(np.float32),
            ))
        return out

    def _reason(self, dts: list[torch.Tensor], dss: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        if self.reasoning is None:
            return list(zip(dts, dss))
        dim = self.reasoning.config.dim
        ns = [len(d) for d in dts]
        n_max = max(ns, default=0)
        if n_max == 0:
            empty = dts[0].new_zeros((0, dim)) if dts else torch.zeros(0, dim)
            return [(empty, empty.clone()) for _ in dts]
        B = len(dts)
        t = dts[0].new_zeros((B, n_max, dts[0].shape[-1]))
        s = dss[0].new_zeros((B, n_max, dss[0].shape[-1]))
        mask = torch.zeros(B, n_max, dtype=torch.bool, device=t.device)
        for b, n in enumerate(ns):
            t[b, :n], s[b, :n], mask[b, :n] = dts[b], dss[b], True
        with autocast_context(self.device, self.precision):
            dt, ds = self.reasoning(t, s, None if all(n == n_max for n in ns) else mask)[-1]
        dt, ds = _normalize(dt), _normalize(ds)
        out = []
        for b, n in enumerate(ns):
            a, c = dt[b, :n], ds[b, :n]
            ok = torch.isfinite(a).all(-1) & torch.isfinite(c).all(-1)
            if not bool(ok.all()):  # should not happen with finite inputs; never pass NaN downstream
                log.warning("reasoning produced %d non-finite descriptors; zeroed", int((~ok).sum()))
                a, c = torch.where(ok[:, None], a, 0.0), torch.where(ok[:, None], c, 0.0)
            out.append((a, c))
        return out
