"""The base-extractor interface: an image batch in, keypoints + texture descriptors out."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, ClassVar

import torch

from ..checkpoint import file_sha256 as sha256_of_file
from ..errors import InputError
from ..imageio import module_device, to_tensor_rgb

log = logging.getLogger(__name__)

DEFAULT_MAX_KEYPOINTS = 2048


@dataclass(frozen=True)
class KeypointSet:
    """Keypoints of one image, as torch tensors on the extractor's device.

    ``keypoints`` are (x, y) in the *input* image's pixels, OpenCV convention (centre of the
    top-left pixel = (0, 0)). Rows are sorted by decreasing score. ``descriptors`` rows are
    L2-normalised. An image without keypoints gives shapes (0, 2), (0,), (0, D).
    """

    keypoints: torch.Tensor    # (N, 2) float32
    scores: torch.Tensor       # (N,) float32
    descriptors: torch.Tensor  # (N, D) float32

    def __post_init__(self) -> None:
        n = self.keypoints.shape[0]
        if self.keypoints.shape != (n, 2) or self.scores.shape != (n,) or self.descriptors.ndim != 2 \
                or self.descriptors.shape[0] != n:
            raise ValueError(f"inconsistent KeypointSet shapes: keypoints {tuple(self.keypoints.shape)}, "
                             f"scores {tuple(self.scores.shape)}, descriptors {tuple(self.descriptors.shape)}")

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @classmethod
    def empty(cls, descriptor_dim: int, device: torch.device | str = "cpu") -> "KeypointSet":
        return cls(torch.zeros(0, 2, device=device), torch.zeros(0, device=device),
                   torch.zeros(0, descriptor_dim, device=device))


class BaseExtractor(torch.nn.Module):
    """Detector + descriptor. Subclasses set ``name``/``descriptor_dim`` and implement ``forward``.

    ``forward`` takes a (B, 3, H, W) float RGB batch in [0, 1] (any H, W ≥ 16, see
    :func:`semcond_core.imageio.to_tensor_rgb`) on the module's device and returns one
    :class:`KeypointSet` per image. The module never picks a device itself: use ``.to(device)``.
    ``forward`` runs under ``no_grad`` (not ``inference_mode``) so outputs can feed trainable modules.
    """

    name: ClassVar[str] = "base"
    descriptor_dim: int = 0
    #: True when the network takes a ``padding`` option (:mod:`semcond_core.padding`)
    pads_borders: ClassVar[bool] = False

    def forward(self, images: torch.Tensor) -> list[KeypointSet]:  # pragma: no cover - interface
        raise NotImplementedError

    def identity(self) -> dict[str, Any]:
        """Everything that changes the output: stored in map bundles to refuse mismatched features."""
        raise NotImplementedError  # pragma: no cover - interface

    @property
    def device(self) -> torch.device:
        return module_device(self)

    @torch.no_grad()
    def extract(self, image: Any) -> KeypointSet:
        """Convenience: one image (numpy BGR / grey, or torch RGB) → its :class:`KeypointSet`."""
        return self(to_tensor_rgb(image, self.device))[0]


@lru_cache(maxsize=16)
def file_sha256(path: str | Path, length: int = 16) -> str:
    """First ``length`` hex digits of a file's SHA-256 (weights identity; cached per path: packaged weights)."""
    return sha256_of_file(path, length)


def resolve_max_keypoints(max_keypoints: int | None, top_k: int | None) -> int:
    """``max_keypoints`` with ``top_k`` accepted as an alias (XFeat's name); default 2048."""
    if max_keypoints is not None and top_k is not None and int(max_keypoints) != int(top_k):
        raise InputError(f"max_keypoints={max_keypoints} and its alias top_k={top_k} disagree; pass one")
    n = int(max_keypoints if max_keypoints is not None else top_k if top_k is not None else DEFAULT_MAX_KEYPOINTS)
    if n < 1:
        raise InputError(f"max_keypoints must be ≥ 1, got {n}")
    return n


def run_accelerated(owner: Any, x: torch.Tensor, what: str) -> Any:
    """``owner._runtime(x)`` (an accelerated copy of its network, ``semcond_core/runtime.py``) for a CPU
    input, or None when there is none. A runtime that fails is dropped with a warning, so the caller
    falls back to torch: the features are never lost to an accelerator problem."""
    runtime = getattr(owner, "_runtime", None)
    if runtime is None or x.device.type != "cpu":
        return None
    try:
        return runtime(x)
    except Exception as err:  # noqa: BLE001 - any failure of the optional runtime → torch
        log.warning("%s runtime failed (%s): falling back to torch", what, err)
        owner._runtime = None
        return None
