"""Image normalisation: whatever the caller holds → ``(B, 3, H, W)`` float32 RGB in [0, 1].

Accepted inputs (anything else raises :class:`~semcond_core.errors.InputError` naming the problem):

* numpy ``uint8`` — ``(H, W)`` or ``(H, W, 1)`` grey, ``(H, W, 3)`` **BGR** (OpenCV convention);
* numpy ``float16/32/64`` with the same layouts and values in [0, 1];
* torch ``(3, H, W)`` / ``(B, 3, H, W)`` RGB, or ``(1, H, W)`` / ``(B, 1, H, W)`` grey,
  either ``uint8`` (0–255) or floating point in [0, 1].

Rejected: empty arrays, images smaller than ``MIN_IMAGE_SIZE`` (16×16) on either side, bool and
integer dtypes other than uint8, other channel counts (e.g. BGRA: drop alpha first), NaN/inf, and
float values outside [0, 1] (a tolerance of ``1e-4`` absorbs resampling overshoot and is clamped).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .errors import InputError

MIN_IMAGE_SIZE = 16
_FLOAT_TOL = 1e-4
_NP_FLOATS = (np.float16, np.float32, np.float64)


def _check_size(h: int, w: int) -> None:
    if h == 0 or w == 0:
        raise InputError(f"empty image ({w}x{h} pixels)")
    if h < MIN_IMAGE_SIZE or w < MIN_IMAGE_SIZE:
        raise InputError(f"image is {w}x{h} pixels; at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE} is required")


def _check_float_range(t: torch.Tensor) -> torch.Tensor:
    if not bool(torch.isfinite(t).all()):
        raise InputError("image contains NaN or infinite values")
    lo, hi = float(t.min()), float(t.max())
    if lo < -_FLOAT_TOL or hi > 1.0 + _FLOAT_TOL:
        raise InputError(f"float image values must lie in [0, 1], got [{lo:.4g}, {hi:.4g}] "
                         "(pass uint8 for 0-255 data)")
    return t.clamp(0.0, 1.0) if (lo < 0.0 or hi > 1.0) else t  # never modify the caller's tensor


def _uint8_to_rgb(image: np.ndarray) -> torch.Tensor:
    """uint8 ``(H, W)`` grey or ``(H, W, 3)`` BGR → contiguous float32 ``(1, 3, H, W)`` RGB ``x / 255``, in two passes
    (one uint8 copy to planar RGB, one division), bit-identical to ``float(x) / 255`` of the general path."""
    if image.ndim == 2:
        grey = torch.div(torch.from_numpy(np.require(image, requirements=("C", "W"))), 255.0)
        return grey[None, None].expand(1, 3, -1, -1).contiguous()
    planar = np.ascontiguousarray(image.transpose(2, 0, 1)[::-1])   # BGR (H, W, 3) → RGB (3, H, W), a new array
    return torch.div(torch.from_numpy(planar), 255.0)[None]


def _from_numpy(image: np.ndarray) -> torch.Tensor:
    if image.size == 0:
        raise InputError(f"empty image (array shape {image.shape})")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.dtype == np.uint8 and (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        _check_size(*image.shape[:2])
        return _uint8_to_rgb(image)   # the frequent case (camera frames): fewer passes, same values
    if image.ndim == 2:
        _check_size(*image.shape)
        image = np.repeat(image[..., None], 3, axis=2)
    elif image.ndim == 3:
        if image.shape[2] != 3:
            raise InputError(f"numpy image must have 1 or 3 channels (H, W[, C]), got shape {image.shape}"
                             + (" — drop alpha with cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)"
                                if image.shape[2] == 4 else ""))
        _check_size(*image.shape[:2])
        image = image[..., ::-1]  # BGR → RGB
    else:
        raise InputError(f"numpy image must be (H, W) or (H, W, C), got shape {image.shape}")
    if image.dtype == np.uint8:
        t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)
        return t[None]
    if image.dtype in _NP_FLOATS:
        t = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)).permute(2, 0, 1)
        return _check_float_range(t)[None]
    raise InputError(f"unsupported numpy image dtype {image.dtype}: use uint8 (0-255) or float in [0, 1]")


def _from_torch(image: torch.Tensor) -> torch.Tensor:
    if image.numel() == 0:
        raise InputError(f"empty image (tensor shape {tuple(image.shape)})")
    if image.ndim == 3:
        image = image[None]
    if image.ndim != 4 or image.shape[1] not in (1, 3):
        raise InputError(f"torch image must be (3, H, W) or (B, 3, H, W) (or 1 grey channel), "
                         f"got shape {tuple(image.shape)}")
    _check_size(image.shape[2], image.shape[3])
    if image.dtype == torch.uint8:
        image = image.float() / 255.0
    elif image.is_floating_point():
        image = _check_float_range(image.float() if image.dtype != torch.float32 else image)
    else:
        raise InputError(f"unsupported torch image dtype {image.dtype}: use uint8 (0-255) or float in [0, 1]")
    if image.shape[1] == 1:
        image = image.expand(-1, 3, -1, -1)
    return image


def to_tensor_rgb(image: Any, device: torch.device | str | None = None) -> torch.Tensor:
    """Convert ``image`` (see module doc) to a contiguous ``(B, 3, H, W)`` float32 RGB tensor in [0, 1]."""
    if isinstance(image, np.ndarray):
        t = _from_numpy(image)
    elif isinstance(image, torch.Tensor):
        t = _from_torch(image.detach())
    else:
        raise InputError(f"image must be a numpy array or torch tensor, got {type(image).__name__}")
    if device is not None:
        t = t.to(device)
    return t.contiguous()


def check_batch(images: torch.Tensor) -> torch.Tensor:
    """Validate what a network ``forward`` receives: a float ``(B, 3, H, W)`` tensor, H, W ≥ 16.

    Cheaper than :func:`to_tensor_rgb` (no range scan); raises :class:`InputError` on misuse.
    """
    if not isinstance(images, torch.Tensor):
        raise InputError(f"expected a (B, 3, H, W) tensor, got {type(images).__name__}; use to_tensor_rgb()")
    if images.ndim != 4 or images.shape[1] != 3:
        raise InputError(f"expected a (B, 3, H, W) RGB tensor, got shape {tuple(images.shape)}; use to_tensor_rgb()")
    if not images.is_floating_point():
        raise InputError(f"expected a float RGB tensor in [0, 1], got dtype {images.dtype}; use to_tensor_rgb()")
    if images.shape[0] == 0:
        raise InputError("empty batch")
    _check_size(images.shape[2], images.shape[3])
    return images


def to_gray_uint8(image: torch.Tensor) -> np.ndarray:
    """(3, H, W) float RGB [0, 1] → (H, W) uint8 grey exactly as ``cv2.cvtColor(bgr, COLOR_BGR2GRAY)``
    would give for the 8-bit image it came from."""
    import cv2

    rgb = image.float().mul(255.0).round_().clamp_(0, 255).to(torch.uint8).permute(1, 2, 0).cpu().numpy()
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def module_device(module: torch.nn.Module) -> torch.device:
    """Device of a module's first parameter or buffer (CPU for a module without any)."""
    for t in list(module.parameters()) + list(module.buffers()):
        return t.device
    return torch.device("cpu")
