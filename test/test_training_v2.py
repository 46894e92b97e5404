"""Reasoning module v2 (issue #13): pair selection of posed scenes, photo folders, the training data config,
checkpoint selection that cannot trade away correct matches, the backbone scale a checkpoint brings."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from semcond_core.training import pairs_data as pdata
from semcond_core.training import view_pairs as vp
from semcond_core.training.config import HomographySource, MultiviewSource, SyntheticSource, config_from_dict, load_config
from semcond_core.training.selection import Reference, kept_min_score, select_best, selection_gain

torch.set_num_threads(2)
REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------ frame pairs


def ring(n: int, radius: float = 4.0) -> list[np.ndarray]:
    """cam_from_world of n cameras on a circle, all looking at the origin."""
    out = []
    for k in range(n):
        a = 2 * math.pi * k / n
        c = np.array([radius * math.cos(a), 0.0, radius * math.sin(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in the world
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        out.append(T)
    return out


def test_nearest_pairs_on_a_ring_are_the_neighbours_within_the_angle():
    cams = ring(12)  # 30 degrees between neighbours
    assert np.allclose(np.diag(vp.axis_angles_deg(cams)), 0) and abs(vp.axis_angles_deg(cams)[0, 1] - 30) < 1e-6
    assert np.allclose(vp.centres(cams)[3], [0.0, 0.0, 4.0], atol=1e-9)
    pairs = vp.nearest_pairs(cams, neighbors=2, max_angle_deg=45)
    assert pairs == sorted({(min(i, (i + 1) % 12), max(i, (i + 1) % 12)) for i in range(12)})
    # the 60-degree neighbours are the next nearest, but beyond the angle limit
    assert vp.nearest_pairs(cams, neighbors=4, max_angle_deg=45) == pairs
    wider = vp.nearest_pairs(cams, neighbors=4, max_angle_deg=65)
    assert len(wider) == 24 and (0, 2) in wider and (0, 3) not in wider


def test_gap_pairs_cap_and_subsample_are_bounded_and_seeded():
    assert vp.gap_pairs(4, 2) == [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3)]
    pairs = vp.gap_pairs(50, 3)
    a = vp.cap_pairs(pairs, 20, (0, 1))
    assert len(a) == 20 and a == vp.cap_pairs(pairs, 20, (0, 1)) and a != vp.cap_pairs(pairs, 20, (0, 2))
    assert set(a) <= set(pairs) and a == sorted(a, key=pairs.index)
    assert vp.cap_pairs(pairs, None, (0,)) == pairs
    assert vp.subsample_frames(10, None) == list(range(10)) and vp.subsample_frames(10, 4) == [0, 3, 6, 9]
    with pytest.raises(ValueError, match="unknown pair rule"):
        vp.select_view_pairs(ring(3), "random")


def test_photo_folder_listing_recursive_and_capped(tmp_path):
    import cv2

    img = np.full((40, 50, 3), 128, np.uint8)
    for rel in ("a/1.jpg", "a/2.png", "b/c/3.jpg", "top.jpg", "a/skip.depth.png"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / rel), img)
    assert [p.name for p in pdata.list_images(tmp_path)] == ["top.jpg"]
    assert [p.relative_to(tmp_path).as_posix() for p in pdata.list_images(tmp_path, recursive=True)] == \
        ["a/1.jpg", "a/2.png", "b/c/3.jpg", "top.jpg"]


# ------------------------------------------------------------------------------------ the v2 config


def test_v2_config_keeps_fountain_and_fern_out_and_uses_the_product_identity():
    from semcond_core.semantic.resolution import WEIGHT_FREE_SCALE

    path = REPO / "configs" / "train_v2.yaml"
    cfg = load_config(path)
    specs = {s.split: [] for s in cfg.data.sources}
    for s in cfg.data.sources:
        specs[s.split].append(s.dataset if isinstance(s, MultiviewSource) else s.images)
    everything = " ".join(x for v in specs.values() for x in v).lower()
    assert "fountain" not in everything and "llff-fern" not in everything  # the held-out test scenes
    assert specs["val"] == [s for s in specs["val"] if "ngp-kangaroo" in s] and specs["val"]
    assert not any("ngp-kangaroo" in s for s in specs["train"])
    trained = " ".join(specs["train"])
    for scene in ("Herz-Jesus-P25", "nerf-beer", "nerf-bird", "bundler-kermit", "statue-of-liberty", "photos"):
        assert scene in trained, scene
    homo = [s for s in cfg.data.sources if isinstance(s, HomographySource)]
    assert homo and homo[0].recursive and homo[0].homography.max_perspective >= 0.4
    # every source is bounded (the cache build is CPU work too)
    for s in cfg.data.sources:
        if isinstance(s, MultiviewSource) and s.pairs == "nearest":
            assert s.max_pairs is not None
    assert homo[0].max_images is not None
    # the features are those of the product's weight-free default: its backbone scale (padding: the default)
    assert dict(cfg.semantic_options) == {"scale": WEIGHT_FREE_SCALE["efficientnet_lite0"]}
    assert cfg.train.select == "precision_and_correct" and cfg.model.init == "identity"
    assert cfg.model.dim >= 152  # identity init is exact only when dim >= the raw semantic size
    assert "fountain" in path.read_text().split("HELD OUT")[1].split("\n")[0].lower()


def test_cache_key_follows_the_input_identity():
    from semcond_core.conditioned import ConditionedExtractor

    raw = {"semantic_options": {"scale": 0.8},
           "data": {"sources": [{"kind": "synthetic", "seeds": [1]}]}, "train": {"device": "cpu"}}
    cfg = config_from_dict(raw)
    ident = pdata.input_identity_of(ConditionedExtractor(pdata.extractor_config(cfg)))
    assert ident["semantic"]["scale"] == 0.8
    assert ident["semantic"]["padding"] == "reflect" and ident["extractor"]["padding"] == "reflect"
    key = pdata.cache_key(cfg, ident)
    other = dict(ident, semantic={**ident["semantic"], "padding": "zeros"})
    assert pdata.cache_key(cfg, other) != key
    assert pdata.cache_key(config_from_dict({**raw, "semantic_options": {}}), ident) != key


@pytest.mark.parametrize("text, match", [
    ("pairs: random", "pairs = 'random'"),
    ("max_pairs: 0", "max_pairs = 0"),
    ("max_angle_deg: 0", "max_angle_deg = 0"),
    ("max_frames: 1", "max_frames = 1"),
])
def test_v2_source_options_are_checked(tmp_path, text, match):
    from semcond_core.errors import InputError

    key, value = text.split(": ")
    src = {"kind": "multiview", "dataset": "colmap:/x", key: value if key == "pairs" else float(value)}
    with pytest.raises(InputError, match=match):
        config_from_dict({"data": {"sources": [src]}})


# ------------------------------------------------------------------------------------ selection


def row(step: int, p: float, c: int, **kw) -> dict:
    return {"step": step, "val_precision": p, "val_correct": c, **kw}


def test_selection_never_trades_correct_matches_for_precision():
    ref = Reference.of(row(0, 0.60, 100))
    rows = [row(0, 0.60, 100), row(1, 0.80, 99), row(2, 0.59, 200), row(3, 0.66, 105), row(4, 0.62, 120)]
    assert selection_gain(rows[1], ref) is None and selection_gain(rows[2], ref) is None
    assert selection_gain(rows[0], ref) == pytest.approx(1.0)
    assert selection_gain(rows[3], ref) == pytest.approx(1.1 * 1.05)
    assert select_best(rows, ref)["step"] == 4  # 1.0333 * 1.2 = 1.24 > 1.155
    assert select_best(rows[:3], ref)["step"] == 0  # only step 0 is eligible
    assert select_best(rows[1:3], ref) is None


def test_min_score_is_kept_only_when_it_cuts_no_correct_match():
    assert kept_min_score(row(5, 0.7, 100, val_min_score=0.4, val_correct_at_min_score=100)) == 0.4
    assert kept_min_score(row(5, 0.7, 100, val_min_score=0.4, val_correct_at_min_score=99)) is None
    assert kept_min_score(row(5, 0.7, 100, val_min_score=None)) is None


# ------------------------------------------------------------------------------------ the train loop

SYN = {"kind": "synthetic", "seeds": [7], "n_map": 10, "n_test": 0, "width": 256, "height": 192,
       "max_pairs": 6, "covisibility": [0.15, 0.95], "split": "train"}
SYN_SOURCE = SyntheticSource(seeds=(7,), n_map=10, n_test=0, width=256, height=192, max_pairs=6,
                             covisibility=(0.15, 0.95))


@pytest.fixture(scope="module")
def strict_run(tmp_path_factory):
    """A tiny run selected with precision_and_correct; validation = multiview pairs (cameras) of the scene."""
    from semcond_core.training.train import train

    base = tmp_path_factory.mktemp("train_v2")
    cache = base / "cache"
    ds = pdata.load_synthetic_scene(cache, SYN_SOURCE, 7)
    raw = {"out_dir": str(base / "run"), "semantic_options": {"scale": 0.8},
           "data": {"cache_dir": str(cache), "top_k": 128, "num_keypoints": 128,
                    "sources": [SYN, {"kind": "multiview", "dataset": f"7scenes:{ds.root}", "pairs": "nearest",
                                      "neighbors": 2, "max_pairs": 5, "long_edge": 256, "split": "val"}]},
           "model": {"dim": 32, "layers": 2},
           "train": {"steps": 30, "batch_size": 4, "lr": 3e-3, "device": "cpu", "log_every": 10, "val_every": 10,
                     "checkpoint_every": 10, "seed": 3, "select": "precision_and_correct"}}
    cfg = config_from_dict(raw)
    return cfg, train(cfg, progress=False)


def test_strict_selection_in_the_train_loop(strict_run):
    from semcond_core.checkpoint import read_checkpoint

    cfg, rep = strict_run
    out = Path(cfg.out_dir)
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    va = [r for r in rows if r["type"] == "val"]
    assert [r["step"] for r in va] == [0, 10, 20, 30]
    for r in va:  # pose AUC on the validation pairs with cameras, next to precision and correct matches
        assert r["val_pose_pairs"] == rep.n_val_pairs > 0
        assert set(r["val_auc"]) == {"5", "10", "20"} and all(0 <= v <= 100 for v in r["val_auc"].values())
    ref = Reference.of(va[0])
    best = select_best(va, ref)
    extra = read_checkpoint(out / "checkpoint_best.pt")["extra"]
    assert extra["step"] == best["step"] and rep.best["step"] == best["step"]
    assert extra["val_precision"] >= va[0]["val_precision"] and extra["val_correct"] >= va[0]["val_correct"]
    assert extra.get("min_score") == kept_min_score(best)
    # the threshold of this mode keeps every correct match of the model's own
    for r in va:
        if r["val_min_score"] is not None:
            assert r["val_correct_at_min_score"] == r["val_correct"]


def test_checkpoint_brings_its_backbone_scale(strict_run):
    from semcond_core.checkpoint import read_checkpoint
    from semcond_core.conditioned import ConditionedConfig, ConditionedExtractor

    _, rep = strict_run
    assert read_checkpoint(rep.checkpoint)["identity"]["semantic"]["scale"] == 0.8
    for opts in ({}, {"scale": 0.5}):
        ex = ConditionedExtractor(ConditionedConfig(extractor_options={"top_k": 64, "detection_threshold": 0.0},
                                                    semantic_options=opts, checkpoint=rep.checkpoint, device="cpu"))
        assert ex.backbone.identity()["scale"] == 0.8
        assert ex.backbone.identity()["padding"] == "reflect"


def test_committed_v2_checkpoint_is_small_safe_and_has_the_product_identity():
    from semcond_core.checkpoint import load_checkpoint
    from semcond_core.semantic.resolution import WEIGHT_FREE_SCALE

    path = REPO / "checkpoints" / "xfeat_efficientnet_lite0_v2_cpu_l2_step200.pt"
    assert path.stat().st_size < 10 * 2**20
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["identity"]["semantic"]["scale"] == WEIGHT_FREE_SCALE["efficientnet_lite0"]
    assert raw["identity"]["semantic"]["padding"] == "reflect" and raw["identity"]["extractor"]["padding"] == "reflect"
    module, meta = load_checkpoint(path)
    assert meta["config"].layers == 2 and meta["config"].dim == 256 and meta["extra"]["step"] == 200
    # selected under the strict rule: not below step 0 on validation in precision nor in correct matches
    log = [json.loads(x) for x in (REPO / "benchmarks" / "results" / "training_v2" / "log.jsonl").read_text().splitlines()]
    step0 = next(r for r in log if r["type"] == "val" and r["step"] == 0)
    assert meta["extra"]["val_precision"] >= step0["val_precision"]
    assert meta["extra"]["val_correct"] >= step0["val_correct"]
