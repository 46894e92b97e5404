"""DINOv2 ViT-S/14 (Oquab et al. 2023) patch features, re-implemented to load the official checkpoint.

Architecture as the official ``vit_small`` (patch 14, 384 dim, 12 blocks, 6 heads, MLP ratio 4,
LayerScale, qkv bias, LayerNorm eps 1e-6, a class token, no register tokens, 37×37 learned
position embeddings for the 518 px training size). The checkpoint
(``dinov2_vits14_pretrain.pth``) loads **strictly**: exactly the parameter names and shapes of
``shared/fixtures/dinov2_vits14_state_dict_keys.txt``. Position embeddings are resized to the
input's patch grid like the official ``interpolate_pos_encoding``: bicubic, no antialiasing, with
``scale_factor = (grid + 0.1) / 37`` (the official ``interpolate_offset`` kludge).

Input (as the semantic-conditioning official code): the [0, 1] image resized (bilinear) so the long
edge is ``long_edge`` = 896 px, each side then floored to a multiple of 14 (a single resize to that
size, so the patch grid spans the whole image), ImageNet mean/std. Output: the last block's patch
tokens after the final norm, (B, 384, H'/14, W'/14).

The weights cannot be downloaded by this project: pass a local path, or an http(s) URL which is
then fetched through ``torch.hub`` only because you asked.
"""
from __future__ import annotations

import hashlib
import logging
import math
from pathlib import Path
from typing import Any, ClassVar, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import CheckpointError, InputError
from ..imageio import check_batch
from .base import IMAGENET_MEAN, IMAGENET_STD, SemanticBackbone, normalize_mean_std, resize_image

log = logging.getLogger(__name__)

HOW_TO_GET = ("DINOv2 ViT-S/14 weights are not bundled and cannot be downloaded automatically: get "
              "dinov2_vits14_pretrain.pth (https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/"
              "dinov2_vits14_pretrain.pth) and pass --semantic-weights PATH (or that URL explicitly)")


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v)  # scale 1/sqrt(head_dim), as the official code
        return self.proj(x.transpose(1, 2).reshape(B, N, C))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, N, C)


class DinoVisionTransformer(nn.Module):
    """The ViT-S/14 of DINOv2 with the official parameter names (``block_chunks=0``)."""

    def __init__(self, patch_size: int = 14, dim: int = 384, depth: int = 12, heads: int = 6,
                 mlp_ratio: float = 4.0, img_size: int = 518, interpolate_offset: float = 0.1):
        super().__init__()
        self.patch_size = patch_size
        self.dim = dim
        self.interpolate_offset = interpolate_offset
        n = (img_size // patch_size) ** 2
        self.patch_embed = _PatchEmbed(patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, n + 1, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))  # unused at inference; in the checkpoint
        self.blocks = nn.ModuleList([_Block(dim, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, gh: int, gw: int, dtype: torch.dtype) -> torch.Tensor:
        pos = self.pos_embed.float()
        N = pos.shape[1] - 1
        M = int(math.sqrt(N))
        if gh == M and gw == M:
            return self.pos_embed.to(dtype)
        patch_pos = pos[:, 1:].reshape(1, M, M, self.dim).permute(0, 3, 1, 2)
        sy, sx = (gh + self.interpolate_offset) / M, (gw + self.interpolate_offset) / M
        patch_pos = F.interpolate(patch_pos, scale_factor=(sy, sx), mode="bicubic", antialias=False)
        assert patch_pos.shape[-2:] == (gh, gw), patch_pos.shape
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, gh * gw, self.dim)
        return torch.cat([pos[:, :1], patch_pos], dim=1).to(dtype)

    def forward_features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W), H and W multiples of 14 → (patch features (B, C, H/14, W/14), class token (B, C))."""
        B, _, H, W = x.shape
        gh, gw = H // self.patch_size, W // self.patch_size
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(B, -1, -1).to(t.dtype), t], dim=1)
        t = t + self.interpolate_pos_encoding(gh, gw, t.dtype)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        patches = t[:, 1:].reshape(B, gh, gw, self.dim).permute(0, 3, 1, 2).contiguous()
        return patches, t[:, 0]


def state_dict_sha256(state: Mapping[str, torch.Tensor], length: int = 16) -> str:
    """Content hash of a state dict (names, shapes, float32 values), independent of the file it came from."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().to("cpu", torch.float32).contiguous()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:length]


def load_dinov2_state_dict(weights: str | Path) -> dict[str, torch.Tensor]:
    """Read a checkpoint from a local path, or from an http(s) URL given explicitly by the user."""
    src = str(weights)
    if src.startswith(("http://", "https://")):
        log.info("downloading DINOv2 weights from %s (requested explicitly)", src)
        try:
            state = torch.hub.load_state_dict_from_url(src, map_location="cpu", weights_only=True,
                                                       progress=False)
        except Exception as err:  # network errors come in many types
            raise CheckpointError(f"could not download DINOv2 weights from {src}: {err}. {HOW_TO_GET}") from err
    else:
        path = Path(src).expanduser()
        if not path.is_file():
            raise CheckpointError(f"DINOv2 weights not found: {path}. {HOW_TO_GET}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # unpickling errors come in many types
            from ..checkpoint import load_error_detail

            raise CheckpointError(f"{path} is not a readable torch checkpoint: {load_error_detail(err)}") from err
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{src} is not a DINOv2 state dict (expected a mapping name → tensor)")
    return dict(state)


def load_strict(model: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``model`` requiring exactly its names and shapes; CheckpointError otherwise."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    extra = [k for k in state if k not in own]
    shape = [f"{k} {tuple(state[k].shape)} (expected {tuple(own[k].shape)})"
             for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or extra or shape:
        def fmt(items: list[str]) -> str:
            return ", ".join(items[:5]) + (f" … (+{len(items) - 5})" if len(items) > 5 else "")
        parts = [f"missing: {fmt(missing)}" if missing else "", f"unexpected: {fmt(extra)}" if extra else "",
                 f"wrong shape: {fmt(shape)}" if shape else ""]
        raise CheckpointError(f"{source} is not an official DINOv2 ViT-S/14 checkpoint ("
                              + "; ".join(p for p in parts if p) + f"). {HOW_TO_GET}")
    model.load_state_dict(state, strict=True)


class DinoV2ViTS14Backbone(SemanticBackbone):
    name: ClassVar[str] = "dinov2_vits14"
    out_dim = 384

    def __init__(self, weights: str | Path | Mapping[str, torch.Tensor] | None = None,
                 long_edge: int = 896, multiple: int = 14):
        super().__init__()
        if weights is None:
            raise CheckpointError(f"no weights given for dinov2_vits14. {HOW_TO_GET}")
        if multiple < 14 or multiple % 14:
            raise InputError(f"multiple must be a positive multiple of the patch size 14, got {multiple}")
        if long_edge < multiple:
            raise InputError(f"long_edge must be ≥ {multiple} pixels, got {long_edge}")
        self.long_edge = int(long_edge)
        self.multiple = int(multiple)
        self.stride = 14
        self.vit = DinoVisionTransformer()
        if isinstance(weights, Mapping):
            state, source = dict(weights), "the given state dict"
        else:
            state, source = load_dinov2_state_dict(weights), str(weights)
        load_strict(self.vit, state, source)
        self.weights_sha256 = state_dict_sha256(state)
        self.eval().requires_grad_(False)

    def identity(self) -> dict[str, Any]:
        return {"name": self.name, "long_edge": self.long_edge, "multiple": self.multiple,
                "weights_sha256": self.weights_sha256}

    def network_size(self, H: int, W: int) -> tuple[int, int]:
        s = self.long_edge / max(H, W)
        m = self.multiple
        return max(m, int(round(H * s)) // m * m), max(m, int(round(W * s)) // m * m)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        images = check_batch(images).float()
        x = resize_image(images, self.network_size(*images.shape[-2:]))
        x = normalize_mean_std(x, IMAGENET_MEAN, IMAGENET_STD)
        return self.vit.forward_features(x)[0]
