"""ConditionedExtractor on a small procedural image: raw and with a (random-weight) checkpoint."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from semcond_core.checkpoint import file_sha256, input_identity, save_checkpoint
from semcond_core.conditioned import (ConditionedConfig, ConditionedExtractor, default_checkpoint,
                                      resolve_precision, resolve_reasoning)
from semcond_core.errors import CheckpointError, InputError
from semcond_core.reasoning import ReasoningConfig, ReasoningModule

torch.set_num_threads(2)
REPO = Path(__file__).resolve().parents[1]
TOP_K = 256


def procedural_image(width: int = 320, height: int = 240, seed: int = 0) -> np.ndarray:
    """BGR uint8 scene: gradient + random filled shapes + lines + fine noise (lots of corners)."""
    import cv2

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.stack([60 + 80 * xx / width, 70 + 60 * yy / height, 120 + 40 * np.sin(xx / 23.0)], -1)
    img = img.astype(np.uint8).copy()
    for _ in range(45):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(0, 3)
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(8, 60)), y + int(rng.integers(8, 60))), color, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), int(rng.integers(4, 30)), color, -1)
        else:
            cv2.line(img, (x, y), (int(rng.integers(0, width)), int(rng.integers(0, height))), color, 2)
    noise = rng.normal(0, 6, img.shape)
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def _config(**kw) -> ConditionedConfig:
    base = dict(extractor_options={"top_k": TOP_K, "detection_threshold": 0.0}, device="cpu")
    base.update(kw)
    return ConditionedConfig(**base)


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return procedural_image()


@pytest.fixture(scope="module")
def raw() -> ConditionedExtractor:
    return ConditionedExtractor(_config(reasoning=False))


@pytest.fixture(scope="module")
def ckpt(raw, tmp_path_factory):
    torch.manual_seed(0)
    cfg = ReasoningConfig(raw.extractor.descriptor_dim, raw.backbone.out_dim, dim=256, layers=2)
    path = tmp_path_factory.mktemp("ckpt") / "reasoning.pt"
    save_checkpoint(path, ReasoningModule(cfg), input_identity(raw.extractor, raw.backbone))
    return path


@pytest.fixture(scope="module")
def reasoned(ckpt) -> ConditionedExtractor:
    return ConditionedExtractor(_config(checkpoint=str(ckpt)))


def align_same_keypoints(fa, fb, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of identical keypoints (batched and single runs may order near-ties differently and
    swap one point at the top-k cut); asserts that nearly all keypoints are shared."""
    d = np.abs(fa.keypoints[:, None] - fb.keypoints[None]).max(-1)
    j = d.argmin(1)
    ok = d[np.arange(len(d)), j] < tol
    assert ok.mean() >= 0.98 and abs(len(fa) - len(fb)) <= 0.02 * max(len(fa), 1), (ok.mean(), len(fa), len(fb))
    return np.nonzero(ok)[0], j[ok]


def _check_features(f, n_dims: tuple[int, int], size=(320, 240)):
    n = len(f)
    assert f.keypoints.shape == (n, 2) and f.scores.shape == (n,)
    assert f.desc_texture.shape == (n, n_dims[0]) and f.desc_semantic.shape == (n, n_dims[1])
    for a in (f.keypoints, f.scores, f.desc_texture, f.desc_semantic, f.global_descriptor):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    assert f.image_size == size
    if n:
        np.testing.assert_allclose(np.linalg.norm(f.desc_texture, axis=1), 1.0, atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(f.desc_semantic, axis=1), 1.0, atol=1e-4)
        assert (f.keypoints >= -0.5).all() and (f.keypoints[:, 0] <= size[0] - 0.5).all() \
            and (f.keypoints[:, 1] <= size[1] - 0.5).all()
    assert f.global_descriptor.ndim == 1
    np.testing.assert_allclose(np.linalg.norm(f.global_descriptor), 1.0, atol=1e-4)


def test_raw_features(raw, image):
    f = raw.extract(image)
    assert 100 <= len(f) <= TOP_K
    _check_features(f, (raw.extractor.descriptor_dim, raw.backbone.out_dim))
    assert (raw.texture_dim, raw.semantic_dim) == (raw.extractor.descriptor_dim, raw.backbone.out_dim)
    assert f.global_descriptor.shape == (raw.backbone.out_dim,)
    g = raw.extract(image)
    for a, b in zip((f.keypoints, f.desc_texture, f.desc_semantic, f.global_descriptor),
                    (g.keypoints, g.desc_texture, g.desc_semantic, g.global_descriptor)):
        np.testing.assert_array_equal(a, b)
    assert set(raw.timings) == {"texture", "semantic", "reasoning"} and all(v >= 0 for v in raw.timings.values())
    ident = raw.identity()
    assert ident["checkpoint"] == "none" and ident["extractor"]["name"] == "xfeat"
    assert ident["semantic"]["name"] == "efficientnet_lite0"
    # semantic descriptors vary across the image (the sampling is not constant)
    assert np.std(f.desc_semantic @ f.desc_semantic[0]) > 1e-3


def test_reasoned_features(raw, reasoned, image, ckpt):
    f, r = reasoned.extract(image), raw.extract(image)
    _check_features(f, (256, 256))
    np.testing.assert_array_equal(f.keypoints, r.keypoints)          # reasoning does not move keypoints
    np.testing.assert_array_equal(f.global_descriptor, r.global_descriptor)
    g = reasoned.extract(image)
    np.testing.assert_array_equal(f.desc_texture, g.desc_texture)
    np.testing.assert_array_equal(f.desc_semantic, g.desc_semantic)
    assert reasoned.identity()["checkpoint"] == file_sha256(ckpt) and len(file_sha256(ckpt)) == 16
    assert reasoned.timings["reasoning"] > 0
    # the module really ran: texture output equals the module applied to the raw descriptors
    t = torch.from_numpy(r.desc_texture)[None]
    s = torch.from_numpy(r.desc_semantic)[None]
    with torch.inference_mode():
        ref = reasoned.reasoning(t, s)[-1][0][0].numpy()
    np.testing.assert_allclose(f.desc_texture, ref, atol=1e-5)


def test_batch_equals_single(reasoned, image):
    other = procedural_image(seed=3)
    small = procedural_image(200, 160, seed=4)
    batch = reasoned.extract_batch([image, other, small])
    assert [f.image_size for f in batch] == [(320, 240), (320, 240), (200, 160)]
    for im, fb in zip((image, other, small), batch):
        fs = reasoned.extract(im)
        i, j = align_same_keypoints(fb, fs)
        # reasoning attends over all keypoints: a swapped near-tie at the top-k cut moves descriptors slightly
        np.testing.assert_allclose(fb.desc_texture[i], fs.desc_texture[j], atol=2e-3)
        np.testing.assert_allclose(fb.desc_semantic[i], fs.desc_semantic[j], atol=2e-3)
        np.testing.assert_allclose(fb.global_descriptor, fs.global_descriptor, atol=1e-5)
    # torch (B, 3, H, W) RGB batch = the BGR numpy images
    rgb = torch.from_numpy(np.stack([image[..., ::-1], other[..., ::-1]]).copy()).permute(0, 3, 1, 2)
    tb = reasoned.extract_batch(rgb)
    i, j = align_same_keypoints(tb[1], batch[1])
    np.testing.assert_allclose(tb[1].desc_texture[i], batch[1].desc_texture[j], atol=2e-3)


def test_gray_input(raw, image):
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    f = raw.extract(gray)
    _check_features(f, (raw.texture_dim, raw.semantic_dim))
    assert len(f) > 50


def test_bad_inputs_and_blank(reasoned, image):
    for bad in (np.zeros((0, 0, 3), np.uint8), np.zeros((1, 1, 3), np.uint8), image.astype(np.int32),
                image > 0, np.zeros((240, 320, 4), np.uint8), "image.png", None):
        with pytest.raises(InputError):
            reasoned.extract(bad)
    with pytest.raises(InputError, match="extract_batch"):
        reasoned.extract(torch.zeros(2, 3, 64, 64))
    blank = reasoned.extract(np.full((240, 320, 3), 128, np.uint8))
    assert len(blank) == 0
    assert blank.keypoints.shape == (0, 2) and blank.scores.shape == (0,)
    assert blank.desc_texture.shape == (0, 256) and blank.desc_semantic.shape == (0, 256)
    assert blank.global_descriptor is not None and np.isfinite(blank.global_descriptor).all()
    # blank within a batch does not disturb the others
    b = reasoned.extract_batch([np.full((240, 320, 3), 7, np.uint8), image])
    assert len(b[0]) == 0 and len(b[1]) == len(reasoned.extract(image))


def test_nan_in_semantic_map_is_dropped(raw, image):
    clean = raw.extract(image)
    H, W = image.shape[:2]
    x, y = clean.keypoints[len(clean) // 2]
    cell = {}

    def poison(_module, _inputs, out):  # NaN in the map cell under one keypoint
        h, w = out.shape[-2:]
        cell["ij"] = (int(round((y + 0.5) * h / H - 0.5)), int(round((x + 0.5) * w / W - 0.5)))
        cell["stride"] = W / w
        out = out.clone()
        out[:, :, cell["ij"][0], cell["ij"][1]] = float("nan")
        return out

    handle = raw.backbone.register_forward_hook(poison)
    try:
        f = raw.extract(image)
    finally:
        handle.remove()
    assert 0 < len(f) < len(clean)
    _check_features(f, (raw.texture_dim, raw.semantic_dim))  # everything finite, global descriptor too
    kept = {tuple(k) for k in f.keypoints.tolist()}
    assert (float(x), float(y)) not in kept
    # bicubic reads 4x4 cells: keypoints three cells away or more are untouched
    far = np.abs(clean.keypoints - [x, y]).max(1) > 3 * cell["stride"]
    assert far.sum() > 0.5 * len(clean)
    assert all(tuple(k) in kept for k in clean.keypoints[far].tolist())


def test_bf16_close_to_fp32(ckpt, reasoned, image):
    low = ConditionedExtractor(_config(checkpoint=str(ckpt), precision="bf16"))
    f32, f16 = reasoned.extract(image), low.extract(image)
    d = np.linalg.norm(f32.keypoints[:, None] - f16.keypoints[None], axis=-1)
    j = d.argmin(1)
    common = d[np.arange(len(d)), j] < 0.5
    assert common.mean() > 0.7
    cos_t = (f32.desc_texture[common] * f16.desc_texture[j[common]]).sum(1)
    cos_s = (f32.desc_semantic[common] * f16.desc_semantic[j[common]]).sum(1)
    assert np.median(cos_t) > 0.995 and np.median(cos_s) > 0.995
    assert np.percentile(cos_t, 5) > 0.98 and np.percentile(cos_s, 5) > 0.98
    _check_features(f16, (256, 256))


def test_fp16_on_cpu_falls_back_to_bf16(caplog):
    with caplog.at_level("WARNING"):
        assert resolve_precision("fp16", torch.device("cpu")) == "bf16"
    assert "bf16" in caplog.text
    assert resolve_precision("bf16", torch.device("cpu")) == "bf16"
    with pytest.raises(InputError):
        resolve_precision("int8", torch.device("cpu"))


def test_checkpoint_policy(tmp_path, raw):
    packaged = default_checkpoint("xfeat", "efficientnet_lite0")
    if packaged is None:  # no checkpoint ships as the default (README, Training)
        # the default is the best available: the weight-free variant, never an error
        assert ConditionedExtractor(_config()).reasoning is None
        # insisting on reasoning without any checkpoint says what to do
        with pytest.raises(CheckpointError) as err:
            ConditionedExtractor(_config(reasoning=True))
        assert str(err.value) == ("no reasoning checkpoint for (xfeat, efficientnet_lite0): "
                                  "pass --checkpoint PATH or --no-reasoning")
    else:  # a packaged checkpoint must be what the default configuration loads
        assert ConditionedExtractor(_config()).checkpoint_path == packaged
    # the committed CPU-trained checkpoint loads through --checkpoint, with its calibrated threshold
    committed = REPO / "checkpoints" / "xfeat_efficientnet_lite0_cpu_step400.pt"
    ex = ConditionedExtractor(_config(checkpoint=str(committed)))
    assert ex.identity()["checkpoint"] != "none" and ex.checkpoint_meta["extra"]["step"] == 400
    assert ex.checkpoint_meta["extra"]["min_score"] == pytest.approx(0.54)
    with pytest.raises(CheckpointError, match="does not exist"):
        ConditionedExtractor(_config(checkpoint=str(tmp_path / "nope.pt")))
    # a checkpoint trained on other features is refused, naming the key
    module = ReasoningModule(ReasoningConfig(128, raw.backbone.out_dim, layers=1))
    other = save_checkpoint(tmp_path / "sift.pt", module,
                            input_identity({"name": "sift", "descriptor_dim": 128}, raw.backbone))
    with pytest.raises(CheckpointError, match=r"extractor\.name"):
        ConditionedExtractor(_config(checkpoint=str(other)))
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="junk.pt"):
        ConditionedExtractor(_config(checkpoint=str(tmp_path / "junk.pt")))


def test_resolve_reasoning_best_available(tmp_path, monkeypatch, caplog):
    import semcond_core.conditioned as conditioned

    monkeypatch.setattr(conditioned, "_LOGGED_DEFAULTS", set())
    monkeypatch.setattr(conditioned, "default_checkpoint", lambda extractor, semantic: None)
    with caplog.at_level("INFO", logger="semcond_core.conditioned"):
        assert resolve_reasoning("xfeat", "efficientnet_lite0", None, None) == (False, None)
        assert resolve_reasoning("xfeat", "efficientnet_lite0", None, None) == (False, None)
    assert caplog.text.count("weight-free variant") == 1  # logged once, at INFO
    with pytest.raises(CheckpointError, match="--no-reasoning"):
        resolve_reasoning("xfeat", "efficientnet_lite0", None, True)
    assert resolve_reasoning("xfeat", "efficientnet_lite0", "my.pt", None) == (True, "my.pt")
    assert resolve_reasoning("xfeat", "efficientnet_lite0", None, False) == (False, None)
    with pytest.raises(CheckpointError, match="contradict"):
        resolve_reasoning("xfeat", "efficientnet_lite0", "my.pt", False)
    # a packaged checkpoint, when shipped, is what the default picks (True or None alike)
    shipped = tmp_path / "reasoning_xfeat_efficientnet_lite0.pt"
    shipped.write_bytes(b"x")
    monkeypatch.setattr(conditioned, "default_checkpoint", lambda extractor, semantic: shipped)
    caplog.clear()
    with caplog.at_level("INFO", logger="semcond_core.conditioned"):
        assert resolve_reasoning("xfeat", "efficientnet_lite0", None, None) == (True, str(shipped))
        assert resolve_reasoning("xfeat", "efficientnet_lite0", None, True) == (True, str(shipped))
    assert caplog.text.count("packaged reasoning checkpoint") == 1
