"""Method registry: every method extracts and matches an image against a shifted copy of itself."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from semcond_core.checkpoint import input_identity, save_checkpoint
from semcond_core.errors import InputError
from semcond_core.methods import METHODS, Method, build_method
from semcond_core.reasoning import ReasoningConfig, ReasoningModule

from test_conditioned import align_same_keypoints, procedural_image

torch.set_num_threads(2)
MAX_KP = 384
# (dx, dy): content at p in image 0 is at p - SHIFT in image 1. XFeat works on an 8-px cell grid and is
# only approximately equivariant to sub-cell shifts (on these synthetic images ~75 % of its own MNN
# matches land within 3 px for a shift of (20, 12)), so the shift is a multiple of 8 and the image size
# a multiple of 32 (no internal resize): then a correct pipeline gives ~100 % exact matches and any
# index or coordinate mix-up shows as a collapse of the inlier ratio.
SHIFT = np.array([24.0, 16.0], np.float32)
SIZE = (320, 256)


@pytest.fixture(scope="module")
def pair():
    canvas = procedural_image(400, 300, seed=11)
    (dx, dy), (w, h) = SHIFT.astype(int), SIZE
    return canvas[:h, :w].copy(), canvas[dy:dy + h, dx:dx + w].copy()


@pytest.fixture(scope="module")
def random_checkpoint(tmp_path_factory):
    from semcond_core.extract import build_extractor
    from semcond_core.semantic import build_backbone

    # trained (here: saved) on the default conditioned inputs, reflection-padded (semcond_core/padding.py), the
    # backbone at the weight-free scale (a checkpoint makes the backbone use the scale it was trained with)
    ext = build_extractor("xfeat", padding="reflect")
    bb = build_backbone("efficientnet_lite0", padding="reflect", scale=0.8)
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "reasoning.pt"
    save_checkpoint(path, ReasoningModule(ReasoningConfig(ext.descriptor_dim, bb.out_dim, layers=2, init="default")),
                    input_identity(ext, bb), extra={"min_score": 0.25})
    return str(path)


def _build(name: str, random_checkpoint: str) -> Method:
    if name == "conditioned-raw":
        return build_method("conditioned", max_keypoints=MAX_KP, reasoning=False, device="cpu")
    if name == "conditioned":
        return build_method("conditioned", max_keypoints=MAX_KP, checkpoint=random_checkpoint, device="cpu")
    return build_method(name, max_keypoints=MAX_KP, device="cpu")


@pytest.fixture(scope="module")
def globals_seen():
    return {}


@pytest.mark.parametrize("name", ["conditioned-raw", "conditioned", "xfeat-mnn", "lighterglue", "sift"])
def test_method_matches_shifted_copy(name, pair, random_checkpoint, globals_seen):
    method = _build(name, random_checkpoint)
    assert isinstance(method, Method)
    img0, img1 = pair
    f0, f1 = method.extract(img0), method.extract(img1)
    assert len(f0) > 100 and len(f1) > 100 and len(f0) <= MAX_KP
    assert f0.global_descriptor is not None and f0.global_descriptor.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f0.global_descriptor), 1.0, atol=1e-4)
    if name in ("xfeat-mnn", "lighterglue", "sift"):
        assert f0.desc_semantic.shape == (len(f0), 0)
    else:
        assert f0.desc_semantic.shape[0] == len(f0) and f0.desc_semantic.shape[1] > 0
    assert set(method.timings) >= {"texture"}

    m = method.match(f0, f1)
    assert m.idx0.dtype == np.int64 and m.idx1.dtype == np.int64 and m.scores.dtype == np.float32
    assert len(np.unique(m.idx0)) == len(m) and len(np.unique(m.idx1)) == len(m)  # one-to-one
    expected = f0.keypoints[m.idx0] - SHIFT
    overlap = np.all((expected >= 2) & (expected <= np.array(SIZE) - 3), axis=1)  # has a counterpart
    err = np.linalg.norm(f1.keypoints[m.idx1] - expected, axis=1)[overlap]
    assert overlap.sum() >= 100, (name, len(m), overlap.sum())
    assert (err < 2.0).mean() > 0.9, (name, len(m), (err < 2.0).mean())
    assert set(method.timings) == {"matching"}

    many = method.match_many(f0, [f1, f0])
    assert len(many) == 2
    np.testing.assert_array_equal(np.sort(many[0].idx0), np.sort(m.idx0))
    assert len(many[1]) >= 0.8 * len(f0)  # an image against itself

    batch = method.extract_batch([img0, img1])
    if name == "sift":  # CPU, one image at a time: identical (and may hold duplicate positions)
        np.testing.assert_array_equal(batch[1].desc_texture, f1.desc_texture)
    else:
        i, j = align_same_keypoints(batch[1], f1)
        np.testing.assert_allclose(batch[1].desc_texture[i], f1.desc_texture[j], atol=2e-3)

    ident = method.identity()
    json.dumps(ident)  # plain types: stored in map.yaml
    assert ident["method"] == ("conditioned" if name.startswith("conditioned") else name)
    assert ident["semantic"]["name"] == "efficientnet_lite0"
    # retrieval descriptors are the same whichever method made them
    globals_seen[name] = f0.global_descriptor
    for other, g in globals_seen.items():
        np.testing.assert_allclose(g, f0.global_descriptor, atol=1e-5, err_msg=f"{name} vs {other}")


@pytest.mark.parametrize("name", ["conditioned-raw", "xfeat-mnn", "sift"])
def test_extract_batch_refuses_an_item_that_is_itself_a_batch(name, pair, random_checkpoint):
    """One batching rule for every method: a (B, 3, H, W) batch runs as it is; a list item holding several
    images is an error (it once shifted every later image's features onto the wrong item, silently)."""
    method = _build(name, random_checkpoint)
    t0, t1 = (torch.from_numpy(np.ascontiguousarray(im[..., ::-1])).permute(2, 0, 1).float()[None] / 255.0
              for im in pair)
    with pytest.raises(InputError, match="item 0 is itself a batch of 2 images"):
        method.extract_batch([torch.cat([t0, t1]), t1])
    whole = method.extract_batch(torch.cat([t0, t1]))
    assert len(whole) == 2
    np.testing.assert_array_equal(whole[1].keypoints, method.extract(t1).keypoints)
    assert method.extract_batch([]) == [] and set(method.timings) >= {"texture"}


def test_empty_features_match_to_nothing(pair):
    method = build_method("lighterglue", max_keypoints=64, device="cpu")
    blank = method.extract(np.full((240, 320, 3), 90, np.uint8))
    f = method.extract(pair[0])
    assert len(blank) == 0 and len(method.match(blank, f)) == 0 and len(method.match(f, blank)) == 0


def test_min_score_comes_from_the_checkpoint_unless_given(pair, random_checkpoint):
    from semcond_core.methods import resolve_min_score

    assert resolve_min_score("auto", {"extra": {"min_score": 0.4}}) == 0.4
    assert resolve_min_score("auto", {}) is None and resolve_min_score("none", {"extra": {"min_score": 0.4}}) is None
    assert resolve_min_score("0.3", {}) == 0.3 and resolve_min_score(None, {}) is None
    for bad in ("high", 1.5, "-2"):
        with pytest.raises(InputError, match="min_score"):
            resolve_min_score(bad, {})
    auto = build_method("conditioned", max_keypoints=MAX_KP, checkpoint=random_checkpoint, device="cpu")
    plain = build_method("conditioned", max_keypoints=MAX_KP, checkpoint=random_checkpoint, device="cpu",
                         min_score="none")
    raw = build_method("conditioned", max_keypoints=MAX_KP, reasoning=False, device="cpu")
    assert auto.min_score == 0.25 and plain.min_score is None and raw.min_score is None
    f0, f1 = plain.extract(pair[0]), plain.extract(pair[1])
    m_plain = plain.match(f0, f1)
    t = float(np.median(m_plain.scores))
    cut = build_method("conditioned", max_keypoints=MAX_KP, checkpoint=random_checkpoint, device="cpu",
                       min_score=str(t))
    m_cut = cut.match(f0, f1)
    # the threshold only removes the mutual pairs below it
    assert 0 < len(m_cut) < len(m_plain) and (m_cut.scores >= t).all()
    assert set(zip(m_cut.idx0.tolist(), m_cut.idx1.tolist())) == {
        (i, j) for i, j, sc in zip(m_plain.idx0.tolist(), m_plain.idx1.tolist(), m_plain.scores) if sc >= t}


def test_registry_and_errors():
    assert list(METHODS) == ["conditioned", "xfeat-mnn", "lighterglue", "sift"]
    with pytest.raises(InputError, match="conditioned, xfeat-mnn, lighterglue, sift"):
        build_method("superglue")
    with pytest.raises(InputError):
        build_method("sift", max_keypoints=0)
    with pytest.raises(InputError):
        build_method("sift", device="tpu")
