"""Descriptor reasoning: projections + attention layers that condition texture descriptors on semantics.

Formulation (Cadar et al., ACCV 2024, Sec. 3; DESIGN.md "The method", step 2). Both raw inputs are
L2-normalised and linearly projected to ``dim``: ``t0 = P_t(D*_t)``, ``s0 = P_s(D*_s)``. Then, for
layer ``i = 0 .. L-1``::

    t_{i+1} = A^t_i(query=t_i, keys/values = s0 if i is even else t0)
    s_{i+1} = A^s_i(query=s_i, keys/values = s0)

where ``A(x, r) = x + MLP([x, W_o · attn(W_q x, W_k r, W_v r)])`` is LightGlue's attention block
(MLP = Linear(2d, r·d) → LayerNorm → GELU → Linear(r·d, d)) without positional encoding. Every layer's
``(t_{i+1}, s_{i+1})``, L2-normalised, is returned for deep supervision; the last pair is the output.

**Which formulation.** We follow the *paper*: the evolving descriptor is the query and the raw
(projected) features are keys/values. The official code swaps the roles (raw features query the
evolving descriptors). We chose the paper's version because (a) it is the one the paper describes and
the DESIGN card specifies, so the text, the figures' wording and the code agree; (b) with the evolving
descriptor as query, the alternation "aggregate semantic context / aggregate texture context" means
literally what it says — each keypoint's message is a mixture of *raw* semantic or texture features,
which keeps the per-layer behaviour inspectable and testable (a per-keypoint change of the texture input
stays local to that keypoint in layer 0 and spreads in layer 1, see ``test_reasoning.py``); (c) the
weights are trained by this project, so nothing forces compatibility with the official checkpoints.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class ReasoningConfig:
    texture_dim: int          # raw texture descriptor size (XFeat: 64, SIFT: 128)
    semantic_dim: int         # raw semantic descriptor size (backbone channels)
    dim: int = 256            # shared descriptor size after projection
    layers: int = 5           # attention layers (paper: 5)
    heads: int = 1            # attention heads (official training config: 1)
    mlp_ratio: int = 2        # MLP hidden size = mlp_ratio * dim (LightGlue: 2)
    dropout: float = 0.0
    init: str = "identity"    # "identity": starts as the weight-free product of raw cosines; "default": PyTorch's
    #: keys/values of every attention layer: only the first (best-scored) this many keypoints; None = all.
    #: Attention then costs N·M instead of N², every keypoint still gets a refined descriptor.
    attention_keypoints: int | None = None

    def __post_init__(self) -> None:
        for name in ("texture_dim", "semantic_dim", "dim", "layers", "heads", "mlp_ratio"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ReasoningConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.attention_keypoints is not None and int(self.attention_keypoints) < 1:
            raise ValueError(f"ReasoningConfig.attention_keypoints must be >= 1 or None, got {self.attention_keypoints}")
        if self.dim % self.heads:
            raise ValueError(f"ReasoningConfig.dim ({self.dim}) must be divisible by heads ({self.heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ReasoningConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.init not in INITS:
            raise ValueError(f"ReasoningConfig.init must be one of {', '.join(INITS)}, got {self.init!r}")


INITS = ("identity", "default")


class AttentionBlock(nn.Module):
    """LightGlue-style attention block (no positional encoding): ``x + MLP([x, attn(x → source)])``."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 2, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.to_q = nn.Linear(dim, dim)
        self.to_kv = nn.Linear(dim, 2 * dim)
        self.out_proj = nn.Linear(dim, dim)
        hidden = mlp_ratio * dim
        self.ffn = nn.Sequential(
            nn.Linear(2 * dim, hidden),
            nn.LayerNorm(hidden, elementwise_affine=True),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, dim),
        )

    def forward(self, x: torch.Tensor, source: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, N, d) queries (evolving descriptors); source: (B, M, d) keys/values;
        key_mask: (B, M) bool, True = the key takes part (every row needs at least one True)."""
        q = self.to_q(x).unflatten(-1, (self.heads, -1)).transpose(1, 2)          # B h N dh
        k, v = self.to_kv(source).unflatten(-1, (self.heads, -1, 2)).transpose(1, 2).unbind(-1)
        attn_mask = None if key_mask is None else key_mask[:, None, None, :]
        context = F.scaled_dot_product_attention(
            q.contiguous(), k.contiguous(), v.contiguous(), attn_mask=attn_mask,
            dropout_p=self.dropout if self.training else 0.0)
        message = self.out_proj(context.transpose(1, 2).flatten(-2))
        return x + self.ffn(torch.cat([x, message], dim=-1))


class ReasoningModule(nn.Module):
    """Projections + ``L`` attention layers; ``forward`` returns every layer's L2-normalised (d_t, d_s).

    Inputs are L2-normalised inside ``forward`` (so the raw semantic feature scale of a backbone does not
    matter); padded keypoints are excluded from attention with ``mask`` and come out as zero rows.
    """

    def __init__(self, config: ReasoningConfig) -> None:
        super().__init__()
        self.config = config
        d = config.dim
        self.proj_texture = nn.Linear(config.texture_dim, d)
        self.proj_semantic = nn.Linear(config.semantic_dim, d)
        self.texture_layers = nn.ModuleList(
            AttentionBlock(d, config.heads, config.mlp_ratio, config.dropout) for _ in range(config.layers))
        self.semantic_layers = nn.ModuleList(
            AttentionBlock(d, config.heads, config.mlp_ratio, config.dropout) for _ in range(config.layers))
        if config.init == "identity":
            self.reset_to_identity()

    @torch.no_grad()
    def reset_to_identity(self) -> None:
        """Initialise so that the untrained module computes the weight-free conditioned similarity.

        Projections become isometries (orthonormal columns, zero bias; a raw size above ``dim`` gets
        orthonormal rows instead, a projection) and every block's last FFN layer is zeroed, so each residual
        block starts as the identity: the output is ``(P_t x̂_t, P_s x̂_s)`` and ``C_f`` equals the product of
        the raw cosines exactly. Training then starts from the method's weight-free variant instead of a
        random similarity (the zero layers still get gradients through the FFN's hidden activations). Our
        choice, not the paper's (which does not state one); ``init: default`` restores PyTorch's.
        """
        for proj in (self.proj_texture, self.proj_semantic):
            nn.init.orthogonal_(proj.weight)
            nn.init.zeros_(proj.bias)
        for block in (*self.texture_layers, *self.semantic_layers):
            last = block.ffn[-1]
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)

    @staticmethod
    def texture_source(layer: int) -> str:
        """Keys/values of texture layer ``layer``: "semantic" (even) or "texture" (odd)."""
        return "semantic" if layer % 2 == 0 else "texture"

    def forward(self, desc_t: torch.Tensor, desc_s: torch.Tensor,
                mask: torch.Tensor | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """desc_t (B, N, Dt), desc_s (B, N, Ds), mask (B, N) bool (True = real keypoint) or None.

        Returns ``layers`` pairs ``(d_t, d_s)``, each (B, N, dim), L2-normalised; the last is the output.
        """
        cfg = self.config
        if desc_t.dim() != 3 or desc_s.dim() != 3 or desc_t.shape[:2] != desc_s.shape[:2]:
            raise ValueError(f"expected desc_t (B,N,{cfg.texture_dim}) and desc_s (B,N,{cfg.semantic_dim}) with the "
                             f"same B,N; got {tuple(desc_t.shape)} and {tuple(desc_s.shape)}")
        if desc_t.shape[-1] != cfg.texture_dim or desc_s.shape[-1] != cfg.semantic_dim:
            raise ValueError(f"reasoning module takes texture dim {cfg.texture_dim} and semantic dim "
                             f"{cfg.semantic_dim}; got {desc_t.shape[-1]} and {desc_s.shape[-1]}")
        B, N = desc_t.shape[:2]
        if N == 0:
            empty = desc_t.new_zeros((B, 0, cfg.dim))
            return [(empty, empty.clone()) for _ in range(cfg.layers)]

        key_mask = None
        if mask is not None:
            mask = mask.to(device=desc_t.device, dtype=torch.bool)
            if mask.shape != (B, N):
                raise ValueError(f"mask must be (B, N) = ({B}, {N}), got {tuple(mask.shape)}")
            # A batch entry without any real keypoint would give an all -inf attention row (NaN): let it
            # attend to its padding, whose outputs are zeroed below anyway.
            key_mask = mask | ~mask.any(dim=1, keepdim=True)
        m = N if cfg.attention_keypoints is None else min(N, int(cfg.attention_keypoints))
        if key_mask is not None and m < N:  # keys = the first m keypoints (inputs come best-scored first)
            key_mask = key_mask[:, :m] | ~key_mask[:, :m].any(dim=1, keepdim=True)

        t0 = self.proj_texture(F.normalize(desc_t, dim=-1))
        s0 = self.proj_semantic(F.normalize(desc_s, dim=-1))
        t, s = t0, s0
        outputs: list[tuple[torch.Tensor, torch.Tensor]] = []
        for i in range(cfg.layers):
            source = s0 if self.texture_source(i) == "semantic" else t0
            t = self.texture_layers[i](t, source[:, :m], key_mask)
            s = self.semantic_layers[i](s, s0[:, :m], key_mask)
            dt, ds = F.normalize(t, dim=-1), F.normalize(s, dim=-1)
            if mask is not None:
                keep = mask[..., None].to(dt.dtype)
                dt, ds = dt * keep, ds * keep
            outputs.append((dt, ds))
        return outputs
