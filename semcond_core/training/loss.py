"""Dual-softmax loss on the semantically conditioned similarity, with deep supervision.

For one layer's descriptors of two images (L2-normalised rows)::

    C_f = (D¹_t D²_tᵀ) ⊙ (D¹_s D²_sᵀ)          ∈ [−1, 1]^(N0×N1)   (the match-time similarity)
    S   = C_f / τ                                                     (τ = ``temperature``, default 0.1)
    NLL(i, j) = −½ [ log softmax_row(S)[i, j] + log softmax_col(S)[i, j] ]

averaged over the ground-truth matches ``(i, j)`` of the whole batch (a pair with more matches weighs
more; a pair without matches adds nothing). Padded keypoints are masked out of both softmaxes.

**Choice of normalisation / temperature.** The product of two cosines lies in [−1, 1]; a fixed
τ = 0.1 maps it to logits in [−10, 10], enough for a near-one-hot softmax over ~10³ keypoints
(e^10 ≈ 2·10⁴) while keeping gradients alive early in training; a learnable scale would add a parameter
that the matcher (mutual nearest neighbours, invariant to the scale) never uses. ``½(row + col)`` is the
log of LoFTR's ``P = softmax_row · softmax_col`` up to the factor ½, so the loss is on the same scale as
a single cross-entropy. The loss is computed in float32 even under bf16 autocast.

The per-layer losses of :class:`~semcond_core.reasoning.ReasoningModule`'s outputs are averaged
(deep supervision); the last layer's is also reported separately.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

Layers = Sequence[tuple[torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class LossConfig:
    temperature: float = 0.1   # logits = C_f / temperature

    def __post_init__(self) -> None:
        if not self.temperature > 0:
            raise ValueError(f"loss temperature must be > 0, got {self.temperature}")


def product_similarity(dt0: torch.Tensor, ds0: torch.Tensor, dt1: torch.Tensor, ds1: torch.Tensor) -> torch.Tensor:
    """``C_f = (dt0 dt1ᵀ) ⊙ (ds0 ds1ᵀ)`` for batches (B, N0, D) × (B, N1, D) → (B, N0, N1), float32."""
    dt0, ds0, dt1, ds1 = (x.float() for x in (dt0, ds0, dt1, ds1))
    return torch.einsum("bnd,bmd->bnm", dt0, dt1) * torch.einsum("bnd,bmd->bnm", ds0, ds1)


def dual_softmax_nll(sim: torch.Tensor, matches0: torch.Tensor, mask0: torch.Tensor | None = None,
                     mask1: torch.Tensor | None = None, temperature: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum of the dual-softmax NLL over GT matches, and their count.

    ``sim`` (B, N0, N1); ``matches0`` (B, N0) int64: index into image 1 or negative (no GT match);
    masks (B, N) bool, True = real keypoint. Returns ``(nll_sum, n_matches)`` (0-d tensors).
    """
    B, N0, N1 = sim.shape
    logits = sim.float() / temperature
    neg = torch.finfo(logits.dtype).min / 4
    if mask1 is not None:
        logits_r = logits.masked_fill(~mask1[:, None, :].bool(), neg)
    else:
        logits_r = logits
    if mask0 is not None:
        logits_c = logits.masked_fill(~mask0[:, :, None].bool(), neg)
    else:
        logits_c = logits
    log_row = torch.log_softmax(logits_r, dim=2)
    log_col = torch.log_softmax(logits_c, dim=1)
    valid = matches0 >= 0
    if mask0 is not None:
        valid = valid & mask0.bool()
    b, i = torch.nonzero(valid, as_tuple=True)
    j = matches0[b, i]
    nll = -0.5 * (log_row[b, i, j] + log_col[b, i, j])
    return nll.sum(), torch.tensor(float(len(nll)), device=sim.device)


class DualSoftmaxLoss(torch.nn.Module):
    """Deep-supervised dual-softmax loss over every layer of the reasoning module."""

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()

    def forward(self, layers0: Layers, layers1: Layers, matches0: torch.Tensor,
                mask0: torch.Tensor | None = None, mask1: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``layers0/1``: per-layer ``(d_t, d_s)`` of image 0 / 1 (B, N, D). Returns
        ``{"total": mean over layers, "layers": (L,) per-layer losses, "last": last layer, "n_matches"}``."""
        if len(layers0) != len(layers1) or not layers0:
            raise ValueError(f"need the same non-zero number of layers, got {len(layers0)} and {len(layers1)}")
        per_layer = []
        n = None
        for (dt0, ds0), (dt1, ds1) in zip(layers0, layers1):
            total, n = dual_softmax_nll(product_similarity(dt0, ds0, dt1, ds1), matches0, mask0, mask1,
                                        self.config.temperature)
            per_layer.append(total / n.clamp(min=1.0))
        layers = torch.stack(per_layer)
        return {"total": layers.mean(), "layers": layers, "last": layers[-1], "n_matches": n}


@torch.no_grad()
def mutual_nearest(sim: torch.Tensor, mask0: torch.Tensor | None = None,
                   mask1: torch.Tensor | None = None) -> torch.Tensor:
    """Mutual nearest neighbours of a (B, N0, N1) similarity → (B, N0) index into image 1 or −1."""
    sim = sim.float()
    neg = torch.finfo(sim.dtype).min
    if mask0 is not None:
        sim = sim.masked_fill(~mask0[:, :, None].bool(), neg)
    if mask1 is not None:
        sim = sim.masked_fill(~mask1[:, None, :].bool(), neg)
    nn01 = sim.argmax(dim=2)
    nn10 = sim.argmax(dim=1)
    mutual = torch.gather(nn10, 1, nn01) == torch.arange(sim.shape[1], device=sim.device)[None]
    if mask0 is not None:
        mutual &= mask0.bool()
    if mask1 is not None:
        mutual &= torch.gather(mask1.bool(), 1, nn01)
    return torch.where(mutual, nn01, torch.full_like(nn01, -1))


@torch.no_grad()
def match_counts(pred0: torch.Tensor, matches0: torch.Tensor) -> dict[str, int]:
    """Counts for precision/recall of predicted matches ``pred0`` (B, N0; −1 = none) against GT
    ``matches0`` (≥0 match, −1 sure unmatched, −2 ignored). Precision counts only predictions whose
    image-0 keypoint has a label (match or sure negative)."""
    pred = pred0 >= 0
    labelled = matches0 != -2
    correct = pred & (pred0 == matches0)
    return {"correct": int(correct.sum()), "predicted": int((pred & labelled).sum()),
            "gt": int((matches0 >= 0).sum())}


def precision_recall(counts: dict[str, int]) -> tuple[float, float]:
    p = counts["correct"] / counts["predicted"] if counts["predicted"] else 0.0
    r = counts["correct"] / counts["gt"] if counts["gt"] else 0.0
    return p, r
