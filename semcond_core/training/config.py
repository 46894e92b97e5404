"""Training configuration: nested frozen dataclasses loaded from YAML with strict key checking.

Relative paths in a YAML file (``out_dir``, ``data.cache_dir``, sources' ``images`` / dataset paths) are
resolved against the directory of the YAML file, so ``semcond train configs/x.yaml`` works from
anywhere; ``${VAR}``, ``${VAR:-default}``, ``$VAR`` and ``~`` are expanded first. An unknown key raises :class:`InputError` naming the
key path (``train.lerning_rate``) and the valid keys.

Data sources (``data.sources``, a list; each entry has a ``kind``):

* ``synthetic`` — synthetic 7-Scenes-format scenes generated into the cache directory, one per seed;
  pairs by covisibility.
* ``depth`` — any dataset with depth maps and poses (``dataset: 7scenes:ROOT/SCENE``); pairs by
  covisibility.
* ``homography`` — random homographies of the photos of an image folder (no geometry needed).
* ``multiview`` — real image pairs with ground-truth cameras but no depth (any posed dataset:
  ``strecha:DIR``, ``colmap:DIR``, …): LighterGlue candidates on the cached keypoints, kept when the true
  epipolar geometry agrees (:func:`~semcond_core.training.groundtruth.epipolar_matches`); frame pairs by
  dataset-order gap or nearest cameras, bounded by ``max_frames`` / ``max_pairs`` (:mod:`.view_pairs`).

Each source has a ``split``: ``train``, ``val`` (validation only) or ``auto`` (``data.val_fraction`` of
its groups — scenes or source photos — go to validation).
"""
from __future__ import annotations

import collections.abc
import os
import re
import types
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Mapping

from ..errors import InputError

SPLITS = ("train", "val", "auto")
DEVICES = ("cpu", "cuda", "auto")
PRECISIONS = ("fp32", "bf16")
SELECTS = ("calibrated_precision", "precision", "loss", "precision_and_correct")


@dataclass(frozen=True)
class HomographyParams:
    """Limits of the random homography (sampled uniformly within them, scale log-uniformly)."""

    max_rotation_deg: float = 25.0
    scale_range: tuple[float, float] = (0.7, 1.4)
    max_perspective: float = 0.25      # max |Δw| of the homogeneous coordinate at the image border
    max_translation: float = 0.15      # fraction of the image size
    min_overlap: float = 0.35          # fraction of image 0 that must land inside image 1


@dataclass(frozen=True)
class PhotometricParams:
    """Photometric augmentation applied independently to both images of a homography pair."""

    brightness: float = 0.15           # ± additive, fraction of 255
    contrast: float = 0.25             # gain in [1 − c, 1 + c]
    gamma: tuple[float, float] = (0.75, 1.35)
    noise_std: float = 3.0             # max std of Gaussian noise, grey levels
    blur_prob: float = 0.3
    max_blur_sigma: float = 1.2


@dataclass(frozen=True)
class SyntheticSource:
    kind: str = "synthetic"
    seeds: tuple[int, ...] = (0,)
    n_map: int = 40                    # frames per scene (map + test frames are all used for pairs)
    n_test: int = 10
    width: int = 640
    height: int = 480
    max_pairs: int = 150               # per scene
    covisibility: tuple[float, float] = (0.4, 0.8)
    split: str = "train"


@dataclass(frozen=True)
class DepthSource:
    kind: str = "depth"
    dataset: str = ""                  # KIND:PATH with depth maps and poses, e.g. 7scenes:ROOT/SCENE
    frames: str = "all"
    max_pairs: int = 200
    covisibility: tuple[float, float] = (0.4, 0.8)
    max_frames: int = 200              # candidates are all pairs of (at most) this many frames, evenly spaced
    split: str = "auto"


@dataclass(frozen=True)
class HomographySource:
    kind: str = "homography"
    images: str = ""                   # folder of photos (with ``recursive``: and its sub-folders)
    recursive: bool = False
    max_images: int | None = None      # at most this many photos (evenly spaced in name order); None = all
    pairs_per_image: int = 20
    long_edge: int = 640               # photos are resized to this long edge first
    homography: HomographyParams = field(default_factory=HomographyParams)
    photometric: PhotometricParams = field(default_factory=PhotometricParams)
    split: str = "auto"


@dataclass(frozen=True)
class MultiviewSource:
    kind: str = "multiview"
    dataset: str = ""                  # any posed KIND:PATH (no depth needed): strecha:DIR, colmap:DIR, 7scenes:...
    frames: str = "all"
    pairs: str = "gap"                 # which frame pairs (view_pairs.py): "gap" or "nearest"
    max_gap: int = 3                   # gap: pairs of frames i, i + g for g = 1 .. max_gap (in dataset order)
    neighbors: int = 4                 # nearest: each frame with its k nearest camera centres ...
    max_angle_deg: float = 45.0        # ... among those whose optical axes differ by at most this
    max_frames: int | None = None      # at most this many frames (evenly spaced); None = all
    max_pairs: int | None = None       # at most this many pairs per scene (seeded random subset); None = all
    long_edge: int = 640               # images are resized to this long edge first (intrinsics scaled)
    epipolar_px: float = 1.0           # candidate kept when its symmetric epipolar distance is below this
    matcher_min_conf: float = 0.1      # LighterGlue's match filter for the candidates
    split: str = "auto"                # groups are pairs


SOURCES: dict[str, type] = {"synthetic": SyntheticSource, "depth": DepthSource, "homography": HomographySource,
                            "multiview": MultiviewSource}
Source = typing.Union[SyntheticSource, DepthSource, HomographySource, MultiviewSource]


@dataclass(frozen=True)
class DataConfig:
    cache_dir: str = "out/train_cache"
    sources: tuple[Source, ...] = ()
    top_k: int = 1024                  # keypoints per image in the cache (extractor max_keypoints)
    num_keypoints: int | None = None   # keypoints per image fed to training (best-scored first); None = top_k
    px_thresh: float = 3.0             # GT match threshold (pixels)
    neg_thresh: float = 5.0            # sure-negative threshold (pixels)
    depth_tol: float = 0.2             # depth consistency (metres), as the official code
    val_fraction: float = 0.1          # of the groups of split=auto sources
    seed: int = 0                      # pair generation (homographies, pair choice)


@dataclass(frozen=True)
class ModelConfig:
    """ReasoningConfig without the input sizes (taken from the extractor/backbone)."""

    dim: int = 256
    layers: int = 5
    heads: int = 1
    mlp_ratio: int = 2
    dropout: float = 0.0
    init: str = "identity"             # see ReasoningModule.reset_to_identity; "default" = PyTorch's init
    attention_keypoints: int | None = None  # keys/values: the best-scored this many keypoints (None = all)


@dataclass(frozen=True)
class LossSettings:
    temperature: float = 0.1
    dustbin: float | None = None       # C_f level of a "no match" bin (see loss.dustbin_nll); None = plain
    negative_weight: float = 1.0


@dataclass(frozen=True)
class OptimConfig:
    steps: int = 3000
    batch_size: int = 4
    lr: float = 1e-4
    grad_clip: float = 1.0             # max gradient norm (0 = off)
    seed: int = 0
    device: str = "auto"
    precision: str = "fp32"
    threads: int | None = None         # torch.set_num_threads; None = leave as is
    checkpoint_every: int = 250
    log_every: int = 10
    val_every: int = 250
    val_max_pairs: int = 64
    # checkpoint_best.pt: highest val MNN precision at the calibrated min_score ("calibrated_precision"),
    # without a threshold ("precision"), lowest val "loss", or "precision_and_correct" (selection.py: never
    # below step 0 in precision nor in correct matches; min_score only kept when it cuts no correct match)
    select: str = "calibrated_precision"


@dataclass(frozen=True)
class TrainConfig:
    out_dir: str = "out/train"
    extractor: str = "xfeat"
    extractor_options: Mapping[str, Any] = field(default_factory=lambda: {"detection_threshold": 0.0})
    semantic: str = "efficientnet_lite0"
    semantic_weights: str | None = None
    semantic_options: Mapping[str, Any] = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossSettings = field(default_factory=LossSettings)
    train: OptimConfig = field(default_factory=OptimConfig)

    def __post_init__(self) -> None:
        validate(self)

    def to_dict(self) -> dict:
        from ..checkpoint import plain_data

        return plain_data(asdict(self))


# ------------------------------------------------------------------------------------------- checks


def validate(cfg: TrainConfig) -> None:
    t, d = cfg.train, cfg.data
    _check(t.steps >= 1, "train.steps", t.steps, "must be ≥ 1")
    _check(t.batch_size >= 1, "train.batch_size", t.batch_size, "must be ≥ 1")
    _check(t.lr > 0, "train.lr", t.lr, "must be > 0")
    _check(t.device in DEVICES or str(t.device).startswith("cuda:"), "train.device", t.device,
           f"must be one of {', '.join(DEVICES)} (or cuda:N)")
    _check(t.precision in PRECISIONS, "train.precision", t.precision, f"must be one of {', '.join(PRECISIONS)}")
    _check(t.select in SELECTS, "train.select", t.select, f"must be one of {', '.join(SELECTS)}")
    from ..reasoning import INITS
    _check(cfg.model.init in INITS, "model.init", cfg.model.init, f"must be one of {', '.join(INITS)}")
    for k in ("checkpoint_every", "log_every", "val_every", "val_max_pairs"):
        _check(getattr(t, k) >= 1, f"train.{k}", getattr(t, k), "must be ≥ 1")
    _check(d.top_k >= 1, "data.top_k", d.top_k, "must be ≥ 1")
    _check(d.num_keypoints is None or 1 <= d.num_keypoints <= d.top_k, "data.num_keypoints", d.num_keypoints,
           "must be between 1 and data.top_k")
    for k in ("top_k", "max_keypoints"):
        _check(k not in cfg.extractor_options, f"extractor_options.{k}", cfg.extractor_options.get(k),
               "is set by data.top_k: remove it from extractor_options")
    _check(0 < d.px_thresh <= d.neg_thresh, "data.px_thresh", d.px_thresh, "must be > 0 and ≤ data.neg_thresh")
    _check(d.depth_tol > 0, "data.depth_tol", d.depth_tol, "must be > 0")
    _check(0 <= d.val_fraction < 1, "data.val_fraction", d.val_fraction, "must be in [0, 1)")
    _check(cfg.loss.temperature > 0, "loss.temperature", cfg.loss.temperature, "must be > 0")
    _check(cfg.loss.dustbin is None or -1 <= cfg.loss.dustbin <= 1, "loss.dustbin", cfg.loss.dustbin,
           "must be null or a C_f level in [-1, 1]")
    _check(cfg.loss.negative_weight >= 0, "loss.negative_weight", cfg.loss.negative_weight, "must be ≥ 0")
    _check(cfg.model.dim % cfg.model.heads == 0, "model.dim", cfg.model.dim, "must be divisible by model.heads")
    for i, s in enumerate(d.sources):
        where = f"data.sources[{i}]"
        _check(s.split in SPLITS, f"{where}.split", s.split, f"must be one of {', '.join(SPLITS)}")
        if isinstance(s, (SyntheticSource, DepthSource)):
            lo, hi = s.covisibility
            _check(0 <= lo <= hi <= 1, f"{where}.covisibility", s.covisibility, "must be [lo, hi] within [0, 1]")
            _check(s.max_pairs >= 1, f"{where}.max_pairs", s.max_pairs, "must be ≥ 1")
        if isinstance(s, SyntheticSource):
            _check(len(s.seeds) >= 1, f"{where}.seeds", s.seeds, "needs at least one seed")
        if isinstance(s, DepthSource):
            _check(bool(s.dataset), f"{where}.dataset", s.dataset, "is required (KIND:PATH with depth and poses)")
        if isinstance(s, MultiviewSource):
            _check(bool(s.dataset), f"{where}.dataset", s.dataset, "is required (KIND:PATH with ground-truth cameras)")
            from .view_pairs import PAIR_RULES
            _check(s.pairs in PAIR_RULES, f"{where}.pairs", s.pairs, f"must be one of {', '.join(PAIR_RULES)}")
            _check(s.max_gap >= 1, f"{where}.max_gap", s.max_gap, "must be ≥ 1")
            _check(s.neighbors >= 1, f"{where}.neighbors", s.neighbors, "must be ≥ 1")
            _check(0 < s.max_angle_deg <= 180, f"{where}.max_angle_deg", s.max_angle_deg, "must be in (0, 180]")
            _check(s.max_frames is None or s.max_frames >= 2, f"{where}.max_frames", s.max_frames, "must be ≥ 2")
            _check(s.max_pairs is None or s.max_pairs >= 1, f"{where}.max_pairs", s.max_pairs, "must be ≥ 1")
            _check(s.long_edge >= 64, f"{where}.long_edge", s.long_edge, "must be ≥ 64")
            _check(s.epipolar_px > 0, f"{where}.epipolar_px", s.epipolar_px, "must be > 0")
            _check(0 <= s.matcher_min_conf < 1, f"{where}.matcher_min_conf", s.matcher_min_conf, "must be in [0, 1)")
        if isinstance(s, HomographySource):
            _check(bool(s.images), f"{where}.images", s.images, "is required (a folder of photos)")
            _check(s.pairs_per_image >= 1, f"{where}.pairs_per_image", s.pairs_per_image, "must be ≥ 1")
            _check(s.max_images is None or s.max_images >= 1, f"{where}.max_images", s.max_images, "must be ≥ 1")
            _check(s.long_edge >= 64, f"{where}.long_edge", s.long_edge, "must be ≥ 64")
            lo, hi = s.homography.scale_range
            _check(0 < lo <= hi, f"{where}.homography.scale_range", s.homography.scale_range, "must be 0 < lo ≤ hi")


def _check(ok: bool, key: str, value: Any, what: str) -> None:
    if not ok:
        raise InputError(f"training config: {key} = {value!r} {what}")


# --------------------------------------------------------------------------------------------- YAML


def load_config(path: str | os.PathLike) -> TrainConfig:
    """Read a YAML training config (see the module docstring). Raises InputError / FileNotFoundError."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"training config {path} does not exist")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise InputError(f"training config {path} is not valid YAML: {err}") from err
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        raise InputError(f"training config {path} must be a mapping of keys (got {type(raw).__name__})")
    try:
        cfg = config_from_dict(raw)
    except InputError as err:
        raise InputError(f"{path}: {err}") from None
    return resolve_paths(cfg, path.resolve().parent)


def config_from_dict(raw: Mapping[str, Any]) -> TrainConfig:
    return _build(TrainConfig, raw, "")


def resolve_paths(cfg: TrainConfig, base: Path) -> TrainConfig:
    """Relative paths → absolute against ``base`` (the YAML's directory)."""
    def res(p: str | None) -> str | None:
        if p is None or p == "":
            return p
        q = Path(os.path.expanduser(expand_vars(str(p))))
        return str(q if q.is_absolute() else (base / q).resolve())

    def res_spec(spec: str) -> str:
        kind, sep, rest = spec.partition(":")
        if not sep or kind == "synthetic":
            return spec
        return f"{kind}:{res(rest)}"

    sources = []
    for s in cfg.data.sources:
        if isinstance(s, HomographySource):
            s = replace(s, images=res(s.images))
        elif isinstance(s, (DepthSource, MultiviewSource)):
            s = replace(s, dataset=res_spec(s.dataset))
        sources.append(s)
    data = replace(cfg.data, cache_dir=res(cfg.data.cache_dir), sources=tuple(sources))
    weights = cfg.semantic_weights
    if weights and not str(weights).startswith(("http://", "https://")):
        weights = res(weights)
    return replace(cfg, out_dir=res(cfg.out_dir), data=data, semantic_weights=weights)


_VAR_RE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def expand_vars(text: str) -> str:
    """``${NAME}`` / ``${NAME:-default}`` (default when NAME is unset or empty), then ``$NAME``."""
    text = _VAR_RE.sub(lambda m: os.environ.get(m.group(1)) or (m.group(2) if m.group(2) is not None
                                                                 else m.group(0)), text)
    return os.path.expandvars(text)


def _build(cls: type, raw: Any, where: str) -> Any:
    if not isinstance(raw, Mapping):
        raise InputError(f"training config: {where or 'top level'} must be a mapping, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name: f for f in fields(cls)}
    unknown = [k for k in raw if k not in names]
    if unknown:
        key = f"{where}.{unknown[0]}" if where else str(unknown[0])
        raise InputError(f"training config: unknown key {key!r}; valid keys{' of ' + where if where else ''}: "
                         f"{', '.join(names)}")
    kwargs = {}
    for k, v in raw.items():
        kwargs[k] = _convert(hints[k], v, f"{where}.{k}" if where else k)
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise InputError(f"training config: {where or 'top level'}: {err}") from err


def _convert(tp: Any, v: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if where == "data.sources":
        if not isinstance(v, list):
            raise InputError(f"training config: {where} must be a list of sources, got {type(v).__name__}")
        out = []
        for i, item in enumerate(v):
            w = f"{where}[{i}]"
            if not isinstance(item, Mapping) or "kind" not in item:
                raise InputError(f"training config: {w} must be a mapping with a 'kind' "
                                 f"({', '.join(SOURCES)})")
            if item["kind"] not in SOURCES:
                raise InputError(f"training config: {w}.kind = {item['kind']!r}; valid kinds: {', '.join(SOURCES)}")
            out.append(_build(SOURCES[item["kind"]], item, w))
        return tuple(out)
    if is_dataclass(tp):
        return _build(tp, v, where)
    if origin is typing.Union or origin is types.UnionType:
        if v is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], v, where) if len(inner) == 1 else v
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            raise InputError(f"training config: {where} must be a list, got {v!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], x, where) for x in v)
        if len(v) != len(args):
            raise InputError(f"training config: {where} must have {len(args)} values, got {v!r}")
        return tuple(_convert(a, x, where) for a, x in zip(args, v))
    if origin in (collections.abc.Mapping, dict):
        if not isinstance(v, Mapping):
            raise InputError(f"training config: {where} must be a mapping, got {v!r}")
        return dict(v)
    if tp is bool:
        if not isinstance(v, bool):
            raise InputError(f"training config: {where} must be true/false, got {v!r}")
        return v
    if tp is int:
        if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
            raise InputError(f"training config: {where} must be an integer, got {v!r}")
        return int(v)
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"training config: {where} must be a number, got {v!r}")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise InputError(f"training config: {where} must be a string, got {v!r}")
        return v
    return v


__all__ = ["TrainConfig", "DataConfig", "ModelConfig", "LossSettings", "OptimConfig", "SyntheticSource",
           "DepthSource", "HomographySource", "MultiviewSource", "HomographyParams", "PhotometricParams", "SOURCES",
           "load_config", "config_from_dict", "resolve_paths"]
