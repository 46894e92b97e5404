"""The semantic backbone's input resolution for the weight-free conditioned method (issue #12).

The backbone is sampled at keypoints from a stride-8/16 map, so it does not need the image's full
resolution. ``benchmarks/bench_semantic_resolution.py`` measures the speed/accuracy curve on dev pairs
(Herz-Jesus-P25, gap 1–3, 640 px, 1024 keypoints; ``benchmarks/results/semantic_resolution.json``): its
``KEEP`` rule (≥ 98 % of full resolution's correct matches, ≥ 99 % of its precision) allowed 384 px
(correct 356 vs 362, precision 0.851 vs 0.836; 320 px: 354, below the rule). Dev *localization*
(``benchmarks/bench_dev_localization.py``, ``benchmarks/results/dev_localization_*.json``) then showed a
loss at 384 px (bundler-kermit, the native 640×480 scene: one of 4 queries beyond 5 cm; llff-fern median
2.3 → 3.1 cm), so the value below is the next step up, 512 px (checked the same way).

Only the method *without* reasoning uses it: a reasoning checkpoint stores the backbone identity it was
trained with (full resolution for the committed one) and is refused with any other, so with a checkpoint
the backbone keeps its own default. Nothing here changes the backbones themselves
(``EfficientNetLite0Backbone.network_size`` does the resizing).
"""
from __future__ import annotations

#: backbone name → input scale (a factor of the image size) for the weight-free conditioned method
#: (absent = the backbone's own). A *factor*, not a fixed long edge: 512 px measured free on 640 px
#: frames (fountain-P11 resized to 640: AUC@5/10/20 at 1 px 67.3 / 77.1 / 83.1 vs 68.5 / 77.1 / 82.2 at
#: full resolution) but a fixed 512 px cost the same pairs at their native 1024 px 6 points of AUC@10
#: (73.5 vs 79.4), so the backbone sees 0.8 × the image (512 px for 640 px node frames). One-off runs of
#: ``benchmarks.bench_position_bias.fountain_stats`` (README "Semantic input resolution").
WEIGHT_FREE_SCALE: dict[str, float] = {"efficientnet_lite0": 0.8}


def weight_free_semantic_options(semantic: str, reasoning: bool) -> dict:
    """Backbone options the conditioned method adds: the measured input scale when it runs without
    reasoning, nothing otherwise."""
    if reasoning or semantic not in WEIGHT_FREE_SCALE:
        return {}
    return {"scale": WEIGHT_FREE_SCALE[semantic]}
