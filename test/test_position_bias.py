"""Position bias (issue #13): unrelated images must not match at the same pixels, shifted crops must
match at the true shift, and noise pairs must not survive the map builder's verification."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.bench_position_bias import build_variant, noise_pair, noise_stats, shift_stats, shifted_crops

torch.set_num_threads(2)
KP = 1024


@pytest.fixture(scope="module")
def noise():
    rng = np.random.default_rng(3)
    return [noise_pair(rng, "white"), noise_pair(rng, "white"), noise_pair(rng, "smooth")]


@pytest.fixture(scope="module")
def default_method():
    from semcond_core.methods import build_method

    m = build_method("conditioned", max_keypoints=KP, reasoning=False, device="cpu")
    assert m.extractor.extractor.padding == "reflect" and m.extractor.backbone.padding == "reflect"
    return m


def test_noise_pairs_match_like_random_pairs(noise, default_method):
    stats = noise_stats(default_method, noise)
    # uniformly random pairs of 640×480 points: 2.6 % within 50 px, median ~250 px
    assert stats["within_50px_fraction"] < 0.06, stats
    assert stats["median_displacement_px"] > 180, stats
    assert stats["identical_count"] <= 1, stats
    assert stats["pairs_surviving_verification"] == 0, stats


def test_zero_padding_has_the_bias(noise):
    """The measurement can fail: the networks as trained (zero padding) match noise near the same pixels."""
    stats = noise_stats(build_variant("conditioned", "zeros", KP), noise)
    assert stats["within_50px_fraction"] > 0.25, stats
    assert stats["pairs_surviving_verification"] >= 1, stats


def test_shifted_crops_match_at_the_true_shift(default_method, synthetic_small):
    frame = synthetic_small[0].images[0].load_image()
    crops = [(*shifted_crops(frame, s), s) for s in ((37, 23), (-29, 41))]
    stats = shift_stats(default_method, crops)
    assert stats["at_true_shift"] > 100, stats
    assert stats["true_vs_identical"] >= 0.99, stats
