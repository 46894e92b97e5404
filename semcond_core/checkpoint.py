"""Reasoning-module checkpoints: one ``torch.save``d dict, loaded with ``weights_only=True``.

File layout::

    {"format": "semcond-reasoning", "version": 1, "config": asdict(ReasoningConfig),
     "identity": {"extractor": {...}, "semantic": {...}},   # what the module was trained on
     "extra": {...},                                          # free-form (training step, metrics, ...)
     "state_dict": {name: tensor}}                            # float32, or float16 with half=True

The identity says which base extractor and semantic backbone produced the module's inputs. Loading
compares only what changes the meaning of the inputs (see :data:`IDENTITY_KEYS`): the extractor name and
descriptor size, the backbone name, layers and output size — not incidental settings such as top_k.
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
import pickle
import zipfile
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Mapping

import torch

from .errors import CheckpointError
from .reasoning import ReasoningConfig, ReasoningModule

log = logging.getLogger(__name__)

FORMAT = "semcond-reasoning"
VERSION = 1
# identity section -> keys compared on load (a key absent from both sides is not compared)
IDENTITY_KEYS: dict[str, tuple[str, ...]] = {
    "extractor": ("name", "descriptor_dim", "padding"),   # padding absent = "zeros" (padding.py)
    "semantic": ("name", "layers", "out_dim", "padding"),
}


def input_identity(extractor: Any, semantic: Any) -> dict:
    """The identity stored in a checkpoint: ``{"extractor": ..., "semantic": ...}`` (plain dicts).

    Each argument is an identity dict, or the module itself (a base extractor / semantic backbone), whose
    ``identity()`` is completed with its ``descriptor_dim`` / ``out_dim``.
    """
    return {"extractor": _identity_of(extractor, "descriptor_dim"), "semantic": _identity_of(semantic, "out_dim")}


def _identity_of(obj: Any, dim_attr: str) -> dict:
    if isinstance(obj, Mapping):
        return plain_data(obj)
    ident = dict(obj.identity())
    if getattr(obj, dim_attr, None) is not None:
        ident.setdefault(dim_attr, int(getattr(obj, dim_attr)))
    return plain_data(ident)


def file_sha256(path: str | os.PathLike, length: int | None = 16) -> str:
    """Hex sha256 of a file (first ``length`` characters; ``None`` = all)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:length] if length else h.hexdigest()


def save_checkpoint(path: str | os.PathLike, module: ReasoningModule, identity: Mapping[str, Any],
                    extra: Mapping[str, Any] | None = None, half: bool = False) -> Path:
    """Write ``module`` (config + weights) with the identity of its inputs. ``half`` stores float16
    weights (half the size, for committed checkpoints); they are loaded back into float32."""
    if not isinstance(module, ReasoningModule):
        raise TypeError(f"save_checkpoint takes a ReasoningModule, got {type(module).__name__}")
    state = {}
    for k, v in module.state_dict().items():
        v = v.detach().to("cpu")
        state[k] = v.half() if half and v.is_floating_point() else v.clone()
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": asdict(module.config),
        "identity": plain_data(identity),
        "extra": plain_data(extra or {}),
        "state_dict": state,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # never leave a half-written checkpoint under the real name
    return path


def load_error_detail(err: BaseException) -> str:
    """The first line of a ``torch.load(..., weights_only=True)`` error, for a one-line message. An unpickling
    error is cut to its first sentence: torch goes on to advise reloading with ``weights_only=False`` ("can result
    in arbitrary code execution"), with terminal escape codes - nothing to pass on about an untrusted file."""
    detail = str(err).splitlines()[0] if str(err) else ""
    if isinstance(err, pickle.UnpicklingError):
        detail = detail.split(".")[0] + " (it holds Python objects other than tensors, or is no torch file)"
    return detail


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Load and validate the raw checkpoint dict (no module built). Raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"reasoning checkpoint {path} does not exist (pass an existing file to --checkpoint)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError,
            AttributeError, ImportError, KeyError, IndexError, TypeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is not a readable semcond reasoning checkpoint (a torch file saved by "
                              f"`semcond train`); it may be truncated or another kind of file: "
                              f"{type(err).__name__}: {load_error_detail(err)}") from err
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        what = f"a dict with format={obj.get('format')!r}" if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(f"{path} is not a semcond reasoning checkpoint (found {what}, expected "
                              f"format {FORMAT!r}); pass a checkpoint written by `semcond train`")
    version = obj.get("version")
    if version != VERSION:
        raise CheckpointError(f"{path} has checkpoint format version {version!r}; this semcond reads version "
                              f"{VERSION} (retrain, or use the semcond release that wrote it)")
    for key, typ in (("config", dict), ("identity", dict), ("state_dict", dict)):
        if not isinstance(obj.get(key), typ):
            raise CheckpointError(f"{path}: semcond reasoning checkpoint lacks its {key!r} section (file corrupted?)")
    return obj


def check_identity(expected: Mapping[str, Any], found: Mapping[str, Any], source: str = "checkpoint") -> None:
    """Raise CheckpointError naming the first differing key of :data:`IDENTITY_KEYS`."""
    for section, keys in IDENTITY_KEYS.items():
        exp = expected.get(section) or {}
        got = found.get(section) or {}
        if not isinstance(exp, Mapping) or not isinstance(got, Mapping):
            raise CheckpointError(f"{source}: identity section {section!r} is malformed")
        for key in keys:
            if key not in exp and key not in got:
                continue
            a, b = exp.get(key, "<missing>"), got.get(key, "<missing>")
            if _norm(a) != _norm(b):
                raise CheckpointError(
                    f"{source} was trained for {section}.{key}={b!r} but the features here have "
                    f"{section}.{key}={a!r}; use a checkpoint trained for this {section} "
                    f"(or --no-reasoning)")


def load_checkpoint(path: str | os.PathLike, expected_identity: Mapping[str, Any] | None = None,
                    device: str | torch.device = "cpu") -> tuple[ReasoningModule, dict]:
    """Build the ReasoningModule stored in ``path`` (eval mode, float32, on ``device``).

    Returns ``(module, meta)`` with meta = {"config", "identity", "extra", "sha256", "path"}.
    """
    obj = read_checkpoint(path)
    if expected_identity is not None:
        check_identity(expected_identity, obj["identity"], source=f"reasoning checkpoint {path}")
    known = {f.name for f in fields(ReasoningConfig)}
    cfg_dict = obj["config"]
    unknown = set(cfg_dict) - known
    if unknown:
        raise CheckpointError(f"{path}: unknown reasoning config keys {sorted(unknown)} (written by a newer semcond?)")
    try:
        config = ReasoningConfig(**cfg_dict)
        module = ReasoningModule(config)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: invalid reasoning config {cfg_dict}: {err}") from err
    state = obj["state_dict"]
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{path}: state_dict entries are not tensors: {bad[:3]}")
    try:
        module.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()}, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the reasoning config {cfg_dict}: "
                              f"{str(err).splitlines()[0]}") from err
    if any(not torch.isfinite(p).all() for p in module.parameters()):
        raise CheckpointError(f"{path}: checkpoint weights contain NaN/inf (training diverged?)")
    module.eval().to(device)
    meta = {"config": config, "identity": obj["identity"], "extra": obj.get("extra") or {},
            "sha256": file_sha256(path), "path": str(path)}
    log.debug("loaded reasoning checkpoint %s (sha256 %s)", path, meta["sha256"])
    return module, meta


def export_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, half: bool = True) -> Path:
    """Re-save a trained checkpoint for shipping: validated on load, float16 weights by default, the
    same config, identity and ``extra`` (step, validation figures, calibrated ``min_score``)."""
    module, meta = load_checkpoint(src)
    return save_checkpoint(dst, module, meta["identity"], extra=meta["extra"], half=half)


def cli_export(args) -> int:
    """``semcond export CHECKPOINT DST [--fp32]``."""
    import sys

    out = export_checkpoint(args.checkpoint, args.dst, half=not args.fp32)
    meta = read_checkpoint(out)
    sys.stdout.write(f"{out}: {out.stat().st_size / 1e6:.2f} MB, sha256 {file_sha256(out)}, "
                     f"step {meta['extra'].get('step')}, min_score {meta['extra'].get('min_score')}\n")
    return 0


def _norm(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return tuple(_norm(x) for x in v)
    if isinstance(v, float) and math.isfinite(v) and v.is_integer():
        return int(v)
    return v


def plain_data(obj: Any) -> Any:
    """Dicts/lists of str/int/float/bool/None only, so weights_only loading accepts it."""
    if isinstance(obj, Mapping):
        return {str(k): plain_data(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_data(v) for v in obj]
    if obj is None or isinstance(obj, (str, bool, int, float)):
        return obj
    if isinstance(obj, torch.Tensor) and obj.numel() == 1:
        return obj.item()
    if hasattr(obj, "item") and getattr(obj, "size", 2) == 1:  # numpy scalar
        return obj.item()
    return str(obj)
