"""Border padding of the frozen CNNs (semcond_core/padding.py): exact against a hand-padded convolution."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from semcond_core.errors import InputError
from semcond_core.padding import set_border_padding


def _net() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.ReLU(), nn.Conv2d(4, 2, 1), nn.Conv2d(2, 2, 5, padding=2))


def test_zeros_leaves_the_network_as_it_is():
    net, x = _net(), torch.rand(1, 3, 9, 11)
    ref = net(x)
    assert set_border_padding(net, "zeros") == 0
    assert torch.equal(net(x), ref)


@pytest.mark.parametrize("mode", ["reflect", "replicate"])
def test_padded_convolutions_equal_hand_padding(mode):
    net, x = _net(), torch.rand(1, 3, 9, 11)
    c0, c2 = net[0], net[3]
    expected = F.conv2d(F.pad(x, [1, 1, 1, 1], mode=mode), c0.weight, c0.bias)
    expected = net[2](F.relu(expected))
    expected = F.conv2d(F.pad(expected, [2, 2, 2, 2], mode=mode), c2.weight, c2.bias)
    assert set_border_padding(net, mode) == 2  # the 1×1 convolution has no padding to change
    out = net(x)
    assert out.shape == expected.shape and torch.allclose(out, expected, atol=1e-6)
    assert not torch.allclose(out, _net()(x), atol=1e-3)  # and it differs from zero padding


def test_reflect_falls_back_to_replicate_on_tiny_maps():
    net = _net()
    set_border_padding(net, "reflect")
    x = torch.rand(1, 3, 2, 2)  # a 5×5 kernel's padding of 2 cannot reflect a 2×2 map
    c2 = net[3]
    mid = net[2](F.relu(F.conv2d(F.pad(x, [1, 1, 1, 1], mode="reflect"), net[0].weight, net[0].bias)))
    expected = F.conv2d(F.pad(mid, [2, 2, 2, 2], mode="replicate"), c2.weight, c2.bias)
    assert torch.allclose(net(x), expected, atol=1e-6)


def test_tf_same_padding_convolutions():
    from efficientnet_lite_pytorch.utils import Conv2dDynamicSamePadding

    torch.manual_seed(1)
    conv = Conv2dDynamicSamePadding(3, 4, 3, stride=2)
    x = torch.rand(1, 3, 10, 7)
    zero = conv(x)
    assert set_border_padding(conv, "reflect") == 1
    # TF "SAME" for stride 2, kernel 3: 10 rows → 5 (pad 1: 0 top, 1 bottom), 7 columns → 4 (pad 2: 1, 1)
    expected = F.conv2d(F.pad(x, [1, 1, 0, 1], mode="reflect"), conv.weight, conv.bias, stride=2)
    out = conv(x)
    assert out.shape == zero.shape == expected.shape and torch.allclose(out, expected, atol=1e-6)


def test_unknown_mode_refused():
    with pytest.raises(InputError, match="padding must be one of"):
        set_border_padding(_net(), "circular")
    with pytest.raises(InputError, match="only numeric zero padding"):
        set_border_padding(nn.Conv2d(1, 1, 3, padding=1, padding_mode="circular"), "reflect")
