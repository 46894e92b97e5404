"""Border padding of frozen CNNs: zero padding tells a deep network where the image border is.

A CNN with zero padding encodes absolute position in its features (the zeros are a signal every layer
sees near the border, and deep layers spread it over the whole image). For descriptors that is a
*position bias*: two unrelated images (random noise) then give mutual nearest neighbours at nearby
pixels, which favours small motions and survives geometric verification as a near-identity geometry.
Measured here (``benchmarks/bench_position_bias.py``, README "Position bias"): on white-noise pairs the
median displacement of XFeat MNN matches is 26 px (uniformly random matches: ~250 px) and 63 % lie
within 50 px; with reflection padding in every convolution of both networks it is ~265 px and 3 %
(chance: 2.6 %), at no cost on the Strecha fountain pairs for the conditioned method.

:func:`set_border_padding` switches the padded convolutions of a loaded network (``nn.Conv2d`` with
``padding > 0`` and EfficientNet's TF-"SAME" dynamic-padding convolutions) to ``reflect`` or
``replicate`` padding; ``zeros`` leaves the network as it is. Reflection needs the padding to be smaller
than the feature map (tiny inputs at stride 32): there it falls back to ``replicate`` for that call.
"""
from __future__ import annotations

import math
import types

import torch
import torch.nn.functional as F
from torch import nn

from .errors import InputError

PADDINGS = ("zeros", "reflect", "replicate")


def _mode_for(x: torch.Tensor, pad: list[int], mode: str) -> str:
    """``reflect`` needs every pad smaller than its dimension; otherwise ``replicate``."""
    if mode == "reflect" and (max(pad[0], pad[1]) >= x.shape[-1] or max(pad[2], pad[3]) >= x.shape[-2]):
        return "replicate"
    return mode


def _same_pads(conv: nn.Conv2d, x: torch.Tensor) -> list[int]:
    """TF "SAME" pads [left, right, top, bottom] (EfficientNet's dynamic-padding convolution)."""
    ih, iw = x.shape[-2:]
    kh, kw = conv.weight.shape[-2:]
    sh, sw = conv.stride
    pad_h = max((math.ceil(ih / sh) - 1) * sh + (kh - 1) * conv.dilation[0] + 1 - ih, 0)
    pad_w = max((math.ceil(iw / sw) - 1) * sw + (kw - 1) * conv.dilation[1] + 1 - iw, 0)
    return [pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2]


def _padded_forward(mode: str, same: bool):
    def forward(self: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
        if same:
            pad = _same_pads(self, x)
        else:
            ph, pw = self._semcond_padding
            pad = [pw, pw, ph, ph]
        if any(pad):
            x = F.pad(x, pad, mode=_mode_for(x, pad, mode))
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)

    return forward


def set_border_padding(net: nn.Module, mode: str) -> int:
    """Switch the padded convolutions of ``net`` to ``mode`` padding (in place); returns how many."""
    if mode not in PADDINGS:
        raise InputError(f"padding must be one of {', '.join(PADDINGS)}, got {mode!r}")
    if mode == "zeros":
        return 0
    count = 0
    for module in net.modules():
        if not isinstance(module, nn.Conv2d):
            continue
        same = type(module).__name__ == "Conv2dDynamicSamePadding"
        if not same:
            if isinstance(module.padding, str) or module.padding_mode != "zeros":
                raise InputError(f"cannot change the padding of {module}: only numeric zero padding is handled")
            if not any(module.padding):
                continue
            module._semcond_padding = tuple(module.padding)
        module.forward = types.MethodType(_padded_forward(mode, same), module)
        count += 1
    return count
