"""The semantic-backbone interface: an image batch in, a dense feature map over the whole image out."""
from __future__ import annotations

from typing import Any, ClassVar

import torch

from ..imageio import module_device, to_tensor_rgb

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class SemanticBackbone(torch.nn.Module):
    """Frozen dense feature extractor.

    ``forward`` takes a (B, 3, H, W) float RGB batch in [0, 1] (H, W ≥ 16) and returns a
    (B, out_dim, h, w) map whose cell centres cover the input image uniformly as with
    ``align_corners=False``: cell (i, j) sits at image pixel ((j + 0.5)·W/w − 0.5, (i + 0.5)·H/h − 0.5).
    Sample it at keypoints with :func:`semcond_core.semantic.sampling.sample_at_keypoints`.
    Backbones resize/normalise internally and never pick a device themselves (use ``.to``).
    ``forward`` runs under ``no_grad`` (not ``inference_mode``) so its output can feed trainable modules.
    """

    name: ClassVar[str] = "base"
    out_dim: int = 0
    #: True when the network takes a ``padding`` option (:mod:`semcond_core.padding`)
    pads_borders: ClassVar[bool] = False

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def identity(self) -> dict[str, Any]:  # pragma: no cover - interface
        raise NotImplementedError

    def train(self, mode: bool = True) -> "SemanticBackbone":
        return super().train(False)  # always frozen: BatchNorm/Dropout in inference mode

    @property
    def device(self) -> torch.device:
        return module_device(self)

    @torch.no_grad()
    def extract(self, image: Any) -> torch.Tensor:
        """Convenience: one image (numpy BGR / grey, or torch RGB) → its (1, C, h, w) map."""
        return self(to_tensor_rgb(image, self.device))


def normalize_mean_std(images: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    m = torch.tensor(mean, dtype=images.dtype, device=images.device).view(1, -1, 1, 1)
    s = torch.tensor(std, dtype=images.dtype, device=images.device).view(1, -1, 1, 1)
    return (images - m) / s


def resize_image(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize to (h, w), ``align_corners=False``, antialiased when shrinking."""
    h, w = size
    H, W = images.shape[-2:]
    if (h, w) == (H, W):
        return images
    return torch.nn.functional.interpolate(images, (h, w), mode="bilinear", align_corners=False,
                                           antialias=(h < H or w < W))
