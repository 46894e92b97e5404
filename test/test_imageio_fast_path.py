"""imageio's uint8 fast path (camera frames): bit-identical to the general formula ``float(x) / 255`` with the BGR →
RGB flip, on odd sizes, strides, memory orders and read-only buffers (the node's raw image views)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from semcond_core.imageio import to_tensor_rgb


def reference(image: np.ndarray) -> torch.Tensor:
    """The general path, written out: grey repeated to 3 channels, BGR flipped, float32 division by 255."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    rgb = np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image[..., ::-1]
    out = np.ascontiguousarray(rgb).astype(np.float32) / np.float32(255.0)
    return torch.from_numpy(np.ascontiguousarray(out.transpose(2, 0, 1)))[None]


def _views():
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    grey = rng.integers(0, 256, (41, 49), dtype=np.uint8)
    bgr[0, 0] = (0, 128, 255)
    readonly = np.frombuffer(b"\x01" * 7 + bgr.tobytes(), np.uint8, count=bgr.size, offset=7).reshape(bgr.shape)
    readonly_grey = np.frombuffer(grey.tobytes(), np.uint8).reshape(grey.shape)
    padded = np.zeros((37, 60, 3), np.uint8)
    padded[:, :53] = bgr
    return {
        "bgr": bgr, "grey": grey, "grey_hw1": grey[..., None], "bgr_row_padded": padded[:, :53],
        "bgr_strided": bgr[::2, 1::3], "bgr_flipped": bgr[::-1, ::-1], "bgr_fortran": np.asfortranarray(bgr),
        "grey_fortran": np.asfortranarray(grey), "grey_strided": grey[1::2, ::3],
        "bgr_readonly_unaligned": readonly, "grey_readonly": readonly_grey,
    }


@pytest.mark.parametrize("name", sorted(_views()))
def test_uint8_fast_path_is_bit_identical(name):
    image = _views()[name]
    before = image.copy()
    got = to_tensor_rgb(image)
    ref = reference(image)
    assert got.dtype == torch.float32 and got.is_contiguous()
    assert tuple(got.shape) == (1, 3, image.shape[0], image.shape[1])
    assert torch.equal(got, ref)
    assert np.array_equal(image, before)   # the caller's pixels are never touched


def test_channel_order_is_rgb():
    px = np.zeros((16, 16, 3), np.uint8)
    px[..., 0] = 10   # B
    px[..., 2] = 250  # R
    t = to_tensor_rgb(px)[0]
    assert float(t[0, 0, 0]) == pytest.approx(250 / 255) and float(t[2, 0, 0]) == pytest.approx(10 / 255)
