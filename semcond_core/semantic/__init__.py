"""Frozen semantic backbones (dense maps) + keypoint sampling; add one with a file + a registry line."""
from __future__ import annotations

from typing import Any

from ..errors import InputError
from .base import SemanticBackbone
from .dinov2 import DinoV2ViTS14Backbone
from .efficientnet import EfficientNetLite0Backbone
from .sampling import global_descriptor, sample_at_keypoints

BACKBONES: dict[str, type[SemanticBackbone]] = {
    EfficientNetLite0Backbone.name: EfficientNetLite0Backbone,
    DinoV2ViTS14Backbone.name: DinoV2ViTS14Backbone,
}


def build_backbone(name: str, weights: str | None = None, **kwargs: Any) -> SemanticBackbone:
    """Instantiate a registered backbone (frozen, eval mode, CPU; move it with ``.to(device)``).

    ``weights``: local path (or, for DINOv2, an http(s) URL fetched only because it was given);
    ``None`` = the packaged weights where they exist (EfficientNet-Lite0), else CheckpointError."""
    if name not in BACKBONES:
        raise InputError(f"unknown semantic backbone {name!r}; choose one of: {', '.join(sorted(BACKBONES))}")
    try:
        return BACKBONES[name](weights=weights, **kwargs).eval()
    except TypeError as err:
        raise InputError(f"bad options for semantic backbone {name!r}: {err}") from err


__all__ = ["SemanticBackbone", "BACKBONES", "build_backbone", "sample_at_keypoints", "global_descriptor",
           "EfficientNetLite0Backbone", "DinoV2ViTS14Backbone"]
