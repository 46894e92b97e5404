"""Checkpoint selection that cannot trade away correct matches (``train.select: precision_and_correct``).

Step 0 is the weight-free variant (identity init), so it is the reference: a validation is *eligible* only
when its product-MNN precision **and** its number of correct matches are both at least step 0's (on the
same validation pairs, without a threshold); among the eligible ones the best has the highest
``(precision / precision₀) · (correct / correct₀)``. Step 0 itself is eligible with score 1, so the
selected checkpoint is never worse than the weight-free variant on either figure.

Thresholds: a calibrated match-time ``min_score`` is kept only if it cuts no correct match
(:func:`kept_min_score`: the validation calibrates it to keep all of the model's own correct matches, and it
is dropped when that failed).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence


@dataclass(frozen=True)
class Reference:
    """Step 0's validation figures (the weight-free variant)."""

    precision: float
    correct: int

    @staticmethod
    def of(val: Mapping) -> "Reference":
        return Reference(float(val["val_precision"]), int(val["val_correct"]))


def selection_gain(val: Mapping, ref: Reference) -> float | None:
    """``(p / p₀) · (c / c₀)`` when neither precision nor correct matches fall below step 0, else ``None``."""
    p, c = float(val["val_precision"]), int(val["val_correct"])
    if p < ref.precision or c < ref.correct:
        return None
    rp = p / ref.precision if ref.precision > 0 else 1.0
    rc = c / ref.correct if ref.correct > 0 else 1.0
    return rp * rc


def select_best(vals: Sequence[Mapping], ref: Reference) -> Mapping | None:
    """The eligible validation row with the highest gain (the earliest on ties); ``None`` if none is eligible."""
    best, best_gain = None, None
    for v in vals:
        g = selection_gain(v, ref)
        if g is not None and (best_gain is None or g > best_gain):
            best, best_gain = v, g
    return best


def kept_min_score(val: Mapping) -> float | None:
    """The calibrated ``min_score`` when it keeps every correct match of the model's (else ``None``)."""
    t = val.get("val_min_score")
    if t is None:
        return None
    if int(val.get("val_correct_at_min_score", -1)) < int(val["val_correct"]):
        return None
    return float(t)


__all__ = ["Reference", "selection_gain", "select_best", "kept_min_score"]
