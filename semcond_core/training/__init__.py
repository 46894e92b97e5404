"""Training of the reasoning module: ground truth, pair cache, dual-softmax loss, train loop.

``semcond train CONFIG [--resume]`` runs :func:`semcond_core.training.train.train` on a YAML config
(:mod:`semcond_core.training.config`). The submodules are imported on first use, so importing this
package stays cheap.
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GroundTruth": "groundtruth", "depth_matches": "groundtruth", "homography_matches": "groundtruth",
    "covisibility": "groundtruth",
    "DualSoftmaxLoss": "loss", "LossConfig": "loss", "product_similarity": "loss",
    "PairDataset": "pairs_data", "build_pair_cache": "pairs_data",
    "TrainConfig": "config", "load_config": "config",
    "TrainReport": "train", "train": "train", "cli_train": "train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
