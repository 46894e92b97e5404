"""Semantic backbones (EfficientNet-Lite0), keypoint sampling and global descriptors."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from semcond_core.errors import CheckpointError, InputError
from semcond_core.imageio import to_tensor_rgb
from semcond_core.semantic import BACKBONES, build_backbone, global_descriptor, sample_at_keypoints

torch.set_num_threads(2)


def shared_data() -> Path:
    return Path(os.environ.get("SEMCOND_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def cell_centre_map(h: int, w: int, W: int, H: int) -> torch.Tensor:
    """(2, h, w) map whose value is the image pixel (x, y) of each cell centre (align_corners=False)."""
    xs = (torch.arange(w, dtype=torch.float64) + 0.5) * W / w - 0.5
    ys = (torch.arange(h, dtype=torch.float64) + 0.5) * H / h - 0.5
    return torch.stack([xs.view(1, w).expand(h, w), ys.view(h, 1).expand(h, w)])


def test_sampling_reproduces_linear_map():
    """A map linear in its cell-centre coordinates samples back each keypoint's own coordinates."""
    W, H, w, h = 320, 240, 20, 15  # stride 16
    fmap = cell_centre_map(h, w, W, H)
    g = torch.Generator().manual_seed(0)
    # interior: at least two cells (bicubic support) away from the border cell centres
    kp = torch.rand(200, 2, generator=g, dtype=torch.float64) * torch.tensor([W - 80.0, H - 80.0]) + 40.0
    out = sample_at_keypoints(fmap, kp, (W, H), mode="bilinear")
    assert out.shape == (200, 2)
    torch.testing.assert_close(out, kp, atol=1e-9, rtol=0)
    # bicubic (A = -0.75) is exact on a linear map at cell centres and half-cell points only …
    cx = (torch.arange(4, 32, dtype=torch.float64) / 2 + 0.5) * 16 - 0.5  # centres and midpoints
    pts = torch.stack([cx, torch.full_like(cx, 119.5)], 1)
    torch.testing.assert_close(sample_at_keypoints(fmap, pts, (W, H)), pts, atol=1e-9, rtol=0)
    # … and within 0.05 cell elsewhere
    assert float((sample_at_keypoints(fmap, kp, (W, H)) - kp).abs().max()) < 0.05 * 16
    # a (1, C, h, w) float32 map works the same
    torch.testing.assert_close(sample_at_keypoints(fmap[None].float(), pts.float(), (W, H)), pts.float(),
                               atol=1e-3, rtol=0)
    # the convention matters: without the +0.5 pixel-centre shift every sample is off by half a pixel
    wrong = torch.nn.functional.grid_sample(fmap[None], (kp / torch.tensor([W, H]) * 2 - 1).view(1, -1, 1, 2),
                                            mode="bilinear", align_corners=False)[0, :, :, 0].t()
    assert float((wrong - kp).abs().min()) > 0.4


def test_sampling_border_and_empty():
    fmap = torch.full((4, 6, 8), 2.5)
    corners = torch.tensor([[0.0, 0.0], [127.0, 95.0], [0.0, 95.0]])
    torch.testing.assert_close(sample_at_keypoints(fmap, corners, (128, 96)), torch.full((3, 4), 2.5))
    assert sample_at_keypoints(fmap, torch.zeros(0, 2), (128, 96)).shape == (0, 4)
    with pytest.raises(InputError, match="keypoints must be"):
        sample_at_keypoints(fmap, torch.zeros(5, 3), (128, 96))
    with pytest.raises(InputError, match="fmap must be"):
        sample_at_keypoints(torch.zeros(2, 4, 6, 8), corners, (128, 96))


def test_global_descriptor_is_l2_normalised_gem():
    g = torch.Generator().manual_seed(1)
    fmap = torch.randn(2, 5, 4, 6, generator=g)
    out = global_descriptor(fmap)
    expected = fmap.clamp(min=1e-6).pow(3).mean((2, 3)).pow(1 / 3)
    expected = expected / expected.norm(dim=1, keepdim=True)
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))


@pytest.fixture(scope="module")
def effnet():
    return build_backbone("efficientnet_lite0")


def test_efficientnet_shapes_and_grid(effnet):
    assert effnet.layers == ("block_4", "block_10") and effnet.out_dim == 152 and effnet.stride == 8
    x = torch.rand(2, 3, 240, 320, generator=torch.Generator().manual_seed(2))
    f = effnet(x)
    assert effnet.network_size(240, 320) == (256, 320)
    assert f.shape == (2, 152, 32, 40) and f.dtype == torch.float32 and not f.requires_grad
    # concatenated layers are each L2-normalised over channels
    torch.testing.assert_close(f[:, :40].norm(dim=1), torch.ones(2, 32, 40), atol=1e-4, rtol=0)
    torch.testing.assert_close(f[:, 40:].norm(dim=1), torch.ones(2, 32, 40), atol=1e-4, rtol=0)
    # deterministic and batch-independent
    torch.testing.assert_close(effnet(x[1:]), f[1:], atol=1e-4, rtol=1e-4)
    assert torch.equal(effnet(x[:1]), effnet(x[:1]))


@pytest.mark.parametrize("layers, dim, stride", [(("block_10",), 112, 16), (("head",), 1280, 32),
                                                 (("block_15", "block_7"), 400, 16)])
def test_efficientnet_layer_options(layers, dim, stride):
    bb = build_backbone("efficientnet_lite0", layers=layers, long_edge=128)
    f = bb(torch.rand(1, 3, 100, 200))
    assert bb.out_dim == dim and f.shape == (1, dim, 64 // stride, 128 // stride)
    assert bb.identity()["layers"] == sorted(layers, key=lambda n: int(n.split("_")[1]) if "_" in n else 99)


def test_efficientnet_classifies_fountain(effnet):
    path = shared_data() / "strecha" / "fountain-P11" / "images" / "0004.jpg"
    if not path.is_file():
        pytest.skip(f"shared data not available: {path}")
    img = cv2.imread(str(path))
    top5 = effnet.classify(to_tensor_rgb(img)).topk(5).indices[0].tolist()
    assert top5[0] == 708, top5  # pedestal
    assert {406, 562} & set(top5), top5  # altar / fountain


def test_efficientnet_identity_and_errors(effnet, tmp_path):
    ident = effnet.identity()
    assert ident["name"] == "efficientnet_lite0" and len(ident["weights_sha256"]) == 16
    assert ident["normalization"] == "imagenet"
    with pytest.raises(InputError, match="unknown EfficientNet-Lite0 layer.*block_10"):
        build_backbone("efficientnet_lite0", layers=("block_99",))
    with pytest.raises(CheckpointError, match="not found"):
        build_backbone("efficientnet_lite0", weights=str(tmp_path / "missing.pth"))
    bogus = tmp_path / "bogus.pth"
    torch.save({"conv.weight": torch.zeros(3)}, bogus)
    with pytest.raises(CheckpointError, match="not an EfficientNet-Lite0 checkpoint"):
        build_backbone("efficientnet_lite0", weights=str(bogus))
    with pytest.raises(InputError, match="B, 3, H, W"):
        effnet(torch.rand(3, 64, 64))


def test_backbone_registry():
    assert set(BACKBONES) >= {"efficientnet_lite0", "dinov2_vits14"}
    with pytest.raises(InputError, match="unknown semantic backbone 'clip'.*dinov2_vits14, efficientnet_lite0"):
        build_backbone("clip")
    with pytest.raises(CheckpointError, match="--semantic-weights PATH"):
        build_backbone("dinov2_vits14")
    with pytest.raises(InputError, match="bad options"):
        build_backbone("efficientnet_lite0", nonsense=True)


def test_semantic_features_at_keypoints_end_to_end(effnet):
    """XFeat keypoints → sampled semantic descriptors: one row per keypoint, the map's channel count."""
    from semcond_core.extract import build_extractor
    rng = np.random.default_rng(3)
    img = cv2.resize((rng.random((30, 40, 3)) * 255).astype(np.uint8), (200, 150), interpolation=cv2.INTER_CUBIC)
    x = to_tensor_rgb(img)
    ks = build_extractor("xfeat", max_keypoints=100)(x)[0]
    d = sample_at_keypoints(effnet(x)[0], ks.keypoints, (200, 150))
    assert d.shape == (len(ks), 152) and bool(torch.isfinite(d).all())
