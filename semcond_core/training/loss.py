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

**Optional dustbin** (``dustbin: b``, our addition; off by default). MNN matching never says "no
match", so a loss on GT matches alone lets unmatchable keypoints keep high similarities — on held-out
pairs that shows up as false mutual matches (lower precision) even while the loss falls. With a dustbin
both softmaxes get an extra "no match" entry of constant logit ``b / τ``; GT matches are scored as
above (now against the bin too) and every *sure-unmatched* keypoint (label −1) pays ``−log p(bin)``
in its own softmax. A layer's loss is ``mean positive NLL + negative_weight · mean negative NLL``
(LightGlue weighs its unmatched terms the same way). The bin level ``b`` is a ``C_f`` value, so it is
also the natural match-time ``min_score`` (the checkpoint's is calibrated on validation pairs).

The per-layer losses of :class:`~semcond_core.reasoning.ReasoningModule`'s outputs are averaged
(deep supervision); the last layer's is also reported separately.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

Layers = Sequence[tuple[torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class LossConfig:
    temperature: float = 0.1          # logits = C_f / temperature
    dustbin: float | None = None      # C_f level of the "no match" bin (None: plain dual softmax)
    negative_weight: float = 1.0      # weight of the sure-unmatched keypoints' term (with a dustbin)

    def __post_init__(self) -> None:
        if not self.temperature > 0:
            raise ValueError(f"loss temperature must be > 0, got {self.temperature}")
        if self.dustbin is not None and not -1.0 <= float(self.dustbin) <= 1.0:
            raise ValueError(f"loss dustbin must be in [-1, 1] (a C_f level), got {self.dustbin}")
        if not self.negative_weight >= 0:
            raise ValueError(f"loss negative_weight must be >= 0, got {self.negative_weight}")


def product_similarity(dt0: torch.Tensor, ds0: torch.Tensor, dt1: torch.Tensor, ds1: torch.Tensor) -> torch.Tensor:
    """``C_f = (dt0 dt1ᵀ) ⊙ (ds0 ds1ᵀ)`` for batches (B, N0, D) × (B, N1, D) → (B, N0, N1), float32."""
    dt0, ds0, dt1, ds1 = (x.float() for x in (dt0, ds0, dt1, ds1))
    return torch.einsum("bnd,bmd->bnm", dt0, dt1) * torch.einsum("bnd,bmd->bnm", ds0, ds1)


def _log_dual_softmax(sim: torch.Tensor, mask0, mask1, temperature: float, dustbin: float | None):
    """Row and column log-softmax of ``sim / τ``; with a dustbin, an extra column (rows' softmax) and
    row (columns' softmax) of constant logit ``dustbin / τ`` — returned as (B, N0, N1+1), (B, N0+1, N1)."""
    B, N0, N1 = sim.shape
    logits = sim.float() / temperature
    neg = torch.finfo(logits.dtype).min / 4
    logits_r = logits if mask1 is None else logits.masked_fill(~mask1[:, None, :].bool(), neg)
    logits_c = logits if mask0 is None else logits.masked_fill(~mask0[:, :, None].bool(), neg)
    if dustbin is not None:
        z = float(dustbin) / temperature
        logits_r = torch.cat([logits_r, logits_r.new_full((B, N0, 1), z)], dim=2)
        logits_c = torch.cat([logits_c, logits_c.new_full((B, 1, N1), z)], dim=1)
    return torch.log_softmax(logits_r, dim=2), torch.log_softmax(logits_c, dim=1)


def dual_softmax_nll(sim: torch.Tensor, matches0: torch.Tensor, mask0: torch.Tensor | None = None,
                     mask1: torch.Tensor | None = None, temperature: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum of the dual-softmax NLL over GT matches, and their count.

    ``sim`` (B, N0, N1); ``matches0`` (B, N0) int64: index into image 1 or negative (no GT match);
    masks (B, N) bool, True = real keypoint. Returns ``(nll_sum, n_matches)`` (0-d tensors).
    """
    log_row, log_col = _log_dual_softmax(sim, mask0, mask1, temperature, None)
    return _positive_nll(log_row, log_col, matches0, mask0)


def _positive_nll(log_row, log_col, matches0, mask0) -> tuple[torch.Tensor, torch.Tensor]:
    valid = matches0 >= 0
    if mask0 is not None:
        valid = valid & mask0.bool()
    b, i = torch.nonzero(valid, as_tuple=True)
    j = matches0[b, i]
    nll = -0.5 * (log_row[b, i, j] + log_col[b, i, j])
    return nll.sum(), torch.tensor(float(len(nll)), device=log_row.device)


def dustbin_nll(sim: torch.Tensor, matches0: torch.Tensor, matches1: torch.Tensor, mask0: torch.Tensor | None,
                mask1: torch.Tensor | None, temperature: float, dustbin: float) -> dict[str, torch.Tensor]:
    """Dual softmax with a "no match" bin at ``C_f = dustbin``: GT matches as in :func:`dual_softmax_nll`
    (both softmaxes now include the bin), and every sure-unmatched keypoint (label −1) pays
    ``−log p(bin)`` in its own softmax. Returns sums and counts of both terms."""
    log_row, log_col = _log_dual_softmax(sim, mask0, mask1, temperature, dustbin)
    pos, n_pos = _positive_nll(log_row, log_col, matches0, mask0)
    un0 = matches0 == -1
    un1 = matches1 == -1
    if mask0 is not None:
        un0 = un0 & mask0.bool()
    if mask1 is not None:
        un1 = un1 & mask1.bool()
    neg = -(log_row[..., -1][un0].sum() + log_col[:, -1, :][un1].sum())
    n_neg = (un0.sum() + un1.sum()).float()
    return {"pos": pos, "n_pos": n_pos, "neg": neg, "n_neg": n_neg}


class DualSoftmaxLoss(torch.nn.Module):
    """Deep-supervised dual-softmax loss over every layer of the reasoning module."""

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()

    def forward(self, layers0: Layers, layers1: Layers, matches0: torch.Tensor,
                mask0: torch.Tensor | None = None, mask1: torch.Tensor | None = None,
                matches1: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``layers0/1``: per-layer ``(d_t, d_s)`` of image 0 / 1 (B, N, D); ``matches1`` is needed with a
        dustbin (image 1's sure negatives). Returns ``{"total": mean over layers, "layers": (L,) per-layer
        losses, "last": last layer, "n_matches"}``; with a dustbin a layer's loss is
        ``mean positive NLL + negative_weight · mean negative NLL``."""
        if len(layers0) != len(layers1) or not layers0:
            raise ValueError(f"need the same non-zero number of layers, got {len(layers0)} and {len(layers1)}")
        cfg = self.config
        if cfg.dustbin is not None and matches1 is None:
            raise ValueError("a loss with a dustbin needs matches1 (image 1's labels)")
        per_layer = []
        n = None
        for (dt0, ds0), (dt1, ds1) in zip(layers0, layers1):
            sim = product_similarity(dt0, ds0, dt1, ds1)
            if cfg.dustbin is None:
                total, n = dual_softmax_nll(sim, matches0, mask0, mask1, cfg.temperature)
                per_layer.append(total / n.clamp(min=1.0))
                continue
            t = dustbin_nll(sim, matches0, matches1, mask0, mask1, cfg.temperature, cfg.dustbin)
            n = t["n_pos"]
            per_layer.append(t["pos"] / n.clamp(min=1.0) + cfg.negative_weight * t["neg"] / t["n_neg"].clamp(min=1.0))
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


@torch.no_grad()
def predicted_scores(sim: torch.Tensor, pred0: torch.Tensor, matches0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scores ``C_f`` and correctness of the labelled predictions (those :func:`match_counts` counts),
    flattened over the batch → ``(scores float32, correct bool)``."""
    keep = (pred0 >= 0) & (matches0 != -2)
    b, i = torch.nonzero(keep, as_tuple=True)
    j = pred0[b, i]
    return sim[b, i, j].float(), pred0[b, i] == matches0[b, i]


def calibrate_min_score(scores: torch.Tensor, correct: torch.Tensor, target_correct: int,
                        grid: float = 0.01) -> float | None:
    """The highest threshold (rounded down to ``grid``) that still keeps ``target_correct`` correct
    predictions, i.e. the most precise operating point with at least as many correct matches as the
    reference; ``None`` (no threshold) when even all predictions have fewer correct ones."""
    if target_correct <= 0:
        return float(scores.max()) if len(scores) else None
    order = torch.argsort(scores, descending=True)
    cum = torch.cumsum(correct[order].to(torch.int64), 0)
    hit = torch.nonzero(cum >= target_correct)
    if not len(hit):
        return None
    t = float(scores[order[int(hit[0])]])
    return round(float(np.floor(t / grid + 1e-4) * grid), 6)  # 1e-4: float32 scores such as 0.95 − ε


def precision_recall(counts: dict[str, int]) -> tuple[float, float]:
    p = counts["correct"] / counts["predicted"] if counts["predicted"] else 0.0
    r = counts["correct"] / counts["gt"] if counts["gt"] else 0.0
    return p, r
