"""Sampling dense maps at keypoints and pooling them into global (retrieval) descriptors.

Coordinate rule: a map of ``w`` cells spanning an image ``W`` pixels wide has cell centres at image
x = (j + 0.5)·W/w − 0.5 (the ``align_corners=False`` convention). An OpenCV pixel coordinate x
therefore sits at map coordinate u = (x + 0.5)·w/W − 0.5, which ``grid_sample(align_corners=False)``
reads from the normalised coordinate x_n = (2u + 1)/w − 1 = (x + 0.5)/W·2 − 1 — independent of w.

Note: PyTorch's bicubic kernel (Keys, A = −0.75, as in the official code) reproduces constants but not
linear ramps: off cell centres and half-cell points it deviates by up to ~0.05 cell on a linear map.
Bilinear sampling of a linear map is exact.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import InputError


def sample_at_keypoints(fmap: torch.Tensor, keypoints: torch.Tensor, image_size: tuple[int, int],
                        mode: str = "bicubic", padding_mode: str = "border") -> torch.Tensor:
    """Interpolate ``fmap`` (C, h, w) or (1, C, h, w) at ``keypoints`` (N, 2) OpenCV px of an image of
    ``image_size`` = (W, H). Returns (N, C) in the map's dtype. ``padding_mode="border"`` keeps points
    within half a cell of the image edge from being pulled towards zero (grid_sample's default)."""
    if fmap.ndim == 3:
        fmap = fmap[None]
    if fmap.ndim != 4 or fmap.shape[0] != 1:
        raise InputError(f"fmap must be (C, h, w) or (1, C, h, w), got {tuple(fmap.shape)}")
    if keypoints.ndim != 2 or keypoints.shape[1] != 2:
        raise InputError(f"keypoints must be (N, 2), got {tuple(keypoints.shape)}")
    W, H = image_size
    if W <= 0 or H <= 0:
        raise InputError(f"image_size must be positive (W, H), got {image_size}")
    C = fmap.shape[1]
    if keypoints.shape[0] == 0:
        return fmap.new_zeros(0, C)
    size = torch.tensor([W, H], dtype=torch.float64, device=keypoints.device)
    grid = ((keypoints.double() + 0.5) / size * 2.0 - 1.0).to(fmap.device, fmap.dtype).view(1, -1, 1, 2)
    out = F.grid_sample(fmap, grid, mode=mode, padding_mode=padding_mode, align_corners=False)
    return out[0, :, :, 0].t().contiguous()


def global_descriptor(fmap: torch.Tensor, p: float = 3.0, eps: float = 1e-6) -> torch.Tensor:
    """(B, C, h, w) → (B, C): GeM pooling (p = 3) of the ReLU'd map, then L2-normalised."""
    if fmap.ndim != 4:
        raise InputError(f"fmap must be (B, C, h, w), got {tuple(fmap.shape)}")
    x = fmap.float().clamp(min=eps).pow(p).mean(dim=(2, 3)).pow(1.0 / p)
    return F.normalize(x, dim=1)
